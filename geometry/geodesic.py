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
    if np.isinf(D).any():
        finite_max = np.where(np.isfinite(D), D, -np.inf).max(axis=1, keepdims=True)
        D = np.where(np.isfinite(D), D, finite_max)
    return D
