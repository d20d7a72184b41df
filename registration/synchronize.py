"""Cycle-consistent maps over a collection: each map replaced by the consensus of the paths
through the other shapes (numpy in, numpy out).

GenCorres asks the correspondences of a collection to be cycle-consistent
(`Eq:Corres:Consistency` in the paper's source): going from A to B directly should land
where going A -> C -> B lands. Maps refined pair by pair (registration/spectral.py) are not.
Where the generator mis-fit one body part of A or B, the direct map A -> B can keep that
error while the paths through the other shapes, whose legs are right, agree with each
other and not with it; and where every map is right, each still carries its own small
noise. So every map is replaced by the consensus of all of them:

    S_AB       = {T_AB} + {T_CB o T_AC : C an intermediate shape}     (maps A -> B)
                 (+ the pair's own other candidate, ``synchronize``'s ``also``)
    w_T        = 1, or 1 / cost(T)^2, cost = the sum of the legs' distortions   (optional)
    x_a        = argmin_x sum over T in S_AB of w_T |x - V_B[T a]|    (geometric median)
    T'_AB[a]   = the vertex of B nearest x_a

The geometric median (Weiszfeld's iterations) ignores a minority of paths that have a
wrong leg, and averages the noise of the others; the weights let a reliable direct map
stand where a shape has more unreliable maps than reliable ones (on point clouds, whose
distortion is measured on a kNN graph, and on scans whose merged limbs give their geodesics
short cuts, equal votes do better: ``[maps] sync_votes = "auto"``). Made again from its
own result (``consensus``'s ``rounds``), the paths' legs are consensus maps. This is map
synchronization by cycle consistency in a simple robust form (compare Nguyen et al. 2011,
"An optimization approach to improving collections of shape maps", and Huang et al.
2019, Consistent ZoomOut). Positions are compared in space on B, so it works for point
clouds too.

What it gains, and the variants that were tried: docs/benchmarks.md, "Consensus".

The same votes tell a shape whose fit went wrong (``disagreeing``): its error passes into
every map it is in, each refined on its own, so its direct maps land far from the paths in
all its pairs; ``consensus`` names such shapes and votes again without paths through them
(docs/benchmarks.md, "Maps that disagree with the collection").

Conventions: a map A -> B is an (n_A,) integer array, vertex a of A to vertex T[a] of B;
``maps`` is a dict (A, B) -> T over names; ``V`` a dict name -> (n, 3) vertices.
"""

from __future__ import annotations

import numpy as np

from gencorres.geometry.nearest import nearest


def invert(T_AB: np.ndarray, V_B: np.ndarray, on_A: np.ndarray | None = None) -> np.ndarray:
    """A map B -> A from a map A -> B: each vertex b of B goes to the vertex a of A whose
    image V_B[T_AB[a]] is nearest b, a among ``on_A`` ((k,) indices: A's surface vertices;
    default all). (n_A,), (n_B, 3) -> (n_B,). A bijection is inverted exactly."""
    if on_A is None:
        return nearest(V_B, V_B[T_AB])
    return on_A[nearest(V_B, V_B[T_AB[on_A]])]


def compose(T_AC: np.ndarray, T_CB: np.ndarray) -> np.ndarray:
    """The map A -> C -> B: (n_A,), (n_C,) -> (n_A,)."""
    return T_CB[T_AC]


class Legs:
    """Maps between the names of a collection, direct where given, else by ``invert`` of the
    reverse map (each inverted once, onto the vertices ``on`` allows)."""

    def __init__(self, maps: dict, V: dict, on: dict | None = None):
        self.maps, self.V, self.on, self.inverted = maps, V, on or {}, {}

    def has(self, X, Y) -> bool:
        return (X, Y) in self.maps or (Y, X) in self.maps

    def __call__(self, X, Y) -> np.ndarray:
        if (X, Y) in self.maps:
            return self.maps[(X, Y)]
        if (X, Y) not in self.inverted:
            self.inverted[(X, Y)] = invert(self.maps[(Y, X)], self.V[X],  # Y -> X, inverted
                                           self.on.get(Y))
        return self.inverted[(X, Y)]


