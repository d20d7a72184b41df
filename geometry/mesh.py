"""Triangle-mesh basics, numpy in and numpy out.

Shapes: ``V`` is (n, 3) float vertex positions, ``F`` is (m, 3) int vertex indices.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components


def scatter_add(index: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    """out[index[r]] += values[r] over the rows of values (k, ...), into n rows: np.add.at's
    sum by one bincount per component, an order of magnitude faster. -> (n, ...) float64"""
    values = np.asarray(values, dtype=np.float64)
    flat = values.reshape(len(values), -1)  # (k, c)
    out = np.empty((n, flat.shape[1]))
    for c in range(flat.shape[1]):
        out[:, c] = np.bincount(index, weights=flat[:, c], minlength=n)
    return out.reshape((n,) + values.shape[1:])


def face_areas(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Area of every triangle. (n,3), (m,3) -> (m,)"""
    e1 = V[F[:, 1]] - V[F[:, 0]]  # (m, 3)
    e2 = V[F[:, 2]] - V[F[:, 0]]  # (m, 3)
    return 0.5 * np.linalg.norm(np.cross(e1, e2), axis=1)


def surface_area(V: np.ndarray, F: np.ndarray) -> float:
    """Total area of the mesh."""
    return float(face_areas(V, F).sum())


def area_of(V: np.ndarray, F: np.ndarray | None, k: int = 8) -> float:
    """A shape's surface area: exact for a mesh; for a point cloud (p, 3) the sum over its
    points of pi r_k^2 / k (r_k: the distance to the k-th nearest point), which a uniform
    sample of a surface makes its area. Pose changes area little, unlike height or radius."""
    if F is not None:
        return surface_area(V, F)
    return float(point_areas(V, k).sum())


def point_areas(P: np.ndarray, k: int = 8) -> np.ndarray:
    """The surface each point of a sample P (p, 3) stands for: pi r_k^2 / k, r_k the
    distance to its k-th nearest point (k points share the disc of radius r_k). Samples
    are rarely uniform (a scanner's near side; anny's vertices are 10x denser on the hands
    and face than on the torso): weighting by this makes a sum over the points an integral
    over the surface. -> (p,) float64"""
    from gencorres.geometry.nearest import kth_distance

    return np.pi * kth_distance(P, k) ** 2 / k


def unique_edges(F: np.ndarray, return_counts: bool = False):
    """Undirected edges, each once, as (e, 2) with i < j; with ``return_counts`` also how
    many faces share each, (e,) (1 on a boundary, 2 inside a manifold surface)."""
    E = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]], axis=0)  # (3m, 2)
    E = np.sort(E, axis=1)
    return np.unique(E, axis=0, return_counts=return_counts)


def mean_edge_length(V: np.ndarray, F: np.ndarray) -> float:
    """Mean length of the mesh's (undirected) edges."""
    E = unique_edges(F)
    return float(np.mean(np.linalg.norm(V[E[:, 0]] - V[E[:, 1]], axis=1)))


def edge_graph(V: np.ndarray, F: np.ndarray) -> sp.csr_matrix:
    """Symmetric sparse (n, n) matrix of edge lengths (the Dijkstra graph)."""
    E = unique_edges(F)
    w = np.linalg.norm(V[E[:, 0]] - V[E[:, 1]], axis=1)
    n = len(V)
    G = sp.coo_matrix((w, (E[:, 0], E[:, 1])), shape=(n, n)).tocsr()
    return (G + G.T).tocsr()


def components(n: int, F: np.ndarray) -> np.ndarray:
    """Connected-component label of every vertex (isolated vertices get their own)."""
    E = unique_edges(F)
    A = sp.coo_matrix((np.ones(len(E)), (E[:, 0], E[:, 1])), shape=(n, n))
    _, labels = connected_components(A, directed=False)
    return labels


def submesh(V: np.ndarray, F: np.ndarray, keep: np.ndarray):
    """Keep the vertices where ``keep`` (bool (n,)) holds and the faces made of them only.

    Returns (V_kept, F_reindexed, kept_indices)."""
    kept = np.flatnonzero(keep)
    new_index = -np.ones(len(V), dtype=np.int64)
    new_index[kept] = np.arange(len(kept))
    F_new = new_index[F]
    F_new = F_new[(F_new >= 0).all(axis=1)]
    return V[kept], F_new, kept


