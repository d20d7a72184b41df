"""Discretize the zero level set of an implicit function into a triangle mesh.

``f`` is any callable that takes (P, 3) float32 points and returns (P,) values of a
signed-distance-like function: negative inside, positive outside, roughly 1-Lipschitz
(a SALD decoder at a fixed latent, wrapped so it takes and returns numpy).

The grid covers the cube [-bound, bound]^3 with ``resolution`` cells per axis, that is
``resolution + 1`` points per axis. Coarse-to-fine (see :func:`extract_surface`) avoids
evaluating f at the points far from the surface, which are most of the dense grid.
"""

from __future__ import annotations

import numpy as np

from gencorres.geometry.mesh import largest_component, rim
from gencorres.geometry.points import inliers

_OFFSETS = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])  # (8, 3)


def grid_points(resolution: int, bound: float = 1.0) -> np.ndarray:
    """The 1-D coordinates of a regular grid with ``resolution`` cells on [-bound, bound].

    -> (resolution + 1,) float64"""
    return np.linspace(-bound, bound, resolution + 1)


def evaluate(f, X: np.ndarray, batch: int = 65536) -> np.ndarray:
    """f at the points X, ``batch`` points per call. (P, 3) -> (P,) float32"""
    X = np.ascontiguousarray(X, dtype=np.float32)
    out = np.empty(len(X), dtype=np.float32)
    for s in range(0, len(X), batch):  # a loop over batches, not over points
        out[s:s + batch] = np.asarray(f(X[s:s + batch]), dtype=np.float32).reshape(-1)
    return out


def evaluate_grid(f, resolution: int, bound: float = 1.0, batch: int = 65536) -> np.ndarray:
    """f at every point of the grid. -> (r+1, r+1, r+1) float32, indexed [x, y, z]"""
    g = grid_points(resolution, bound)
    X = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
    return evaluate(f, X, batch).reshape((resolution + 1,) * 3)


def cell_extrema(values: np.ndarray):
    """Min, max and max |.| of the 8 corner values of every grid cell.

    values: (a+1, b+1, c+1) point values -> three (a, b, c) arrays."""
    a, b, c = (n - 1 for n in values.shape)
    corners = np.stack([values[i:i + a, j:j + b, k:k + c] for i, j, k in _OFFSETS])  # (8,a,b,c)
    return corners.min(axis=0), corners.max(axis=0), np.abs(corners).max(axis=0)


def surface_cells(values: np.ndarray, spacing: float, safety: float = 1.5) -> np.ndarray:
    """Cells of a grid of f values that may contain a zero of f.

    A cell is kept when its corners change sign (or touch 0), or when every corner has
    |f| < safety * diagonal. For an L-Lipschitz f with L <= safety, a corner with
    |f| >= safety * diagonal proves that the whole cell (inside the ball of radius
    |f| / L around that corner) holds no zero, so dropping the other cells is exact.

    values: (a+1, b+1, c+1), spacing: cell edge length -> (a, b, c) bool"""
    lo, hi, amax = cell_extrema(values)
    diagonal = np.sqrt(3.0) * spacing
    return ((lo <= 0) & (hi >= 0)) | (amax < safety * diagonal)