def geometric_median(P: np.ndarray, w: np.ndarray | None = None, iters: int = 10,
                     eps: float = 1e-9) -> np.ndarray:
    """Per point, the weighted geometric median argmin_x sum_i w_i |x - P_i| of m candidate
    positions: P (m, n, 3), w (m,) (default equal) -> (n, 3). Weiszfeld's iterations from
    the coordinate-wise median.

    Where that start is a candidate (maps of several paths often land on the same vertex)
    the plain step divides by a distance of eps and stays there whatever the others
    weigh: a vote for the image most paths share. Vardi and Zhang's (2000) step, which
    leaves such a point where the others outweigh it, was tried and is worse (all pairs
    x100: hard12's merged-limb scans 2.62 -> 2.68, its holed scans 4.82 -> 4.88;
    docs/benchmarks.md, "The generator's map votes too")."""
    w = np.ones(len(P)) if w is None else np.asarray(w, dtype=np.float64)
    x = np.median(P, axis=0)  # (n, 3)
    for _ in range(iters):
        r = w[:, None] / np.maximum(np.linalg.norm(P - x[None], axis=2), eps)  # (m, n)
        x = np.einsum("mn,mnd->nd", r, P) / r.sum(0)[:, None]
    return x


def disagreement(X: np.ndarray, P: np.ndarray, diag: float) -> float:
    """Median over m maps of the mean distance between their images P (m, n, 3) and the
    images X (n, 3) of one map, in units of ``diag`` (B's bounding-box diagonal)."""
    return float(np.median(np.linalg.norm(P - X[None], axis=2).mean(1)) / diag)


def disagreeing(stats: dict, threshold: float) -> tuple[dict, dict]:
    """The shapes whose maps disagree with the rest of the collection. ``stats``: (A, B) ->
    ``synchronize``'s result for that pair (its "consistency_before": how far the direct
    map lands from the paths through the other shapes, in B's bounding-box diagonals;
    nan where no path voted). Per name, the median of that over the pairs it is in (as A
    or as B). A shape whose fit went wrong in one part (an arm laid on the torso) passes
    that error to every map it is in, each refined on its own, so its maps disagree with
    the paths through the right shapes wherever it is; a right shape's maps disagree only
    where its partner is wrong. Returns ({name: median}, {name: median} of those above
    ``threshold``; none where it is 0 or less)."""
    per: dict = {}
    for (A, B), r in stats.items():
        c = float(r.get("consistency_before", np.nan))
        if np.isfinite(c):
            per.setdefault(A, []).append(c)
            per.setdefault(B, []).append(c)
    median = {n: float(np.median(v)) for n, v in sorted(per.items())}
    return median, {n: m for n, m in median.items() if threshold > 0 and m > threshold}


def spread(D: np.ndarray, k: int, avoid=()) -> np.ndarray:
    """k shapes spread over a collection: farthest-point sampling from the medoid on the
    distances D (S, S), never one of the indices in ``avoid``. -> sorted indices (at most
    k: fewer where fewer are allowed)."""
    D = np.asarray(D, dtype=np.float64)
    ok = np.array([i not in set(avoid) for i in range(len(D))])
    cand = np.flatnonzero(ok)
    if not len(cand) or k <= 0:
        return np.zeros(0, dtype=int)
    chosen = [int(cand[np.argmin(D[np.ix_(cand, cand)].sum(1))])]  # the medoid
    far = D[chosen[0]].copy()  # (S,) distance to the nearest chosen
    while len(chosen) < min(int(k), len(cand)):
        far_ok = np.where(ok, far, -np.inf)
        far_ok[chosen] = -np.inf
        chosen.append(int(np.argmax(far_ok)))
        far = np.minimum(far, D[chosen[-1]])
    return np.array(sorted(chosen))


def hub_pairs(D: np.ndarray, hubs: int = 8, links: int = 4, avoid=()) -> list:
    """Pairs of shapes that let ``disagreeing`` judge every shape of a collection with far
    fewer maps than all S (S - 1) / 2 of them: every pair among ``hubs`` shapes spread over
    the collection, and each other shape paired with its ``links`` nearest hubs. A pair of
    a shape and a hub then has links - 1 paths through the other hubs it is linked with
    (their median outvotes one wrong leg at links = 4), a pair of hubs hubs - 2 and more.
    S x (links) + hubs^2 / 2 maps: linear in S.

    D (S, S): distances between the shapes (their latent codes'); the hubs are ``spread``
    over them, never from the indices in ``avoid`` (failed fits: no path goes through
    them, so a hub among them gives none). All pairs where they
    are no more than that, or where fewer than 3 shapes can be hubs. Returns sorted (i, j)
    index pairs, i < j."""
    D = np.asarray(D, dtype=np.float64)
    S = len(D)
    every = [(i, j) for i in range(S) for j in range(i + 1, S)]
    H = spread(D, hubs, avoid)
    hubs, links = len(H), min(int(links), len(H))
    if hubs < 3 or links < 2 or hubs * (hubs - 1) // 2 + (S - hubs) * links >= len(every):
        return every
    pairs = {(int(a), int(b)) for k, a in enumerate(H) for b in H[k + 1:]}
    for i in sorted(set(range(S)) - set(H.tolist())):
        for h in H[np.argsort(D[i, H], kind="stable")[:links]]:
            pairs.add((min(i, int(h)), max(i, int(h))))
    return sorted(pairs)


