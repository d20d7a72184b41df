"""Consensus of a collection of maps by cycle consistency (registration/synchronize.py)."""

import numpy as np
from conftest import sphere

from gencorres.registration.synchronize import (
    compose,
    consensus,
    disagreeing,
    hub_pairs,
    invert,
    synchronize,
)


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


def _scrambled(right: list, wrong: list, n: int = 200, seed: int = 0, share: float = 0.3):
    """Copies of one point set (n, 3), every map between them the identity but those with
    a shape of ``wrong``: each of those maps has its own ``share`` of the points scrambled
    (a fit wrong in one part, refined pair by pair). -> (names, V, maps over i < j)."""
    rng = np.random.default_rng(seed)
    names = right + wrong
    X = rng.random((n, 3))  # (n, 3)
    V = {m: X for m in names}
    maps = {}
    for i, A in enumerate(names):
        for B in names[i + 1:]:
            T = np.arange(n)
            if A in wrong or B in wrong:
                part = rng.choice(n, int(share * n), replace=False)
                T[part] = rng.permutation(T[part])
            maps[(A, B)] = T
    return names, V, maps


def test_a_shape_whose_maps_each_go_wrong_their_own_way_is_named_by_disagreement():
    """Five copies of one point set, every map the identity but those of w: each of its
    maps has its own 30 % of the points scrambled (a fit wrong in one part, refined pair by
    pair). w's maps disagree with the paths through the others in every pair it is in; a
    right shape's only in its pair with w, so its median stays at zero."""
    names, V, maps = _scrambled(["a", "b", "c", "d"], ["w"])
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
    fixed, median, doubted = consensus(maps, V, disagree=0.05)
    assert list(doubted) == ["w"] and fixed[("a", "b")]["via"] == 2
    assert fixed[("a", "w")]["consistency_before"] == stats[("a", "w")]["consistency_before"]
    assert median == {"a": 0.0, "b": 0.0, "c": 0.0, "d": 0.0, "w": doubted["w"]}
    # a shape left out already (a failed fit) is not named again
    fixed, median, doubted = consensus(maps, V, avoid={"w"}, disagree=0.05)
    assert doubted == {} and fixed[("a", "b")]["via"] == 2 and median["w"] > 0.05


def test_two_wrong_shapes_are_named_one_at_a_time_and_clear_the_right_ones():
    """Two scrambled shapes among six: half the paths of every right pair go through one of
    them, so every right shape's median rises above the threshold as well; named the worst
    first, each with the consensus made again without it, only the two are named and the
    right ones fall back to zero."""
    names, V, maps = _scrambled(["a", "b", "c", "d"], ["w", "x"])
    median, named = disagreeing(synchronize(maps, V), 0.05)
    assert set(named) == set(names)  # one vote over every path names them all
    fixed, median, doubted = consensus(maps, V, disagree=0.05)
    assert set(doubted) == {"w", "x"} and all(doubted[n] > 0.05 for n in doubted)
    assert all(median[n] == 0.0 for n in "abcd")
    assert fixed[("a", "b")]["via"] == 2  # c and d
    assert np.array_equal(fixed[("a", "b")]["T"], np.arange(200))


def test_a_second_round_repairs_what_paths_with_a_wrong_leg_left():
    """Seven copies of one point set, every map with its own 20 % of the points scrambled:
    a path of two legs is wrong at about a third of the points, so one round of the
    consensus leaves some wrong where the paths' wrong legs pile up; a second round, whose
    legs are the first round's maps, leaves fewer. The naming and the disagreement belong
    to the maps as given, whatever the rounds."""
    n = 300
    names, V, maps = _scrambled([], [str(i) for i in range(7)], n=n, share=0.2)

    def wrong(fixed):
        return np.mean([np.mean(r["T"] != np.arange(n)) for r in fixed.values()])

    one, median1, _ = consensus(maps, V)
    two, median2, _ = consensus(maps, V, rounds=2)
    before = np.mean([np.mean(T != np.arange(n)) for T in maps.values()])
    assert wrong(two) < 0.8 * wrong(one) < 0.8 * before
    assert median1 == median2
    p = ("0", "1")
    assert two[p]["consistency_before"] == one[p]["consistency_before"]
    assert two[p]["changed"] == np.mean(two[p]["T"] != maps[p])


