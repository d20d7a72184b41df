"""Consensus of a collection of maps by cycle consistency (registration/synchronize.py)."""

import numpy as np
from conftest import sphere

from gencorres.registration.synchronize import compose, consensus, disagreeing, invert, synchronize


def collection(n_shapes=6, seed=0):
    """Copies of one ellipsoid (mirror-symmetric in x), each stretched, moved and with its
    vertices renumbered: -> (V dict, true maps dict over all ordered pairs, the mirror map
    of shape '0' onto itself)."""
    V0, _ = sphere(1.0, 16)
    V0 = V0 * np.array([2.0, 1.0, 0.7])
    rng = np.random.default_rng(seed)
    V, perm = {}, {}
    for i in range(n_shapes):
        p = rng.permutation(len(V0))
        Vi = np.empty_like(V0)
        Vi[p] = V0 * rng.uniform(0.8, 1.2, 3) + rng.standard_normal(3)
        V[str(i)], perm[str(i)] = Vi, p
    inv = {k: np.argsort(p) for k, p in perm.items()}
    truth = {(a, b): perm[b][inv[a]] for a in V for b in V if a != b}
    mirror0 = np.argmin(np.linalg.norm(V0[:, None] * [-1, 1, 1] - V0[None], axis=2), axis=1)
    mirror = perm["0"][mirror0[inv["0"]]]  # shape 0's own left-right flip, (n,)
    return V, truth, mirror


def test_invert_and_compose_permutations_exactly():
    V, truth, _ = collection(3)
    assert np.array_equal(invert(truth[("0", "1")], V["1"]), truth[("1", "0")])
    assert np.array_equal(compose(truth[("0", "1")], truth[("1", "2")]), truth[("0", "2")])


def test_a_flipped_pair_is_repaired_and_the_others_are_kept():
    V, truth, mirror = collection(6)
    maps = {(a, b): T for (a, b), T in truth.items() if a < b}  # one direction only
    maps[("0", "3")] = compose(mirror, truth[("0", "3")])  # 0 -> 3 left-right flipped
    out = synchronize(maps, V)
    moved = (mirror != np.arange(len(mirror))).mean()  # the vertices the flip moves
    for p, r in out.items():
        assert r["via"] == 4 and np.array_equal(r["T"], truth[p]), p
        assert r["changed"] == (moved if p == ("0", "3") else 0.0), p
    r = out[("0", "3")]
    assert r["consistency_after"] == 0.0 < r["consistency_before"]


def test_order_does_not_matter_and_shapes_may_differ_in_size():
    """Shapes of different vertex counts (maps by nearest point on the common ellipsoid):
    every consensus map has one valid entry per source vertex, whatever the pairs' order."""
    from scipy.spatial import cKDTree

    V = {}
    for i, res in enumerate((12, 14, 16, 18)):
        Vi, _ = sphere(1.0, res)
        V[str(i)] = Vi * np.array([2.0, 1.0, 0.7]) * (1.0 + 0.1 * i)
    unit = {k: v / (1.0 + 0.1 * int(k)) for k, v in V.items()}
    maps = {(a, b): cKDTree(unit[b]).query(unit[a])[1] for a in V for b in V if a < b}
    a = synchronize(maps, V)
    b = synchronize(dict(reversed(list(maps.items()))), V)
    assert a.keys() == b.keys() == maps.keys()
    for p in a:
        assert a[p]["via"] == 2 and np.array_equal(a[p]["T"], b[p]["T"])
        assert a[p]["T"].shape == (len(V[p[0]]),)
        assert 0 <= a[p]["T"].min() and a[p]["T"].max() < len(V[p[1]])
        assert a[p]["consistency_after"] <= a[p]["consistency_before"] + 1e-3


def test_two_shapes_have_nothing_to_vote_with():
    V, truth, mirror = collection(2)
    out = synchronize({("0", "1"): truth[("0", "1")]}, V)
    assert out[("0", "1")]["via"] == 0 and np.isnan(out[("0", "1")]["consistency_before"])


def test_costs_keep_a_good_map_that_unreliable_paths_outnumber():
    """Shape 0's maps to 2, 3 and 4 are flipped (and, by their distortion, unreliable):
    every path 0 -> C -> 1 inherits the flip. With equal votes they outvote the right
    direct map 0 -> 1; weighted by their costs they do not."""
    V, truth, mirror = collection(5, seed=3)
    maps = {p: T for p, T in truth.items() if p[0] < p[1]}
    cost = {p: 0.1 for p in maps}
    for c in "234":
        maps[("0", c)] = compose(mirror, truth[("0", c)])
        cost[("0", c)] = 1.0
    assert not np.array_equal(synchronize(maps, V)[("0", "1")]["T"], truth[("0", "1")])
    assert np.array_equal(synchronize(maps, V, cost)[("0", "1")]["T"], truth[("0", "1")])


def test_a_shape_whose_maps_each_go_wrong_their_own_way_is_named_by_disagreement():
    """Five copies of one point set, every map the identity but those of w: each of its
    maps has its own 30 % of the points scrambled (a fit wrong in one part, refined pair by
    pair). w's maps disagree with the paths through the others in every pair it is in; a
    right shape's only in its pair with w, so its median stays at zero."""
    rng = np.random.default_rng(0)
    names = ["a", "b", "c", "d", "w"]
    X = rng.random((200, 3))  # (n, 3)
    V = {n: X for n in names}
    maps = {}
    for i, A in enumerate(names):
        for B in names[i + 1:]:
            T = np.arange(200)
            if "w" in (A, B):
                part = rng.choice(200, 60, replace=False)
                T[part] = rng.permutation(T[part])
            maps[(A, B)] = T
    stats = synchronize(maps, V)
    assert stats[("a", "b")]["via"] == 3  # c, d and w
    median, named = disagreeing(stats, 0.05)
    assert list(named) == ["w"] and named["w"] == median["w"] > 0.05
    assert all(median[n] == 0.0 for n in "abcd")
    assert disagreeing(stats, 0.0)[1] == {}  # 0: off
    # pairs with fewer than two paths have no consensus and do not count
    two = {("a", "b"): np.arange(200)}
    assert disagreeing(synchronize(two, V), 0.05) == ({}, {})
    # the consensus without it: w is no path of the others' maps, its own measure stays
    fixed, doubted = consensus(maps, V, disagree=0.05)
    assert list(doubted) == ["w"] and fixed[("a", "b")]["via"] == 2
    assert fixed[("a", "w")]["consistency_before"] == stats[("a", "w")]["consistency_before"]
    # a shape left out already (a failed fit) is not named again, and nothing is redone
    fixed, doubted = consensus(maps, V, avoid={"w"}, disagree=0.05)
    assert doubted == {} and fixed[("a", "b")]["via"] == 2
