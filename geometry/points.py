"""Point clouds without faces, numpy in and numpy out: the orientation of estimated normals.

A normal estimated from a point's neighbours (a local plane fit) has no sign. The usual
repair, propagating one sign over the tangent-plane graph (Hoppe et al. 1992; Open3D's
``orient_normals_consistent_tangent_plane``), flips whole patches wherever two surfaces
come close (a hand on a thigh, the arms against the body): on 5k-point bodies in hard
poses it leaves a third of the normals inward, and a Poisson mesh of those points grows
shells of 2.5-5x the body's area. ``orient_normals`` reads the sign off the outside
instead: the outer sheet of an offset surface of the points (marching cubes of their
unsigned distance at a radius that closes the gaps between samples) is a closed surface
seen from outside, with no orientation to guess; each point it passes near points away
from it, and the points it does not reach (folds, the gap between touching limbs) take
the sign of their neighbours. Measured in docs/benchmarks.md, "Point clouds: normals
oriented from the outside".
"""

from __future__ import annotations

import numpy as np

from gencorres.geometry.mesh import largest_component
from gencorres.geometry.nearest import Nearest, capped_distance, kth_distance

MAX_VOXELS = 4_000_000  # the distance grid's size cap (about 100 MB of float64 and queries)


def offset_radius(P: np.ndarray, k: int = 8, q: float = 0.9) -> float:
    """A radius that closes the sampling gaps of P (p, 3): the q-quantile of the distance
    to the k-th nearest other point, so that balls of it overlap even where the samples are
    sparse (the limbs of a scan whose face and hands are sampled densely). The quantile is
    over the surface, not over the points (each weighted by its share of the surface,
    d_k^2): on a sphere sampled 10x more densely on one half, a quantile over the points
    left the sparse half open, the offset's inner and outer sheets joined through it, and
    45 % of the normals pointed inward (on anny's vertex clouds it changes little).
    -> float."""
    d = np.sort(kth_distance(P, k))  # (p,)
    share = np.cumsum(d * d)  # each point's share of the surface (geometry/mesh.point_areas)
    return float(d[np.searchsorted(share, q * share[-1])])


def outer_offset(P: np.ndarray, r: float | None = None):
    """The outer sheet of the r-offset of the points P (p, 3): marching cubes of their
    unsigned distance at level r (default :func:`offset_radius`) on a grid of r/2 cells
    (coarser where it would exceed ``MAX_VOXELS``), its largest component (the sheets
    inside it, around cavities and within thick parts, are smaller). Its vertex normals
    point outward by construction. -> (V (v, 3), F (m, 3), r)."""
    from skimage.measure import marching_cubes

    P = np.asarray(P, dtype=np.float64)
    r = offset_radius(P) if r is None else float(r)
    lo, hi = P.min(axis=0) - 2.0 * r, P.max(axis=0) + 2.0 * r
    h = max(r / 2.0, float(np.prod(hi - lo) / MAX_VOXELS) ** (1.0 / 3.0))  # cell width
    n = np.ceil((hi - lo) / h).astype(np.int64) + 1  # (3,) grid points per axis
    axes = [lo[i] + h * np.arange(n[i]) for i in range(3)]
    X = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)  # (g, 3)
    D = capped_distance(X, P, 2.0 * r).reshape(tuple(n))
    V, F, _, _ = marching_cubes(D, level=r, spacing=(h, h, h))  # faces wound outward
    V, F, _ = largest_component(V + lo, F.astype(np.int64))
    return V, F, r


def orient_normals(P: np.ndarray, N: np.ndarray, k: int = 12, reach: float = 1.5,
                   rounds: int = 200) -> np.ndarray:
    """Normals N (p, 3) of the points P (p, 3), signs chosen from outside: a point whose
    nearest vertex of the outer offset sheet (:func:`outer_offset`) lies within ``reach`` x
    r points toward it; the others take, round by round, the sign on which their k nearest
    already oriented neighbours agree (each weighted by the cosine between the two
    normals); any left (a cluster out of reach of all) keep theirs. Where the offset has no
    surface (a cloud whose extent caps the grid's cells above r) N is returned as it is.
    -> (p, 3)."""
    from gencorres.geometry.mesh import vertex_normals

    P, N = np.asarray(P, dtype=np.float64), np.asarray(N, dtype=np.float64)
    if len(P) < 8:
        return N
    try:
        V, F, r = outer_offset(P)
    except ValueError:  # no level r on the grid (a cloud spread so wide its cells exceed r)
        return N
    if len(F) == 0:
        return N
    j, d = Nearest(V)(P)  # (p,) the nearest vertex of the outer sheet
    out = vertex_normals(V, F)[j]  # (p, 3) outward
    sign = np.where(d < reach * r, np.where(np.einsum("ij,ij->i", N, out) < 0, -1.0, 1.0),
                    0.0)  # (p,) 0: not yet decided
    nb, _ = Nearest(P).knn(P, min(k + 1, len(P)))
    nb = nb[:, 1:]  # (p, k) the neighbours, the point itself left out
    agree = np.einsum("ij,ikj->ik", N, N[nb])  # (p, k) cosines
    for _ in range(rounds):
        todo = sign == 0
        if not todo.any():
            break
        vote = (agree * sign[nb]).sum(axis=1)  # (p,)
        now = todo & (vote != 0)
        if not now.any():
            break
        sign[now] = np.sign(vote[now])
    sign[sign == 0] = 1.0
    return N * sign[:, None]


def inliers(P: np.ndarray, neighbours: int = 20, ratio: float = 3.0, spacing: int = 4,
            spread: float = 10.0) -> np.ndarray:
    """The points of a cloud P (p, 3) that are not outliers: (q,) indices into P. Stray
    points of a scan would grow blobs on a Poisson surface.

    A point is an outlier where its spacing r_i (the mean distance to its ``spacing``
    nearest others) is more than ``ratio`` times the median r_j of its ``neighbours``
    nearest (a stray beside a surface), or more than ``spread`` times the cloud's median
    spacing (strays far from the surface, whose nearest are other strays). A body's
    vertices are sampled unevenly, denser at the face and hands: their r_i reach 6-8.5x
    the median and 1.5x the local one (measured on the hard synthetic set as clouds of 2k,
    5k and 50k points); outliers spread through the bounding box, 14-24x the median.
    (Open3D's statistical filter, r_i against the mean and standard deviation of all,
    dropped 5 % of those clean points, whole patches of the torso and legs where the
    sampling is sparse, and the Poisson surface fell apart into 4-9 pieces of which the
    largest kept 45-60 % of the body.)"""
    P = np.asarray(P, dtype=np.float64)
    k = int(min(neighbours, len(P) - 1))
    if k < 2:
        return np.arange(len(P), dtype=np.int64)
    nb, d = Nearest(P).knn(P, k + 1)  # (p, k + 1), the point itself first
    r = d[:, 1:1 + spacing].mean(1)  # (p,)
    local = np.median(r[nb[:, 1:]], axis=1)  # (p,) the neighbours' own spacing
    near = r <= ratio * local
    med = float(np.median(r))
    if med > 0:  # (a cloud of stacked duplicates has none to compare with)
        near &= r <= spread * med
    return np.flatnonzero(near).astype(np.int64)
