"""Interpolation-guided template fitting and the kNN-graph fallback (paper appendix B.1).

The template is carried to an input through the T shapes that the implicit generator
decodes on the latent line between them: register to the first, start the next from that
result, and so on, then register to the input itself. Where that direct path fails the
quality test, the input is reached through other inputs instead: a kNN graph over the
latent codes, shortest paths from the template, and the same guided fitting along each
edge of the path (composing along the path is carrying the deformed template on).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

from gencorres.registration.arap import ArapResult, arap_icp

# lighter registrations between consecutive (close) intermediate shapes
STEP_SCHEDULE = (10.0, 3.0, 1.0)
FINAL_SCHEDULE = (50.0, 20.0, 8.0, 3.0, 1.0)


@dataclass
class Quality:
    """The test a fitted template must pass: residual (mean distance to the target, in units
    of the template's mean edge length), coverage (share of vertices with a kept pair),
    distortion (mean |log edge-length ratio| from the template) and geodesic distortion of
    the map template -> target that the fit gives (geometry/geodesic.isometry_distortion,
    the one of the four that sees a part of the template on the wrong part of the target)."""

    max_residual: float = 1.0
    min_coverage: float = 0.5
    max_distortion: float = 0.25
    max_geodesic: float = 0.10
    ambiguous_margin: float = 0.10
    ambiguous_apart: float = 0.05
    geodesic_on_points: bool = False
    max_geodesic_points: float = 0.15
    far_margin: float = 0.50
    far_apart: float = 0.15
    outvoted_margin: float = 1.0

    @classmethod
    def from_config(cls, cfg: dict) -> "Quality":
        """The test with the limits of a [stage2] configuration section."""
        return cls(cfg["max_residual"], cfg["min_coverage"], cfg["max_distortion"],
                   cfg["max_geodesic"], cfg["ambiguous_margin"], cfg["ambiguous_apart"],
                   cfg["geodesic_on_points"], cfg["max_geodesic_points"],
                   cfg.get("ambiguous_far_margin", cls.far_margin),
                   cfg.get("ambiguous_far_apart", cls.far_apart),
                   cfg.get("ambiguous_outvoted_margin", cls.outvoted_margin))

    def failures(self, r: ArapResult, edge: float, geodesic: float,
                 rivals: list | None = None, points: bool = False) -> list[str]:
        """What the fit fails, in words ([] when it passes). ``points``: the target is a
        point cloud, whose geodesic distortion (on its kNN graph, which runs higher) is held
        to ``max_geodesic_points`` instead, or to ``max_geodesic`` with
        ``geodesic_on_points`` (at 0.10 it named right clouds). ``rivals``: the other
        hypotheses as stage II's ``carry`` reports them ({"hypothesis", "margin": how much
        worse its score is, as a share, "apart": its mean distance from the kept fit, in
        sqrt(area) of the template}); one within ``ambiguous_margin`` that lies farther than
        ``ambiguous_apart`` makes the fit ambiguous (measured on the merged-limb scans: the
        three fits that were wrong, 7.8-20.3, and no right one). A rival that is no rigid
        restart, within ``far_margin`` and farther than ``far_apart``, does too: a fit the
        other starts put somewhere else entirely is not settled by a moderately better
        score (on hard12 as merged-limb scans, scans with holes and clouds, it named three
        passed fits 0.09-0.14 sqrt(area) from the truth, one of them a body wrong in all
        its pairs, and no passed fit nearer the truth than 0.09; rigid restarts always lie
        far and stay under the first rule only; docs/benchmarks.md, "Stage II: a rival
        that lies far"). And two such rivals, each within ``outvoted_margin`` (1.0: less than
        twice the kept score) and farther than ``far_apart``: the fit is outvoted, both
        other starts put it elsewhere (on hard12's merged-limb scans a body wrong in all its
        pairs, 28.7, kept a spectral fit 0.142 sqrt(area) from the truth with path and
        direct at margins 0.505 and 0.515, 0.22-0.23 away, where right cloud fits had a
        single far rival at 0.505 and 0.515; docs/benchmarks.md, "Stage II: a fit the
        other starts outvote")."""
        rivals = rivals or []
        # the rivals that are no rigid restart and lie far from the fit (rules 2 and 3)
        away = [c for c in rivals if not is_turn(c["hypothesis"]) and c["apart"] > self.far_apart]
        out = []
        for c in rivals:
            near = c["margin"] < self.ambiguous_margin and c["apart"] > self.ambiguous_apart
            if near or (c in away and c["margin"] < self.far_margin):
                out.append(f"ambiguous: {c['hypothesis']} scores within {100 * c['margin']:.0f} "
                           f"% of it but lies {c['apart']:.2f} sqrt(area) away")
                break
        outvoted = [c for c in away if c["margin"] < self.outvoted_margin]
        if not out and len(outvoted) >= 2:
            out.append("ambiguous: " + " and ".join(
                f"{c['hypothesis']} ({100 * c['margin']:.0f} % worse, {c['apart']:.2f} "
                "sqrt(area) away)" for c in outvoted[:2]) + " agree it lies elsewhere")
        if r.residual / edge > self.max_residual:
            out.append(f"residual {r.residual / edge:.2f} > {self.max_residual} edge lengths")
        if r.coverage < self.min_coverage:
            out.append(f"coverage {r.coverage:.2f} < {self.min_coverage}")
        if r.distortion > self.max_distortion:
            out.append(f"stretch {r.distortion:.3f} > {self.max_distortion}")
        limit = self.max_geodesic if self.geodesic_on_points or not points \
            else self.max_geodesic_points
        if geodesic > limit:
            out.append(f"geodesic distortion {geodesic:.3f} > {limit}")
        return out


TURN = "turn"  # stage II's rigid restarts are named TURN + k ("turn1", "turn2": rigid_starts)


def is_turn(hypothesis: str) -> bool:
    """Whether a stage II hypothesis is a rigid restart (the template turned about its
    centre, :func:`rigid_starts`), which the choice between hypotheses and the quality
    test treat apart."""
    return hypothesis.startswith(TURN)


def fit_score(r: ArapResult, edge: float) -> float:
    """Lower is better: residual in mean edge lengths, plus the share of vertices without a
    target, plus distortion. Used to choose between two fits of the same template to the
    same target."""
    return r.residual / edge + (1.0 - r.coverage) + r.distortion


def fit_scores(V: np.ndarray, F: np.ndarray, fits: list, P: np.ndarray, PF: np.ndarray | None,
               geodesic_weight: float = 5.0, area: float | None = None,
               skip: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Lower is better, no ground truth: ``fit_score`` (how closely each fit of the template
    (V (n, 3), F) lies on the target P (p, 3), how much it stretched) plus
    ``geodesic_weight`` times the geodesic distortion of the map template -> target that the
    fit gives (geometry/geodesic.isometry_distortion: high where a part of the template
    landed on the wrong part of the target, however well the surfaces overlap). ``PF``:
    the target's faces (None: a point cloud, whose ``area`` must then be given); ``skip``
    (bool (p,)): target points that stand for nothing (a partial scan's rim). -> (scores
    (k,), geodesic distortions (k,)) for the k ``fits`` (ArapResult)."""
    from gencorres.geometry.geodesic import isometry_distortion
    from gencorres.geometry.mesh import mean_edge_length
    from gencorres.geometry.nearest import Nearest

    edge = mean_edge_length(V, F)
    near = Nearest(P)
    maps = [near(r.V)[0] for r in fits]  # (n,) template vertex -> target point
    geo, _, _ = isometry_distortion(V, F, P, PF, maps, area_B=area, skip_B=skip)
    geo = np.asarray(geo, dtype=np.float64)
    fs = np.array([fit_score(r, edge) for r in fits])
    return fs + geodesic_weight * geo, geo


def box_rotations() -> np.ndarray:
    """The 24 rotations of a box onto itself (signed permutation matrices of determinant
    +1), identity first: (24, 3, 3)."""
    from itertools import permutations, product

    out = [np.eye(3)]
    for perm in permutations(range(3)):
        for signs in product((1.0, -1.0), repeat=3):
            G = np.zeros((3, 3))
            G[np.arange(3), perm] = signs
            if np.linalg.det(G) > 0 and not np.allclose(G, np.eye(3)):
                out.append(G)
    return np.stack(out)


def rotation_samples() -> np.ndarray:
    """Rotations spread over all of SO(3): those of a box (24) and of an icosahedron (60),
    the ones they share once; every rotation lies within 45 degrees of one of them.
    Identity first: (r, 3, 3)."""
    from scipy.spatial.transform import Rotation

    out = list(box_rotations())
    for R in Rotation.create_group("I").as_matrix():
        if min(np.abs(R - Q).max() for Q in out) > 1e-6:
            out.append(R)
    return np.stack(out)


def rotation_angle(R1: np.ndarray, R2: np.ndarray) -> float:
    """Degrees between two rotations (3, 3)."""
    return float(np.degrees(np.arccos(np.clip((np.trace(R1 @ R2.T) - 1.0) / 2.0, -1.0, 1.0))))


def two_sided(X: np.ndarray, to_target, P_sub: np.ndarray, cap: float) -> float:
    """How far a rigid placement X (q, 3) lies from a target: the mean distance from X to
    the target (``to_target``, its Nearest) plus from the target's points ``P_sub`` (p, 3)
    to X, each distance capped at ``cap`` (far misses count the same). Lower is better."""
    from gencorres.geometry.nearest import Nearest

    d_xp = np.minimum(to_target(X)[1], cap).mean()
    d_px = np.minimum(Nearest(X)(P_sub)[1], cap).mean()
    return float(d_xp + d_px)


def screen_rotations(X: np.ndarray, target: tuple, screen_points: int = 1500,
                     identity: bool = False) -> list[tuple]:
    """X (n, 3) turned about its centre by each of the 72 ``rotation_samples`` (the
    identity only where ``identity``), each moved onto the target (points (p, 3), normals
    (p, 3) or None) by rigid ICP on ``screen_points`` farthest points of X, and scored by
    a two-sided mean distance (capped at a tenth of the target's size). -> [(score, R (3, 3),
    t (3,)) with X @ R.T + t the placement], best first."""
    from gencorres.geometry.mesh import farthest_points
    from gencorres.geometry.nearest import Nearest
    from gencorres.registration.arap import kabsch, rigid_align

    P, N = target
    c = X.mean(0)
    sub = farthest_points(X, min(screen_points, len(X)))  # (q,)
    to_target, scale = Nearest(P), float(np.linalg.norm(np.ptp(P, axis=0)))
    cap = 0.1 * scale  # distances beyond a tenth of the target's size all count the same
    P_sub = P[farthest_points(P, min(screen_points, len(P)))]
    found = []
    for R in rotation_samples()[0 if identity else 1:]:
        Xk = (X[sub] - c) @ R.T + P.mean(0)
        Xk = rigid_align(Xk, to_target, 0.3 * scale, N)
        Rk, tk = kabsch(X[sub], Xk)
        found.append((two_sided(Xk, to_target, P_sub, cap), Rk, tk))
    found.sort(key=lambda f: f[0])
    return found


def rigid_starts(X: np.ndarray, target: tuple, keep: int = 2, min_angle: float = 30.0,
                 screen_points: int = 1500) -> list[np.ndarray]:
    """Other rigid placements of the template, now at X (n, 3), on the target (points
    (p, 3), normals (p, 3) or None): the ``keep`` best of ``screen_rotations`` (the template
    facing another way, upside down, lying on its side), refined by rigid ICP on all of its
    vertices, whose rotations differ from each other and from X's own by more than
    ``min_angle`` degrees. For the cases where the fit from X itself may have fallen into
    the wrong minimum. -> a list of (n, 3) starts, best first."""
    from gencorres.geometry.nearest import Nearest
    from gencorres.registration.arap import rigid_align

    P, N = target
    to_target, scale = Nearest(P), float(np.linalg.norm(np.ptp(P, axis=0)))
    chosen, rots = [], [np.eye(3)]
    for _, Rk, tk in screen_rotations(X, target, screen_points):
        if all(rotation_angle(Rk, Q) > min_angle for Q in rots):
            chosen.append(rigid_align(X @ Rk.T + tk, to_target, 0.3 * scale, N))
            rots.append(Rk)
        if len(chosen) == keep:
            break
    return chosen


def guided_fit(V: np.ndarray, F: np.ndarray, start: np.ndarray, path: list,
               target: tuple, rest: np.ndarray | None = None, step_iters: int = 5,
               unoriented: bool = False, rim: np.ndarray | None = None):
    """Carry the template (rest vertices ``V`` (n,3), faces F), currently at ``start`` (n,3),
    through ``path`` (a list of (points (p,3), normals (p,3)) or None where a shape could not
    be decoded) onto ``target`` (points, normals).

    Returns (result of the last registration, number of missing path shapes). The ARAP rest
    state is the template itself (``rest``, default V), so distortion is measured from it.
    ``unoriented``: the target's normals may flip sign (``arap_icp``); the path shapes,
    decoded surfaces, are oriented. ``rim``: the target's points that pull nothing onto
    them (``arap_icp``; a partial scan's boundary); the decoded path shapes are closed."""
    rest = V if rest is None else rest
    X = start
    missing = 0
    for item in path:
        if item is None:
            missing += 1
            continue
        P, N = item
        X = arap_icp(rest, F, P, N, init=X, schedule=STEP_SCHEDULE, iters=step_iters).V
    P, N = target
    return arap_icp(rest, F, P, N, init=X, schedule=FINAL_SCHEDULE,
                    unoriented=unoriented, rim=rim), missing


def knn_graph(Z: np.ndarray, k: int) -> sp.csr_matrix:
    """Symmetric kNN graph over latent codes Z (S, d), weighted by latent distance: (S, S)
    sparse, memory O(S k) (the search runs in blocks, never S x S x d)."""
    from gencorres.geometry.nearest import Nearest

    S = len(Z)
    k = min(k, S - 1)
    idx, dist = Nearest(Z).knn(Z, k + 1)  # (S, k + 1), nearest first
    own = idx == np.arange(S)[:, None]  # each row's own index, wherever ties put it
    keep = ~own
    keep[own.sum(1) == 0, -1] = False  # a duplicate code pushed itself out: drop the last
    nbr = idx[keep].reshape(S, k)
    w = dist[keep].reshape(S, k)
    rows = np.repeat(np.arange(S), k)
    W = sp.coo_matrix((w.ravel(), (rows, nbr.ravel())), shape=(S, S)).tocsr()
    return W.maximum(W.T).tocsr()


def latent_waypoints(Z: np.ndarray, z0: np.ndarray, z1: np.ndarray, k: int) -> np.ndarray:
    """The latent codes a path from z0 to z1 (d,) passes through on the way, among Z (S, d)
    (the training codes, augmentation shapes' included): the shortest path in the kNN
    graph of {z0, z1} and Z weighted by squared latent distance, so that it follows the
    codes near the segment (where the generator has seen shapes) rather than cutting across
    empty latent space. -> (w, d), w = 0 where the straight line is shortest."""
    nodes = np.vstack([z0[None], z1[None], Z])
    W = knn_graph(nodes, k)
    W.data = W.data ** 2
    _, pred = dijkstra(W, directed=False, indices=0, return_predecessors=True)
    pred[0] = -9999
    if pred[1] < 0:  # not connected: the straight line
        return np.zeros((0, Z.shape[1]))
    return nodes[path_to(pred.astype(np.int64), 1)[1:-1]]


def polyline_points(Z: np.ndarray, n: int) -> np.ndarray:
    """``n`` points spread evenly by arc length over the interior of the polyline through
    the rows of Z (m, d), ends excluded: (n, d)."""
    seg = np.linalg.norm(np.diff(Z, axis=0), axis=1)  # (m - 1,)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s = cum[-1] * np.arange(1, n + 1) / (n + 1)
    i = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
    t = (s - cum[i]) / np.maximum(seg[i], 1e-12)
    return Z[i] + t[:, None] * (Z[i + 1] - Z[i])


def shortest_path_parents(W: sp.csr_matrix, source: int, allowed: np.ndarray) -> np.ndarray:
    """Parent of every node on the shortest paths from ``source`` in W, where only the nodes
    in ``allowed`` (bool (S,)) may be passed through (the failed ones may only be reached).
    -9999 marks unreachable nodes and the source."""
    keep = allowed.astype(np.float64)
    keep[source] = 1.0
    Wc = (sp.diags(keep) @ W).tocsr()  # a failed node keeps its incoming edges only
    Wc.eliminate_zeros()
    _, pred = dijkstra(Wc, directed=True, indices=source, return_predecessors=True)
    pred[source] = -9999
    return pred.astype(np.int64)


def path_to(pred: np.ndarray, node: int) -> list[int]:
    """Nodes from the source to ``node`` following predecessors (source first)."""
    out = [node]
    while pred[out[-1]] >= 0:
        out.append(int(pred[out[-1]]))
    return out[::-1]