def refine_cells(coarse_cells: np.ndarray, resolution: int) -> np.ndarray:
    """Fine cells that overlap a marked coarse cell (per axis a fine cell overlaps at most
    two coarse cells; the grids need not be nested).

    coarse_cells: (c, c, c) bool with c <= resolution -> (resolution,)*3 bool"""
    c = coarse_cells.shape[0]
    i = np.arange(resolution)
    lo = (i * c) // resolution  # (r,) first coarse cell a fine cell overlaps
    hi = np.minimum(((i + 1) * c + resolution - 1) // resolution - 1, c - 1)  # (r,) last one
    fine = coarse_cells
    for axis in range(3):  # separable: "any overlapped cell" one axis at a time
        fine = np.take(fine, lo, axis=axis) | np.take(fine, hi, axis=axis)
    return fine


def cell_corners(cells: np.ndarray) -> np.ndarray:
    """Grid points that are a corner of a marked cell. (a, b, c) bool -> (a+1, b+1, c+1) bool"""
    a, b, c = cells.shape
    points = np.zeros((a + 1, b + 1, c + 1), dtype=bool)
    for i, j, k in _OFFSETS:
        points[i:i + a, j:j + b, k:k + c] |= cells
    return points


def linear_weights(n_from: int, n_to: int) -> np.ndarray:
    """Linear interpolation from n_from to n_to regular samples of one interval.

    -> (n_to, n_from) float64, two nonzeros a row"""
    t = np.linspace(0.0, n_from - 1.0, n_to)  # (n_to,) source coordinates
    i = np.minimum(np.floor(t).astype(np.int64), n_from - 2)
    W = np.zeros((n_to, n_from))
    W[np.arange(n_to), i] = 1.0 - (t - i)
    W[np.arange(n_to), i + 1] = t - i
    return W


def upsample(coarse_values: np.ndarray, n: int) -> np.ndarray:
    """Trilinear upsampling of a (c, c, c) grid of values to (n, n, n) points on the same
    cube (separable: one small matrix product per axis). -> (n, n, n) float32"""
    W = linear_weights(coarse_values.shape[0], n)  # (n, c)
    U = np.einsum("ai,ijk->ajk", W, coarse_values.astype(np.float64))
    U = np.einsum("bj,ajk->abk", W, U)
    return np.einsum("ck,abk->abc", W, U).astype(np.float32)


def sampled_volume(f, resolution: int, bound: float = 1.0, coarse: int | None = None,
                   safety: float = 1.5, batch: int = 65536, stats: dict | None = None):
    """f on the fine grid, evaluated coarse-to-fine.

    The coarse grid (``coarse`` points per axis, default resolution // 4 + 1) is evaluated
    first; the fine grid is evaluated only at the corners of fine cells that overlap a coarse
    cell kept by :func:`surface_cells`. Every other fine point gets the trilinear upsampling
    of the coarse values, pushed away from 0 by at least one fine spacing (its sign is right
    for a Lipschitz f: it lies in a coarse cell whose corners share one sign).
    ``coarse`` < 2 (e.g. 0) or > resolution evaluates the dense grid.

    Returns (values (r+1,)*3 float32 indexed [x, y, z], evaluated (r+1,)*3 bool).
    ``stats`` (a dict) receives evaluated, coarse, fine, dense point counts."""
    dense = (resolution + 1) ** 3
    if coarse is None:
        coarse = resolution // 4 + 1
    if coarse < 2 or coarse > resolution:  # nothing to gain: evaluate every point
        values = evaluate_grid(f, resolution, bound, batch)
        if stats is not None:
            stats.update(evaluated=dense, coarse=0, fine=dense, dense=dense)
        return values, np.ones_like(values, dtype=bool)
    coarse_values = evaluate_grid(f, coarse - 1, bound, batch)  # (c+1,)*3
    coarse_cells = surface_cells(coarse_values, 2.0 * bound / (coarse - 1), safety)
    evaluated = cell_corners(refine_cells(coarse_cells, resolution))  # (r+1,)*3
    values = np.empty((resolution + 1,) * 3, dtype=np.float32)
    g = grid_points(resolution, bound)
    values[evaluated] = evaluate(f, g[np.argwhere(evaluated)], batch)
    fill = upsample(coarse_values, resolution + 1)[~evaluated]
    floor = np.float32(2.0 * bound / resolution)
    values[~evaluated] = np.where(fill < 0, np.minimum(fill, -floor), np.maximum(fill, floor))
    if stats is not None:
        n_fine = int(evaluated.sum())
        stats.update(evaluated=coarse ** 3 + n_fine, coarse=coarse ** 3, fine=n_fine,
                     dense=dense)
    return values, evaluated


def marching_cubes(values: np.ndarray, bound: float = 1.0, mask: np.ndarray | None = None):
    """The zero level set of a grid of values on [-bound, bound]^3, in world coordinates.

    values: (r+1,)*3 indexed [x, y, z], negative inside; mask: (r+1,)*3 bool, the points
    evaluated. scikit-image processes a cell only where the mask holds at one corner of it
    (in 0.26 its highest-index corner); every corner of a cell that may hold the surface is
    evaluated, so the mask skips only cells without a crossing, whichever corner is tested.
    Faces are oriented outwards (towards positive values); zero-area faces are removed.
    Returns (V (n, 3) float64, F (m, 3) int64), or None when there is no zero crossing."""
    from skimage.measure import marching_cubes as skimage_mc

    if not (values.min() < 0 < values.max()):
        return None
    spacing = 2.0 * bound / (values.shape[0] - 1)
    try:
        V, F, _, _ = skimage_mc(values, level=0.0, spacing=(spacing,) * 3,
                                allow_degenerate=False, mask=mask)
    except RuntimeError:  # "No surface found": the crossings lie outside the mask
        return None
    if len(F) == 0:
        return None
    return V.astype(np.float64) - bound, np.ascontiguousarray(F, dtype=np.int64)


def simplify(V: np.ndarray, F: np.ndarray, target_faces: int):
    """Quadric decimation to at most about ``target_faces`` faces (fast-simplification).

    (n, 3), (m, 3) -> (V (n', 3) float64, F (m', 3) int64); unchanged if m <= target_faces."""
    if len(F) <= target_faces:
        return V, F
    import fast_simplification

    V2, F2 = fast_simplification.simplify(np.ascontiguousarray(V, dtype=np.float64),
                                          np.ascontiguousarray(F, dtype=np.int32),
                                          target_count=int(target_faces))
    return np.asarray(V2, dtype=np.float64), np.asarray(F2, dtype=np.int64)


def extract_surface(f, resolution: int = 64, bound: float = 1.0, coarse: int | None = None,
                    target_faces: int | None = None, keep_largest: bool = True,
                    batch: int = 65536, safety: float = 1.5, stats: dict | None = None):
    """Mesh the surface f(x) = 0 inside [-bound, bound]^3.

    f: callable, (P, 3) float32 -> (P,) signed-distance-like values, negative inside.
    resolution: cells per axis of the fine grid (resolution + 1 points per axis).
    coarse: points per axis of the coarse grid (default resolution // 4 + 1; 0 = dense).
    safety: the Lipschitz bound assumed when discarding coarse cells (see surface_cells).
    target_faces: simplify to at most this many faces (the paper uses ~2000).
    keep_largest: keep only the connected component with most vertices.
    batch: points per call of f. stats: dict that receives the point counts
    (``evaluated`` = coarse + fine points, ``dense`` = (resolution + 1)**3, ...).

    Steps: :func:`sampled_volume` (coarse-to-fine), scikit-image marching cubes restricted
    to the evaluated points, largest component, fast-simplification.
    Returns (V (n, 3) float64, F (m, 3) int64), faces oriented outwards, or None when f has
    no zero crossing on the grid (a latent code with no surface) or the mesh is empty."""
    values, evaluated = sampled_volume(f, resolution, bound, coarse, safety, batch, stats)
    mesh = marching_cubes(values, bound, None if evaluated.all() else evaluated)
    if mesh is None:
        return None
    V, F = mesh
    if keep_largest:
        V, F, _ = largest_component(V, F)
    if target_faces is not None:
        V, F = simplify(V, F, target_faces)
    if len(F) == 0:
        return None
    return V, F


def poisson_depth(P: np.ndarray, scale: float = 1.1) -> int:
    """The octree depth at which screened Poisson's finest cells are about as wide as the
    spacing of the points P (p, 3) (twice the mean distance to the nearest other point): finer cells
    than the samples grow handles and holes between them (on 5k points of a body, depth 8
    doubles the geodesic distortion of depth 6), coarser ones merge what is apart.
    Open3D's octree spans ``scale`` x the largest extent (1.1 by default). -> an int in
    [5, 10]."""
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(P, np.float64)))
    s = float(np.mean(np.asarray(pc.compute_nearest_neighbor_distance())))
    extent = scale * float(np.ptp(P, axis=0).max())
    if not s > 0:
        return 8
    return int(np.clip(np.floor(np.log2(extent / (2.0 * s))), 5, 10))