def largest_component(V: np.ndarray, F: np.ndarray):
    """The connected component with most vertices. Returns (V, F, kept_indices)."""
    labels = components(len(V), F)
    return submesh(V, F, labels == np.bincount(labels).argmax())


def handles_and_holes(V: np.ndarray, F: np.ndarray) -> tuple[int, int]:
    """(genus g, boundary loops b) of the largest piece, from its Euler characteristic
    chi = V - E + F = 2 - 2g - b: a clean closed body is (0, 0), a scan whose arm merged
    with the torso (1, 0), a hole adds a loop. Non-manifold edges (which Poisson meshes can
    have) make it an estimate, never below 0."""
    V, F, _ = largest_component(V, F)
    edges, uses = unique_edges(F, return_counts=True)  # (e, 2), (e,)
    border = edges[uses == 1]  # (k, 2)
    b = 0
    if len(border):
        n = len(V)
        A = sp.coo_matrix((np.ones(len(border)), (border[:, 0], border[:, 1])), shape=(n, n))
        labels = connected_components(A, directed=False)[1]
        b = len(np.unique(labels[np.unique(border)]))
    chi = len(V) - len(edges) + len(F)
    return max(0, (2 - chi - b) // 2), b


def rim(n: int, F: np.ndarray) -> np.ndarray:
    """Vertices of a mesh that are no surface data on their own: those on a boundary (an
    edge used by one face: the rim of a hole or of a missing hand, where the closest point
    of everything over the gap lands) and the loose ones (in no face). bool (n,)."""
    edges, uses = unique_edges(F, return_counts=True)  # (e, 2), (e,)
    out = np.ones(n, dtype=bool)
    out[np.unique(F)] = False
    out[edges[uses == 1].ravel()] = True
    return out


def surface_vertex(V: np.ndarray, F: np.ndarray | None) -> np.ndarray:
    """For every vertex of a mesh (V (n, 3), F (m, 3)), itself where it is in a face, else
    the nearest vertex that is (a scan's loose vertices: debris, or what a hole left), so
    that a map indexed ``surface_vertex(V, F)[T]`` points at the surface only. F None (a
    point cloud): every point itself but its strays (geometry/points.inliers), which take
    the nearest inlier. -> (n,) int64."""
    from gencorres.geometry.nearest import Nearest

    out = np.arange(len(V), dtype=np.int64)
    used = np.zeros(len(V), dtype=bool)  # (n,) on the surface
    if F is None or not len(F):
        from gencorres.geometry.points import inliers

        used[inliers(V)] = True
    else:
        used[np.unique(F)] = True
    if used.all() or not used.any():
        return out
    on = np.flatnonzero(used)
    out[~used] = on[Nearest(V[on])(V[~used])[0]]
    return out


def remove_degenerate_faces(F: np.ndarray) -> np.ndarray:
    """Drop faces that repeat a vertex."""
    ok = (F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 2] != F[:, 0])
    return F[ok]


def adjacency(n: int, F: np.ndarray) -> sp.csr_matrix:
    """Boolean (n, n) vertex adjacency of the mesh edges."""
    E = unique_edges(F)
    A = sp.coo_matrix((np.ones(len(E), dtype=bool), (E[:, 0], E[:, 1])), shape=(n, n))
    return (A + A.T).tocsr()


def k_ring(n: int, F: np.ndarray, k: int) -> sp.csr_matrix:
    """Boolean (n, n): row i marks every vertex within k edges of i (i included)."""
    A = adjacency(n, F).astype(np.int32)
    R = sp.identity(n, dtype=np.int32, format="csr")
    for _ in range(k):
        R = R + R @ A
    R.data[:] = 1
    return R.astype(bool).tocsr()


def nearest_in_rows(R: sp.csr_matrix, rows: np.ndarray, V: np.ndarray,
                    points: np.ndarray) -> np.ndarray:
    """For each query q, the column j of row ``rows[q]`` of R nearest to ``points[q]``.

    R: (r, n) sparse candidate sets, rows: (q,), V: (n, 3) candidate positions,
    points: (q, 3) -> (q,) int. Vectorized over all (query, candidate) pairs."""
    R = R.tocsr()
    starts, counts = R.indptr[rows], np.diff(R.indptr)[rows]  # (q,), (q,)
    offsets = np.cumsum(counts) - counts  # (q,) start of each query's block
    flat = np.repeat(starts - offsets, counts) + np.arange(counts.sum())  # (sum counts,)
    cand = R.indices[flat]
    query = np.repeat(np.arange(len(rows)), counts)
    d = np.linalg.norm(V[cand] - points[query], axis=1)
    order = np.lexsort((d, query))  # by query, then distance
    first = order[offsets]  # the nearest candidate of each query
    return cand[first]