def test_hub_pairs_link_every_shape_to_its_nearest_hubs():
    """30 shapes on a line (distances |i - j|): the hubs spread over it, every other shape
    paired with its nearest hubs only, never a failed fit as a hub, and every pair of a
    shape and a hub has paths through the shape's other hubs; a small collection gets all
    its pairs."""
    x = np.arange(30.0)
    D = np.abs(x[:, None] - x[None])  # (30, 30)
    pairs = hub_pairs(D, hubs=6, links=3, avoid=[0, 29])
    hubs = {i for i in range(30) if sum(i in p for p in pairs) >= 5}
    assert len(hubs) == 6 and not hubs & {0, 29}
    assert len(pairs) == 15 + 24 * 3 and pairs == sorted(set(pairs))
    assert all(i < j for i, j in pairs)
    for i in set(range(30)) - hubs:
        mine = sorted(h for p in pairs if i in p for h in p if h != i)
        assert set(mine) <= hubs and len(mine) == 3
        assert mine == sorted(sorted(hubs, key=lambda h: (abs(h - i), h))[:3])
        for h in mine:  # pair (i, h): paths through i's two other hubs
            assert sum(1 for g in mine if g != h and (min(g, h), max(g, h)) in pairs) == 2
    every = [(i, j) for i in range(6) for j in range(i + 1, 6)]
    assert hub_pairs(D[:6, :6], hubs=8, links=4) == every  # as many hubs as shapes: all
    assert len(hub_pairs(D[:8, :8], hubs=6, links=4)) == 15 + 2 * 4  # of 28
    assert hub_pairs(D, hubs=2, links=3) == [(i, j) for i in range(30) for j in range(i + 1, 30)]


def test_maps_voted_or_inverted_point_only_at_the_vertices_allowed():
    """``on`` (a scan's surface vertices, not its loose ones): the consensus's nearest
    vertex to each median and every inverted leg lie among them; without it, random maps
    onto points with a third of them loose hit those too (the test can fail)."""
    rng = np.random.default_rng(3)
    names = ["A", "B", "C", "D"]
    V = {n: rng.random((300, 3)) for n in names}
    maps = {(a, b): rng.integers(0, 300, 300) for i, a in enumerate(names)
            for b in names[i + 1:]}
    on = {n: np.sort(rng.choice(300, 200, replace=False)) for n in names}
    loose = {n: np.setdiff1d(np.arange(300), on[n]) for n in names}
    free = synchronize(maps, V)
    assert any(np.isin(r["T"], loose[p[1]]).any() for p, r in free.items())
    held = synchronize(maps, V, on=on)
    for (A, B), r in held.items():
        assert np.isin(r["T"], on[B]).all(), (A, B)
    fixed, _, _ = consensus(maps, V, rounds=2, on=on)  # the rounds keep to them too
    assert all(np.isin(r["T"], on[p[1]]).all() for p, r in fixed.items())
    T_BA = invert(maps[("A", "B")], V["B"], on["A"])
    assert np.isin(T_BA, on["A"]).all()
    back = V["B"][maps[("A", "B")]]  # each allowed a's image; b goes to the nearest one
    d = np.linalg.norm(V["B"][:, None] - back[on["A"]][None], axis=2)
    chosen = np.linalg.norm(V["B"] - V["B"][maps[("A", "B")][T_BA]], axis=1)
    assert np.allclose(chosen, d.min(1))  # (ties: several a share an image)


def test_the_pair_s_own_other_map_votes_but_is_no_leg_and_no_consistency():
    """``also`` (the generator's map beside its refinement): shape 0's direct map to 1 is
    flipped, and so is the path through 2 (its leg 0 -> 2 too), against the two right
    paths (through 3 and 4): a tie. The pair's other candidate, right, breaks it; the
    consistencies and every other pair's map stay the same (it is no leg of theirs)."""
    V, truth, mirror = collection(5, seed=3)
    maps = {p: T for p, T in truth.items() if p[0] < p[1]}
    for c in "12":
        maps[("0", c)] = compose(mirror, truth[("0", c)])
    plain = synchronize(maps, V)
    assert not np.array_equal(plain[("0", "1")]["T"], truth[("0", "1")])
    also = {("0", "1"): (truth[("0", "1")], np.nan)}
    voted = synchronize(maps, V, also=also)
    assert np.array_equal(voted[("0", "1")]["T"], truth[("0", "1")])
    for p in maps:
        assert voted[p]["consistency_before"] == plain[p]["consistency_before"], p
        if p != ("0", "1"):
            assert np.array_equal(voted[p]["T"], plain[p]["T"]), p
    assert voted[("0", "1")]["also"] and not plain[("0", "1")]["also"]
    # and through ``consensus``, which passes it to every round
    fixed, _, _ = consensus(maps, V, also=also)
    assert np.array_equal(fixed[("0", "1")]["T"], truth[("0", "1")])