def poisson(P: np.ndarray, N: np.ndarray, depth: int | None = None, trim: float = 0.0,
            scale: float = 1.1):
    """A watertight mesh through oriented points P (p, 3), N (p, 3) by screened Poisson
    reconstruction (Open3D) at octree ``depth`` (default :func:`poisson_depth`, matched to
    the points' spacing), the ``trim`` share of vertices with the lowest sample density
    (the shell Poisson closes far from the points; it also opens holes where the samples
    are sparse, so 0 unless the points leave whole regions open) removed, largest
    component kept. ``scale``: the octree's cube over the points' bounding cube (a surface
    that bulges out past it is cut open there). -> (V (v, 3), F (m, 3)), or None when
    nothing is left."""
    import open3d as o3d

    if depth is None:
        depth = poisson_depth(P, scale)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(P, np.float64)))
    pc.normals = o3d.utility.Vector3dVector(np.asarray(N, np.float64))
    # one thread: Open3D's threaded solve differs from run to run in the last digits, and
    # an intrinsic map on the mesh (the alignment's) can turn on them; no slower at 5k points
    mesh, density = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
        pc, depth=depth, scale=scale, n_threads=1)
    density = np.asarray(density)
    if trim > 0 and len(density):
        mesh.remove_vertices_by_mask(density < np.quantile(density, trim))
    V, F = np.asarray(mesh.vertices), np.asarray(mesh.triangles).astype(np.int64)
    if len(F) == 0:
        return None
    V, F, _ = largest_component(V, F)
    return V, F


