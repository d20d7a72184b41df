"""SALD training data for one shape: surface samples with normals, and off-surface queries
with their unsigned distance to the shape and its gradient.

Shapes are already normalized into the unit ball (radius 0.9); the implicit grid covers
[-1, 1]^3. Meshes use Open3D's ``RaycastingScene`` for exact closest points; point clouds
use the nearest input point (Open3D KNN search). Numpy in, numpy (float32) out.
"""

from __future__ import annotations

import numpy as np

from gencorres.geometry.mesh import closest_points, face_areas, point_areas
from gencorres.geometry.nearest import Nearest, kth_distance


def sample_mesh_surface(V: np.ndarray, F: np.ndarray, n: int, rng: np.random.Generator):
    """Points uniformly distributed by area on a triangle mesh, with their face normals.

    Faces are drawn with probability proportional to area, then a uniform point in each
    drawn triangle (barycentric (u, v) folded back into the triangle when u + v > 1).
    V: (v, 3), F: (m, 3), n: number of samples -> (P (n, 3) float64, N (n, 3) unit float64)"""
    V = np.asarray(V, dtype=np.float64)
    areas = face_areas(V, F)  # (m,)
    faces = rng.choice(len(F), size=n, p=areas / areas.sum())  # (n,)
    uv = rng.random((n, 2))
    fold = uv.sum(axis=1) > 1.0
    uv[fold] = 1.0 - uv[fold]
    a, b, c = V[F[faces, 0]], V[F[faces, 1]], V[F[faces, 2]]  # (n, 3) each
    P = a + uv[:, :1] * (b - a) + uv[:, 1:] * (c - a)
    normals = np.cross(b - a, c - a)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)  # drawn faces have area > 0
    return P, normals


def sample_point_cloud(V: np.ndarray, N: np.ndarray, n: int, rng: np.random.Generator,
                       by_area: bool = True, k: int = 8):
    """Points of a point cloud with their normals, drawn in proportion to the surface each
    point stands for (``by_area``), so that the samples are uniform on the surface as a
    mesh's are (:func:`sample_mesh_surface`).

    A point's share of the surface is geometry/mesh.point_areas (its k-th neighbour's
    distance, squared). A scanner's or a body model's points are far from uniform: on anny's vertex
    clouds the spacing goes from 0.005 on the hands and face to 0.05 on the torso and legs,
    and the densest 30 % of the points cover 2 % of the surface. Drawn uniformly, those
    take most of SALD's samples and local queries; the sparse parts are under-fitted and
    the generator's surface lies off the body there. ``by_area=False``: a uniform draw,
    without replacement when the cloud has at least n points.

    V: (v, 3), N: (v, 3) normals -> (P (n, 3) float64, N (n, 3) unit float64)"""
    idx = (draw_by_area(V, n, rng, k) if by_area
           else rng.choice(len(V), size=n, replace=n > len(V)))
    P = np.asarray(V, dtype=np.float64)[idx]
    normals = np.asarray(N, dtype=np.float64)[idx]
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    return P, normals


def draw_by_area(V: np.ndarray, n: int, rng: np.random.Generator, k: int = 8) -> np.ndarray:
    """n indices into the points V (v, 3), drawn with replacement in proportion to the
    surface each stands for (geometry/mesh.point_areas); uniformly where the cloud has no
    k neighbours to tell (without replacement when it has at least n points).
    -> (n,) int64"""
    if len(V) <= k:
        return rng.choice(len(V), size=n, replace=n > len(V))
    share = point_areas(V, k)  # (v,)
    return rng.choice(len(V), size=n, p=share / share.sum())


def surface_points(V: np.ndarray, F: np.ndarray | None, n: int,
                   rng: np.random.Generator) -> np.ndarray:
    """n points spread uniformly over a shape's surface, as stage I's encoder sees it in
    training: by area on a mesh (:func:`sample_mesh_surface`), by each point's share of
    the surface on a point cloud (F None). -> (n, 3) float64"""
    if F is not None and len(F):
        return sample_mesh_surface(V, F, n, rng)[0]
    V = np.asarray(V, dtype=np.float64)
    return V[draw_by_area(V, n, rng)]


def local_sigmas(P: np.ndarray, k: int = 50) -> np.ndarray:
    """Distance from every point to its k-th nearest neighbour among P (itself excluded).

    (n, 3) -> (n,) float64; k is capped at n - 1."""
    return kth_distance(P, k)


