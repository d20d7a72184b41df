"""Geodesic distances on triangle meshes, computed only for the rows that are needed.

Three methods, one call (numpy in, numpy out):

- ``heat`` (default): the heat method of Crane et al. through potpourri3d (geometry-central,
  MIT), with the intrinsic-Delaunay "robust" Laplacian so that poor scans and
  non-manifold meshes still work. One factorization per mesh, then ~1 ms per source row
  on a 5k-vertex body. On our synthetic bodies its distances are within about 1 % of the
  exact ones on average (signed), 3 % in absolute value.
- ``exact``: the exact MMP algorithm (Mitchell-Mount-Papadimitriou, Kirsanov's
  implementation) through pygeodesic (MIT). Exact polyhedral distances, ~45 ms per source
  row on a 5k-vertex body: use it for final numbers on small sets.
- ``dijkstra``: shortest paths on the edge graph (scipy). The floor of the literature:
  4-8 % longer than the exact distances on our bodies.

Distances between vertices in different connected components are infinite; they are
returned as the largest finite distance of that row, so that an error across components
counts as a large but finite error.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse.csgraph import dijkstra

from gencorres.geometry.mesh import components, edge_graph

METHODS = ("heat", "exact", "dijkstra")


def geodesic_rows(V: np.ndarray, F: np.ndarray, sources: np.ndarray,
                  method: str = "heat") -> np.ndarray:
    """Geodesic distances from each source vertex to every vertex.

    V: (n, 3) float, F: (m, 3) int, sources: (s,) int -> (s, n) float64."""
    V = np.ascontiguousarray(V, dtype=np.float64)
    F = np.ascontiguousarray(F, dtype=np.int64)
    sources = np.asarray(sources, dtype=np.int64)
    n = len(V)
    used = np.unique(F)
    if len(used) < n and method != "dijkstra":
        # loose vertices (a scan's holes, outliers): the solvers drop or mis-size them;
        # solve on the referenced ones, the loose ones unreachable (as another component)
        new = -np.ones(n, dtype=np.int64)
        new[used] = np.arange(len(used))
        D = np.full((len(sources), n), np.inf)
        D[np.arange(len(sources)), sources] = 0.0
        on = new[sources] >= 0
        if on.any():
            D[np.ix_(on, used)] = geodesic_rows(V[used], new[F], new[sources[on]], method)
        return _finite_rows(D)
    if method == "heat":
        import potpourri3d as pp3d

        solver = pp3d.MeshHeatMethodDistanceSolver(V, F, t_coef=1.0, use_robust=True)
        D = np.empty((len(sources), n))
        for r, s in enumerate(sources):
            D[r] = solver.compute_distance(int(s))
    elif method == "exact":
        from pygeodesic import geodesic

        algo = geodesic.PyGeodesicAlgorithmExact(V, F.astype(np.int32))
        D = np.empty((len(sources), n))
        for r, s in enumerate(sources):
            D[r], _ = algo.geodesicDistances(np.array([s]), None)
    elif method == "dijkstra":
        D = dijkstra(edge_graph(V, F), directed=False, indices=sources)
    else:
        raise ValueError(f"unknown geodesic method {method!r}; choose from {METHODS}")
    labels = components(n, F)
    if labels.max() > 0:  # several components: across them the distance is infinite
        D[labels[sources][:, None] != labels[None, :]] = np.inf
    D[~np.isfinite(D) | (D > 1e30)] = np.inf
    return _finite_rows(D)


def _finite_rows(D: np.ndarray) -> np.ndarray:
    """Distances (s, n) with every infinite entry (an unreachable point) replaced by its
    row's largest finite distance."""
    if np.isinf(D).any():
        finite_max = np.where(np.isfinite(D), D, -np.inf).max(axis=1, keepdims=True)
        D = np.where(np.isfinite(D), D, finite_max)
    return D