def synchronize(maps: dict, V: dict, cost: dict | None = None, max_via: int = 24,
                min_via: int = 2, avoid=(), on: dict | None = None,
                also: dict | None = None) -> dict:
    """For each pair (A, B) of ``maps``, the consensus map (see the module's text).
    Intermediates C are the other names with both legs A - C and C - B among the maps
    (either direction), at most ``max_via`` of them (evenly spread over the sorted names);
    with fewer than ``min_via`` the direct map is kept. Names in ``avoid`` (shapes whose
    fit failed) are never intermediates: every path through one shares its wrong legs.
    Every composition uses the maps as given, so the result does not depend on the order
    of the pairs.

    ``cost``: (A, B) -> how unreliable each map is (its isometric distortion, from
    ``spectral.choose``). A path's cost is the sum of its legs' (a leg inverted from B -> A
    costs what that map costs), and its vote in the median is weighted 1 / cost^2, as an
    inverse-variance weight with the distortion standing for the error's scale. Where a
    leg has no cost (a map left unchecked: `[maps] check = false`) the pair's paths vote
    equally.

    ``on``: name -> (k,) the vertices a map may point at (a scan's surface vertices, not
    its loose ones nor a cloud's strays: ``geometry/mesh.surface_vertex``); default all.

    ``also``: (A, B) -> (T (n_A,), cost): one more candidate of the pair's own that votes in
    its median, weighted by its cost as the direct map is by its own (NaN: the pair's
    votes equal; "also" in the result says whether it voted); it is no leg of other
    paths and not in the consistencies (the generator's map beside its refinement:
    ``[maps] sync_generator``). Tried and not kept: letting it vote only where it lands no
    farther from the paths than the direct map (docs/benchmarks.md, "The generator's map
    votes too").

    Returns (A, B) -> {"T": (n_A,) map, "via": how many paths voted besides the direct map
    (0: kept as it was), "changed": share of A's vertices whose image changed,
    "consistency_before", "consistency_after": ``disagreement`` of the direct and of the
    new map with the composed ones}."""
    legs = Legs(maps, V, on)
    names = sorted({n for p in maps for n in p})
    cost, on, also = cost or {}, on or {}, also or {}

    def leg_cost(X, Y) -> float:
        return cost.get((X, Y), cost.get((Y, X), np.nan))

    out = {}
    for A, B in maps:
        T_AB = maps[(A, B)]
        via = [C for C in names if C not in (A, B) and C not in avoid and legs.has(A, C)
               and legs.has(C, B)]
        if len(via) > max_via:
            via = [via[i] for i in np.linspace(0, len(via) - 1, max_via).round().astype(int)]
        if len(via) < min_via:
            out[(A, B)] = {"T": T_AB, "via": 0, "changed": 0.0,
                           "consistency_before": float("nan"),
                           "consistency_after": float("nan"), "also": False}
            continue
        composed = [compose(legs(A, C), legs(C, B)) for C in via]
        P = np.stack([V[B][T] for T in [T_AB, *composed]])  # (m, n_A, 3)
        c = np.array([leg_cost(A, B)] + [leg_cost(A, C) + leg_cost(C, B) for C in via])
        diag = float(np.linalg.norm(V[B].max(0) - V[B].min(0)))
        before = disagreement(P[0], P[1:], diag)
        P_vote = P
        if (A, B) in also:  # (m + 1, n_A, 3): the pair's own other candidate votes too
            T_also, c_also = also[(A, B)]
            P_vote, c = np.concatenate([P, V[B][T_also][None]]), np.append(c, c_also)
        w = 1.0 / c ** 2 if np.isfinite(c).all() and (c > 0).all() else np.ones(len(c))
        x = geometric_median(P_vote, w)  # (n_A, 3)
        T = nearest(x, V[B]) if on.get(B) is None else on[B][nearest(x, V[B][on[B]])]
        out[(A, B)] = {"T": T, "via": len(via), "changed": float((T != T_AB).mean()),
                       "consistency_before": before,
                       "consistency_after": disagreement(V[B][T], P[1:], diag),
                       "also": (A, B) in also}
    return out