def sald_queries(P: np.ndarray, n: int, k_local: int = 50, sigma_global: float = 0.3,
                 uniform_fraction: float = 1 / 16, rng: np.random.Generator | None = None):
    """Off-surface query points around the surface samples P, as in SALD.

    - n // 2 "local" queries: P[i] + N(0, s_i^2 I) for surface samples i drawn uniformly
      with replacement, where s_i is the distance from P[i] to its k_local-th nearest
      neighbour among P (:func:`local_sigmas`);
    - round(uniform_fraction * n) queries uniform in the grid cube [-1, 1]^3;
    - the rest "global": P[i] + N(0, sigma_global^2 I), i drawn uniformly with replacement.
    Queries are not clipped to the cube. The order is local, global, uniform.
    P: (s, 3) -> (n, 3) float64"""
    rng = np.random.default_rng(rng)
    n_local = n // 2
    n_uniform = min(int(round(uniform_fraction * n)), n - n_local)
    n_global = n - n_local - n_uniform
    sig = local_sigmas(P, k_local)  # (s,)
    i = rng.integers(0, len(P), size=n_local)
    local = P[i] + rng.standard_normal((n_local, 3)) * sig[i, None]
    j = rng.integers(0, len(P), size=n_global)
    glob = P[j] + rng.standard_normal((n_global, 3)) * sigma_global
    uniform = rng.uniform(-1.0, 1.0, size=(n_uniform, 3))
    return np.concatenate([local, glob, uniform], axis=0)


def _distance_and_gradient(Q: np.ndarray, C: np.ndarray, fallback: np.ndarray):
    """|Q - C| and (Q - C) / |Q - C|, or the normalized ``fallback`` (q, 3) where Q lies on C.

    Q, C: (q, 3) -> (dist (q,), grad (q, 3))"""
    diff = Q - C
    dist = np.linalg.norm(diff, axis=1)
    on = dist < 1e-12
    fallback = fallback / np.maximum(np.linalg.norm(fallback, axis=1, keepdims=True), 1e-12)
    grad = np.where(on[:, None], fallback, diff / np.where(on, 1.0, dist)[:, None])
    return dist, grad


def mesh_distance(V: np.ndarray, F: np.ndarray, Q: np.ndarray):
    """Unsigned distance from each query to a triangle mesh and its gradient (the unit
    direction from the closest surface point to the query; the closest face's normal for a
    query on the surface). Closest points by Open3D's RaycastingScene (float32 inside).

    V: (v, 3), F: (m, 3), Q: (q, 3) -> (dist (q,) float64, grad (q, 3) float64)"""
    hit = closest_points(V, F, Q)
    return _distance_and_gradient(np.asarray(Q, dtype=np.float64), hit["points"],
                                  hit["normals"])


def points_distance(V: np.ndarray, Q: np.ndarray, N: np.ndarray | None = None):
    """Unsigned distance from each query to its nearest point of a point cloud and its
    gradient (the unit direction from that point to the query; the point's normal N, or
    +z without normals, for a query on a point). Nearest points by geometry.nearest.Nearest.

    V: (v, 3), Q: (q, 3), N: (v, 3) or None -> (dist (q,) float64, grad (q, 3) float64)"""
    V = np.asarray(V, dtype=np.float64)
    nearest, _ = Nearest(V)(Q)  # (q,)
    fallback = (np.asarray(N, dtype=np.float64)[nearest] if N is not None
                else np.tile([0.0, 0.0, 1.0], (len(Q), 1)))
    return _distance_and_gradient(np.asarray(Q, dtype=np.float64), V[nearest], fallback)


def sald_samples(V: np.ndarray, F: np.ndarray | None = None, N: np.ndarray | None = None,
                 n_surface: int = 8192, n_query: int = 16384, k_local: int = 50,
                 sigma_global: float = 0.3, rng=None, uniform_fraction: float = 1 / 16) -> dict:
    """SALD training samples of one shape (a mesh when F is given, else a point cloud).

    V: (v, 3) vertices or points; F: (m, 3) faces or None; N: (v, 3) point normals,
    required for a point cloud (ignored for a mesh, whose face normals are used).
    Surface: a mesh is sampled uniformly by area (:func:`sample_mesh_surface`); a point
    cloud gives a random subset of its points (:func:`sample_point_cloud`).
    Queries (:func:`sald_queries`): half of them are surface samples plus Gaussian noise of
    per-sample sigma = distance to the k_local-th nearest surface sample; a fraction
    ``uniform_fraction`` (1/16) is uniform in [-1, 1]^3; the rest are surface samples plus
    Gaussian noise of sigma_global. Distances: exact closest points on the mesh (Open3D
    RaycastingScene), or the nearest point of the whole cloud (Open3D KNN).
    rng: np.random.Generator (or a seed); the same generator state gives the same arrays.

    Returns a dict of float32 arrays: ``surface`` (S, 3), ``normals`` (S, 3) unit,
    ``query`` (Q, 3), ``dist`` (Q,) unsigned distance to the shape, ``grad`` (Q, 3) unit
    gradient of that distance (from the closest surface point towards the query)."""
    rng = np.random.default_rng(rng)
    if F is not None:
        P, normals = sample_mesh_surface(V, F, n_surface, rng)
    elif N is None:
        raise ValueError("a point cloud needs normals N (estimate them when reading it)")
    else:
        P, normals = sample_point_cloud(V, N, n_surface, rng)
    Q = sald_queries(P, n_query, k_local, sigma_global, uniform_fraction, rng)
    dist, grad = mesh_distance(V, F, Q) if F is not None else points_distance(V, Q, N)
    return {"surface": P.astype(np.float32), "normals": normals.astype(np.float32),
            "query": Q.astype(np.float32), "dist": dist.astype(np.float32),
            "grad": grad.astype(np.float32)}