def graph_laplacian(n: int, F: np.ndarray) -> sp.csr_matrix:
    """Combinatorial graph Laplacian L (n, n): L_ii = degree of i, L_ij = -1 on edges."""
    A = adjacency(n, F).astype(np.float64)
    deg = np.asarray(A.sum(axis=1)).ravel()
    return (sp.diags(deg) - A).tocsr()


def directed_edges(F: np.ndarray) -> np.ndarray:
    """Every edge in both directions, (2e, 2): rows (i, j) for j in the 1-ring N_i of i."""
    E = unique_edges(F)
    return np.concatenate([E, E[:, ::-1]], axis=0)


def vertex_normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals of a mesh. (n,3), (m,3) -> (n,3)"""
    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])  # (m, 3), |fn| = 2 area
    N = scatter_add(np.asarray(F).ravel(), np.repeat(fn, 3, axis=0), len(V))  # (n, 3)
    return N / np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-30)


def closest_points(V: np.ndarray, F: np.ndarray, Q: np.ndarray) -> dict:
    """The closest point on the triangle mesh (V (n, 3), F (m, 3)) of each query Q (q, 3),
    by Open3D's RaycastingScene (float32 inside): a dict of ``points`` (q, 3), ``face``
    (q,) int64, ``W`` (q, 3) barycentric weights (point = sum_c W[:, c] V[F[face, c]]) and
    ``normals`` (q, 3), the closest face's unit normal."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(V, dtype=np.float32)),
                        o3d.core.Tensor(np.ascontiguousarray(F, dtype=np.uint32)))
    r = scene.compute_closest_points(o3d.core.Tensor(np.ascontiguousarray(Q, dtype=np.float32)))
    uv = r["primitive_uvs"].numpy().astype(np.float64)  # point = (1-u-v) v0 + u v1 + v v2
    W = np.clip(np.column_stack([1.0 - uv.sum(axis=1), uv[:, 0], uv[:, 1]]), 0.0, 1.0)
    return {"points": r["points"].numpy().astype(np.float64),
            "face": r["primitive_ids"].numpy().astype(np.int64),
            "W": W / W.sum(axis=1, keepdims=True),
            "normals": r["primitive_normals"].numpy().astype(np.float64)}


def closest_barycentric(V: np.ndarray, F: np.ndarray, Q: np.ndarray):
    """The closest point on the mesh (V, F) of each query (q, 3), as (face index (q,),
    barycentric weights (q, 3)): point = sum_c W[:, c] V[F[face, c]]."""
    hit = closest_points(V, F, Q)
    return hit["face"], hit["W"]


def barycentric_matrix(V: np.ndarray, F: np.ndarray, Q: np.ndarray) -> sp.csr_matrix:
    """Sparse (q, n) interpolation matrix: row k holds the barycentric weights of the closest
    point of Q[k] on the mesh (V (n,3), F), so that M @ X carries any per-vertex field X of
    the mesh to the queries."""
    face, W = closest_barycentric(V, F, Q)
    rows = np.repeat(np.arange(len(Q)), 3)
    return sp.csr_matrix((W.ravel(), (rows, F[face].ravel())), shape=(len(Q), len(V)))


def farthest_points(V: np.ndarray, k: int) -> np.ndarray:
    """k vertices spread over V by farthest-point sampling from vertex 0 (deterministic)."""
    k = min(k, len(V))
    chosen = np.empty(k, dtype=np.int64)
    chosen[0] = 0
    d = np.linalg.norm(V - V[0], axis=1)  # (n,) distance to the chosen set
    for i in range(1, k):
        chosen[i] = int(d.argmax())
        np.minimum(d, np.linalg.norm(V - V[chosen[i]], axis=1), out=d)
    return np.sort(chosen)


def weld(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge vertices with identical coordinates (STL stores every triangle's corners
    apart), keeping the first occurrence's order; faces that collapse are dropped.
    (n, 3), (m, 3) -> (V (n', 3), F (m', 3))"""
    _, first, inverse = np.unique(V, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first)  # unique rows in the order they first appear
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return V[first[order]], remove_degenerate_faces(rank[inverse.ravel()][F])