def consensus(maps: dict, V: dict, cost: dict | None = None, avoid=(),
              disagree: float = 0.0, rounds: int = 1, on: dict | None = None,
              also: dict | None = None) -> tuple[dict, dict, dict]:
    """``synchronize`` with the shapes of ``avoid`` (failed fits) no intermediates, and,
    where ``disagree`` > 0, also the shapes whose maps disagree with the collection, named
    one at a time, the worst first: each pass, every shape's median disagreement
    (``disagreeing``) over its pairs with neither a named shape nor one of ``avoid``; the
    highest, if above ``disagree``, is named and the consensus made again without paths
    through it. A wrong shape raises its partners' medians too (their pairs with it are
    wrong, and so are their paths through it), so with several wrong shapes, or few pairs
    per shape (``hub_pairs``), a right shape could rise above the threshold; once the
    wrong ones are named it falls back (hard12's 5k clouds, three bodies wrong: the right
    ones 0.054 at most over all the pairs, 0.036 after the naming).

    ``rounds`` > 1: the consensus made again, ``rounds`` - 1 times, each with the last
    round's maps as the direct maps and the legs (the same shapes avoided and named): a
    path's legs are then themselves consensus maps, so fewer paths carry a wrong leg (on
    the refined maps of finished runs, all pairs, x100, equal votes: merged-limb scans
    2.63 -> 2.57, 5k vertex clouds 4.53 -> 4.36, clean meshes 1.93 -> 1.95; a third round
    changes nothing measurable). The shapes are named and the disagreements measured on
    the first round only, from the maps as given; "changed" counts against them too.

    Returns (the results as ``synchronize``'s, of the last naming pass, with the maps
    ("T", "changed", "consistency_after") of the last round; {name: median
    disagreement}: a named shape's when it was named, every other's over its pairs of the
    last pass with no named shape and none of ``avoid``, none where no such pair had a
    path; {name: median} of the named shapes, none of ``avoid``)."""
    avoid, named = set(avoid), {}
    fixed = synchronize(maps, V, cost, avoid=avoid, on=on, also=also)
    while True:
        left = avoid | set(named)
        median, _ = disagreeing({p: r for p, r in fixed.items() if not set(p) & left}, 0.0)
        worst = max((n for n in median if n not in left), key=median.get, default=None)
        if disagree <= 0 or worst is None or median[worst] <= disagree:
            # a failed fit's median too, over all its pairs (every path but avoid's)
            failed = {n: m for n, m in disagreeing(fixed, 0.0)[0].items() if n in avoid}
            fixed = more_rounds(fixed, maps, {p: r["T"] for p, r in fixed.items()}, V, cost,
                                avoid | set(named), int(rounds) - 1, on, also)
            return fixed, {**median, **failed, **named}, named
        named[worst] = median[worst]
        fixed = synchronize(maps, V, cost, avoid=avoid | set(named), on=on, also=also)


def more_rounds(fixed: dict, maps: dict, start: dict, V: dict, cost: dict | None, avoid,
                rounds: int, on: dict | None = None, also: dict | None = None) -> dict:
    """``fixed`` (``synchronize``'s results for the maps as given, ``maps``) with the maps
    of ``rounds`` rounds of ``synchronize`` from ``start`` (each round's maps the direct
    maps and the legs of the next; none of ``avoid`` a path): "T", "consistency_after" and
    "changed" (against ``maps``) replaced, "consistency_before" and the rest kept. Used by
    ``consensus``'s rounds and by the pipeline's vote on maps refined again. ``rounds`` 0:
    ``fixed`` as it is."""
    if rounds <= 0:
        return fixed
    for _ in range(rounds):
        res = synchronize(start, V, cost, avoid=avoid, on=on, also=also)
        start = {p: r["T"] for p, r in res.items()}
    return {p: {**fixed[p], "T": r["T"], "consistency_after": r["consistency_after"],
                "changed": float((r["T"] != maps[p]).mean())} for p, r in res.items()}