def cloud_mesh(P: np.ndarray, N: np.ndarray | None = None, toward=None):
    """The mesh a raw point cloud P (p, 3) stands for: screened Poisson (:func:`poisson`)
    through its :func:`inliers`, with its normals N (given, or estimated and signed from
    outside: io.estimate_normals). Where ``toward`` (a mesh (V, F) near the points,
    consistently oriented: the generator's surface) is given, the normals are also turned
    to agree with that mesh's at the nearest point, and of the two Poisson meshes the one
    that stays on the points (:func:`off_points`) is kept: a patch of normals signed the
    wrong way grows a sheet of surface where there are no points. (Turned toward the
    generator's surface always, as before, the template of a cloud run had 1.6-1.8x the
    body's area with 25-47 % of its vertices off the body, because a generator trained on
    clouds lies 3 % of the height off half of the body; signed from outside, 0.84-0.90
    and 1-9 %: docs/benchmarks.md, "Point clouds: the template grew sheets".)
    -> (V, F), or None where Poisson gives nothing."""
    from gencorres.geometry.mesh import vertex_normals
    from gencorres.geometry.nearest import Nearest
    from gencorres.io import estimate_normals

    P = np.asarray(P, dtype=np.float64)
    N = estimate_normals(P) if N is None else np.asarray(N, dtype=np.float64)
    keep = inliers(P)
    P, N = P[keep], N[keep]
    mesh = poisson(P, N)
    if toward is not None:
        VD, FD = toward
        j, _ = Nearest(VD)(P)
        N_D = vertex_normals(VD, FD)[j]  # (q, 3)
        turn = np.einsum("ij,ij->i", N, N_D) < 0  # (q,)
        if turn.any():
            other = poisson(P, np.where(turn[:, None], -N, N))
            if mesh is None or (other is not None and
                                off_points(other, P) < off_points(mesh, P)):
                mesh = other
    return mesh


LEFT_OFF_WARN = 0.02  # the share of a cloud's points its Poisson mesh may leave off unsaid


def points_left_off(mesh: tuple, P: np.ndarray, spacings: float = 10.0) -> float:
    """The share of the points P (p, 3) that a mesh (V (v, 3), F) made from them leaves
    off: farther than ``spacings`` x their median spacing (distance to the nearest other
    point) from its every vertex, stray points (:func:`inliers`: no surface should reach
    them) not counted. Poisson keeps its largest piece, and a few normals
    signed the wrong way where a part joins the body cut that part off as a piece of its
    own (on 10 of hard12's 12 vertex clouds a hand at the wrist, 9-12 % of the points, or
    both arms, 28 %; docs/benchmarks.md, "Point clouds: a Poisson mesh that keeps the
    hand"). -> float in [0, 1]."""
    from gencorres.geometry.nearest import Nearest

    P = P[inliers(P)]
    return float((Nearest(mesh[0])(P)[1] > spacings * median_spacing(P)).mean())


def median_spacing(P: np.ndarray) -> float:
    """The median distance from a point of P (p, 3) to the nearest other point (at least
    1e-12). -> float."""
    from gencorres.geometry.nearest import kth_distance

    return max(float(np.median(kth_distance(P, 1))), 1e-12)


def closed_surface(V: np.ndarray, F: np.ndarray, per_vertex: int = 3, seed: int = 0):
    """A watertight surface through an open mesh (V (v, 3), F): screened Poisson
    (:func:`poisson`, at the depth of the samples' spacing) of ``per_vertex`` x v points
    drawn by area with their face normals, largest piece. Holes are closed by the smoothest
    surface through their rims, a missing hand or foot by a cap on its stump; elsewhere
    the result lies on the mesh. (The samples are denser than the vertices so that the
    octree is fine enough not to round the surface off; at 6 per vertex Poisson grew
    handles on 5 of hard12's 12 holed scans, at 3 on 3.) A mesh without a rim is returned
    as it is (the same arrays). -> (V (w, 3), F (k, 3)), or None where Poisson gives
    nothing."""
    from gencorres.models.sampling import sample_mesh_surface

    if not rim(len(V), F).any():
        return V, F
    P, N = sample_mesh_surface(V, F, per_vertex * len(V), np.random.default_rng(seed))
    mesh = poisson(P, N)
    if mesh is not None and rim(len(mesh[0]), mesh[1]).any():
        # a cap bulged out of the octree's cube (1.1x the points' extent) and was cut open
        # there: a cube 1.5x the extent, its depth again matched to the samples' spacing
        # (only where needed: on hard12's holed scans the wider cube grew more handles)
        wider = poisson(P, N, scale=1.5)
        mesh = wider if wider is not None else mesh
    return mesh


def off_points(mesh: tuple, P: np.ndarray) -> float:
    """How far a mesh (V (v, 3), F) made from the points P (p, 3) strays from them: the
    mean distance from its vertices to the nearest point, in units of the points' median
    spacing (distance to the nearest other point). Surface that Poisson grew where there
    are no points (from normals signed the wrong way) raises it."""
    from gencorres.geometry.nearest import Nearest

    return float(Nearest(P)(mesh[0])[1].mean()) / median_spacing(P)
