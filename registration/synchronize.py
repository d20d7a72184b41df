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
    w_T        = 1 / cost(T)^2, cost = the sum of the legs' distortions   (optional)
    x_a        = argmin_x sum over T in S_AB of w_T |x - V_B[T a]|    (geometric median)
    T'_AB[a]   = the vertex of B nearest x_a

The geometric median (Weiszfeld's iterations) ignores a minority of paths that have a
wrong leg, and averages the noise of the others; the weights let a reliable direct map
stand where a shape has more unreliable maps than reliable ones. This is map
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


def invert(T_AB: np.ndarray, V_B: np.ndarray) -> np.ndarray:
    """A map B -> A from a map A -> B: each vertex b of B goes to the vertex a of A whose
    image V_B[T_AB[a]] is nearest b. (n_A,), (n_B, 3) -> (n_B,). A bijection is inverted
    exactly."""
    return nearest(V_B, V_B[T_AB])


def compose(T_AC: np.ndarray, T_CB: np.ndarray) -> np.ndarray:
    """The map A -> C -> B: (n_A,), (n_C,) -> (n_A,)."""
    return T_CB[T_AC]


class Legs:
    """Maps between the names of a collection, direct where given, else by ``invert`` of the
    reverse map (each inverted once)."""

    def __init__(self, maps: dict, V: dict):
        self.maps, self.V, self.inverted = maps, V, {}

    def has(self, X, Y) -> bool:
        return (X, Y) in self.maps or (Y, X) in self.maps

    def __call__(self, X, Y) -> np.ndarray:
        if (X, Y) in self.maps:
            return self.maps[(X, Y)]
        if (X, Y) not in self.inverted:
            self.inverted[(X, Y)] = invert(self.maps[(Y, X)], self.V[X])  # Y -> X, inverted
        return self.inverted[(X, Y)]


def geometric_median(P: np.ndarray, w: np.ndarray | None = None, iters: int = 10,
                     eps: float = 1e-9) -> np.ndarray:
    """Per point, the weighted geometric median argmin_x sum_i w_i |x - P_i| of m candidate
    positions: P (m, n, 3), w (m,) (default equal) -> (n, 3). Weiszfeld's iterations from
    the coordinate-wise median."""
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


def synchronize(maps: dict, V: dict, cost: dict | None = None, max_via: int = 24,
                min_via: int = 2, avoid=()) -> dict:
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

    Returns (A, B) -> {"T": (n_A,) map, "via": how many paths voted besides the direct map
    (0: kept as it was), "changed": share of A's vertices whose image changed,
    "consistency_before", "consistency_after": ``disagreement`` of the direct and of the
    new map with the composed ones}."""
    legs = Legs(maps, V)
    names = sorted({n for p in maps for n in p})
    cost = cost or {}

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
                           "consistency_after": float("nan")}
            continue
        composed = [compose(legs(A, C), legs(C, B)) for C in via]
        P = np.stack([V[B][T] for T in [T_AB, *composed]])  # (m, n_A, 3)
        c = np.array([leg_cost(A, B)] + [leg_cost(A, C) + leg_cost(C, B) for C in via])
        w = 1.0 / c ** 2 if np.isfinite(c).all() and (c > 0).all() else np.ones(len(c))
        T = nearest(geometric_median(P, w), V[B])  # (n_A,)
        diag = float(np.linalg.norm(V[B].max(0) - V[B].min(0)))
        out[(A, B)] = {"T": T, "via": len(via), "changed": float((T != T_AB).mean()),
                       "consistency_before": disagreement(P[0], P[1:], diag),
                       "consistency_after": disagreement(V[B][T], P[1:], diag)}
    return out


def consensus(maps: dict, V: dict, cost: dict | None = None, avoid=(),
              disagree: float = 0.0) -> tuple[dict, dict]:
    """``synchronize`` with the shapes of ``avoid`` (failed fits) no intermediates, and,
    where ``disagree`` > 0, also the shapes whose maps disagree with the collection
    (``disagreeing`` above it, measured with every path but ``avoid``'s): the consensus is
    made again without them. Each result's "consistency_before" stays the one measured with
    those paths. Returns (the results as ``synchronize``'s, {name: median disagreement} of
    the shapes left out for it, none of ``avoid``)."""
    avoid = set(avoid)
    fixed = synchronize(maps, V, cost, avoid=avoid)
    _, doubted = disagreeing(fixed, disagree)
    doubted = {n: m for n, m in doubted.items() if n not in avoid}
    if doubted:
        again = synchronize(maps, V, cost, avoid=avoid | set(doubted))
        fixed = {p: r | {"consistency_before": fixed[p]["consistency_before"]}
                 for p, r in again.items()}
    return fixed, doubted