def point_cloud_rows(V: np.ndarray, sources: np.ndarray, k: int = 10,
                     hang: int = 4) -> np.ndarray:
    """Geodesic distances on a point cloud: shortest paths on the symmetric k-nearest-
    neighbour graph of its inliers (``geometry/points.inliers``; a stray point's edges
    would be shortcuts between parts of the body that lie apart), each stray point hung
    from its ``hang`` nearest inliers (reached through them, never passed through).
    V (n, 3), sources (s,) -> (s, n), unreachable points as in ``geodesic_rows`` (the
    row's largest finite distance)."""
    import scipy.sparse as sp

    from gencorres.geometry.nearest import Nearest
    from gencorres.geometry.points import inliers

    V = np.asarray(V, dtype=np.float64)
    sources = np.asarray(sources, dtype=np.int64)
    kept = inliers(V)  # (q,)
    q = len(kept)
    nn = Nearest(V[kept])
    idx, dist = nn.knn(V[kept], k + 1)  # (q, k + 1), itself first
    G = sp.coo_matrix((dist[:, 1:].ravel(), (np.repeat(np.arange(q), k), idx[:, 1:].ravel())),
                      shape=(q, q)).tocsr()
    G = G.maximum(G.T)
    if q == len(V):
        return _finite_rows(dijkstra(G, directed=False, indices=sources))
    pos = np.full(len(V), -1, dtype=np.int64)  # (n,) each inlier's graph node, -1 a stray
    pos[kept] = np.arange(q)
    stray = np.flatnonzero(pos < 0)  # (t,)
    h = min(hang, q)
    at, off = nn.knn(V[stray], h)  # (t, h) a stray's nearest inliers (graph nodes), how far
    which = np.full(len(V), -1, dtype=np.int64)  # (n,) each stray's row of ``at``
    which[stray] = np.arange(len(stray))
    # the h graph nodes each source starts from, with the hop to each: an inlier its own
    # node h times over (no hop), a stray its h nearest inliers
    own = pos[sources] >= 0  # (s,)
    starts = np.where(own[:, None], pos[sources][:, None], at[which[sources]])  # (s, h)
    lead = np.where(own[:, None], 0.0, off[which[sources]])  # (s, h)
    nodes, inv = np.unique(starts, return_inverse=True)
    D_nodes = dijkstra(G, directed=False, indices=nodes)  # (u, q)
    rows = (D_nodes[inv.reshape(starts.shape)] + lead[:, :, None]).min(axis=1)  # (s, q)
    D = np.empty((len(sources), len(V)))  # (s, n)
    D[:, kept] = rows
    D[:, stray] = (rows[:, at] + off[None]).min(axis=2)  # (s, t) through its inliers
    D[np.arange(len(sources)), sources] = 0.0
    return _finite_rows(D)


def isometry_distortion(VA: np.ndarray, FA: np.ndarray, VB: np.ndarray, FB: np.ndarray | None,
                        maps: list, n_sources: int = 24, area_B: float | None = None,
                        skip_B: np.ndarray | None = None):
    """How far vertex maps A -> B are from isometries, from geodesics alone (no ground
    truth). From ``n_sources`` farthest-point vertices s of A, for each map T (n_A,):

        distortion(T) = mean over s, x of | d_A(s, x) / sqrt(area_A)
                                           - d_B(T s, T x) / sqrt(area_B) |

    A map that puts a part of A in the wrong place on B (an arm on the torso, the legs
    crossed) tears points that are close on A far apart on B, however well the surfaces
    overlap in space. B may be a point cloud (``FB`` None: geodesics on its kNN graph, and
    ``area_B`` must be given, e.g. the area of a mesh fitted to it). ``skip_B`` (bool
    (n_B,)): points of B that stand for no point of A (the rim of a partial scan, where all
    that B lacks lands): the pairs s, x that a map sends onto one are left out of its mean
    (give ``area_B`` then too: a partial B's own area is too small).
    -> (distortion (c,), D_B (c, s, n_B): the rows d_B(T s, .) / sqrt(area_B),
    s (s,): the source vertices of A)."""
    from gencorres.geometry.mesh import farthest_points, surface_area

    s = farthest_points(VA, n_sources)  # (s,)
    a_A = np.sqrt(surface_area(VA, FA))
    a_B = np.sqrt(area_B if area_B is not None else surface_area(VB, FB))
    D_A = geodesic_rows(VA, FA, s) / a_A  # (s, n_A)
    rows = np.concatenate([T[s] for T in maps])
    D_B = (geodesic_rows(VB, FB, rows) if FB is not None else point_cloud_rows(VB, rows)) / a_B
    D_B = D_B.reshape(len(maps), len(s), -1)  # (c, s, n_B)
    if skip_B is None:
        dist = np.array([np.abs(D_A - D_B[c][:, T]).mean() for c, T in enumerate(maps)])
    else:  # the mean over the pairs whose ends both land on points of B that A has
        dist = np.empty(len(maps))  # (c,)
        for c, T in enumerate(maps):
            ok = ~skip_B[T]  # (n_A,)
            w = ok[s][:, None] & ok[None, :]  # (s, n_A)
            dist[c] = (np.abs(D_A - D_B[c][:, T]) * w).sum() / max(w.sum(), 1)
    return dist, D_B, s
