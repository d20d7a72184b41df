"""Nearest-neighbour search and Chamfer distances, numpy in and numpy out: the one place
where the package looks up nearest points.

``Nearest(R)`` indexes a fixed point set once and answers many queries. The search behind
it depends on the dimension d of the rows: Open3D's KNN (nanoflann) for 3-D points, scipy's
k-d tree up to 12 dimensions, and blocked float32 matrix products above (spectral
embeddings, where a tree no longer prunes: 5k x 5k rows of 20-100 dimensions, 0.1-0.3 s
against 0.5-1.5 s for the tree).

The products rank the rows of R for a query q by |r|^2 / 2 - q.r (|q - r|^2 / 2 less a
term of q alone), read off one product of the augmented rows [q, 1] and [-r, |r|^2 / 2]:
no (q, n) temporaries besides the product itself (measured 1.5-2x faster than forming
|r|^2 - 2 q.r; docs/benchmarks.md, "Map refinement's nearest neighbours").
"""

from __future__ import annotations

import numpy as np

_TREE_MAX_DIM = 12


class Nearest:
    """Nearest neighbours in a fixed point set R (n, d)."""

    def __init__(self, R: np.ndarray, chunk: int | None = None):
        R = np.asarray(R)
        if R.ndim != 2 or len(R) == 0:
            raise ValueError(f"Nearest needs a non-empty (n, d) array, got shape {R.shape}")
        self.R = R
        self.d = R.shape[1]
        # query rows per block of the matrix products: blocks of about 16M entries (64 MB)
        self.chunk = chunk or max(256, (1 << 24) // max(len(R), 1))
        if self.d == 3:
            import open3d as o3d

            self._o3d = o3d
            self._nns = o3d.core.nns.NearestNeighborSearch(
                o3d.core.Tensor(np.ascontiguousarray(R, dtype=np.float64)))
            self._nns.knn_index()
        elif self.d <= _TREE_MAX_DIM:
            from scipy.spatial import cKDTree

            self._tree = cKDTree(R)
        else:
            R64 = R.astype(np.float64)
            self._RA = np.ascontiguousarray(np.hstack(  # [-r, |r|^2 / 2]^T: (d + 1, n)
                [-R64, 0.5 * (R64 * R64).sum(1, keepdims=True)]).T, dtype=np.float32)

    def knn(self, Q: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The k nearest rows of R for each row of Q (q, d), nearest first:
        (indices (q, k) int64, distances (q, k) float64)."""
        Q = np.asarray(Q)
        k = min(int(k), len(self.R))
        if self.d == 3:
            idx, d2 = self._nns.knn_search(
                self._o3d.core.Tensor(np.ascontiguousarray(Q, dtype=np.float64)), k)
            return idx.numpy().astype(np.int64), np.sqrt(np.maximum(d2.numpy(), 0.0))
        if self.d <= _TREE_MAX_DIM:
            dist, idx = self._tree.query(Q, k=k, workers=-1)
            return (np.asarray(idx, np.int64).reshape(len(Q), k),
                    np.asarray(dist, np.float64).reshape(len(Q), k))
        QA = np.ones((len(Q), self.d + 1), dtype=np.float32)  # [q, 1]: (q, d + 1)
        QA[:, :-1] = Q
        idx = np.empty((len(Q), k), dtype=np.int64)
        for s in range(0, len(Q), self.chunk):
            D = QA[s:s + self.chunk] @ self._RA  # (c, n): (|q - r|^2 - |q|^2) / 2
            if k == 1:
                idx[s:s + self.chunk, 0] = np.argmin(D, axis=1)
                continue
            part = np.argpartition(D, k - 1, axis=1)[:, :k]  # (c, k), unordered
            order = np.argsort(np.take_along_axis(D, part, 1), axis=1)
            idx[s:s + self.chunk] = np.take_along_axis(part, order, 1)
        dist = np.linalg.norm(self.R[idx] - Q[:, None, :], axis=-1)  # (q, k)
        return idx, dist

    def __call__(self, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The nearest row of R for each row of Q (q, d): (indices (q,), distances (q,))."""
        idx, dist = self.knn(Q, 1)
        return idx[:, 0], dist[:, 0]


def capped_distance(Q: np.ndarray, R: np.ndarray, bound: float) -> np.ndarray:
    """For each row of Q (q, d), the distance to the nearest row of R (n, d), or ``bound``
    where that is farther: a distance field on a grid, where most queries lie far from R
    and a k-d tree that stops searching at the bound is 5x faster than an exact query
    (4M grid points to 50k points: 0.8 s against 4 s). -> (q,) float64."""
    from scipy.spatial import cKDTree

    D, _ = cKDTree(R).query(Q, distance_upper_bound=bound, workers=-1)  # inf beyond
    return np.minimum(D, bound)


def nearest(Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """For each row of Q (q, d), the index of the nearest row of R (n, d): (q,) int64."""
    return Nearest(R)(Q)[0]


def chamfer_pairs(A: np.ndarray, B: np.ndarray, nearest_B: Nearest | None = None):
    """The two nearest-point assignments of a Chamfer distance between point sets A (a, 3)
    and B (b, 3): (for each point of A its nearest in B (a,), for each point of B its
    nearest in A (b,)). ``nearest_B`` may be passed in when B is reused."""
    iA, _ = (nearest_B or Nearest(B))(A)
    iB, _ = Nearest(A)(B)
    return iA, iB


def chamfer(A: np.ndarray, B: np.ndarray) -> float:
    """Symmetric Chamfer distance: the mean of the two mean nearest-point distances between
    point sets A (a, 3) and B (b, 3), in their units."""
    iA, iB = chamfer_pairs(A, B)
    return 0.5 * float(np.linalg.norm(A - B[iA], axis=1).mean()
                       + np.linalg.norm(B - A[iB], axis=1).mean())


def medoid(Z: np.ndarray, chunk: int = 1024) -> int:
    """The row of Z (S, d) with the least sum of Euclidean distances to all rows, computed
    in blocks of ``chunk`` rows (memory chunk x S, not S x S x d)."""
    Z = np.asarray(Z, dtype=np.float64)
    z2 = (Z * Z).sum(1)  # (S,)
    sums = np.empty(len(Z))
    for s in range(0, len(Z), chunk):
        d2 = z2[s:s + chunk, None] + z2[None] - 2.0 * Z[s:s + chunk] @ Z.T  # (c, S)
        sums[s:s + chunk] = np.sqrt(np.maximum(d2, 0.0)).sum(1)
    return int(sums.argmin())


def kth_distance(P: np.ndarray, k: int) -> np.ndarray:
    """Distance from every point of P (p, 3) to its k-th nearest other point (k capped at
    p - 1): the local point spacing. -> (p,) float64"""
    k = max(1, min(int(k), len(P) - 1))
    _, d = Nearest(P).knn(P, k + 1)  # (p, k + 1), the point itself first
    return d[:, k]
