"""Baseline dense correspondences between two body meshes, numpy in and numpy out.

Every method has the same signature and the same output::

    pred = method(VY, FY, VX, FX)   # VY (n_Y, 3), FY (m_Y, 3), VX (n_X, 3), FX (m_X, 3)
    pred                            # (n_Y,) int64: pred[i] = 0-based vertex of X for vertex i of Y

- ``rigid_icp``: the floor. One rigid motion (Open3D point-to-plane ICP from a few rotations
  about the vertical axis), then the nearest vertex of X for every moved vertex of Y.
- ``zoomout``: functional maps (pyFM): WKS descriptors, a 30x30 map fitted with the
  orientation-preserving term, refined by ZoomOut to 100x100, converted to a vertex map.
- ``zoomout_poisson``: ``zoomout`` for point clouds, the way a user without us would run
  it: each cloud meshed by screened Poisson (Open3D, through ``models/meshing.cloud_mesh``:
  normals estimated and signed from outside), the maps made between the meshes and read
  at each point's nearest mesh vertex (meshes are used as they are).
- ``nricp``: the rigid alignment, then trimesh's non-rigid ICP (Amberg et al. 2007)
  deforming Y onto X, then the nearest vertex of X for every deformed vertex of Y.

The functions keep no state between calls; Open3D, pyFM, trimesh and fast_simplification
are imported inside them so that a process imports only what its method needs.
"""

from __future__ import annotations

import numpy as np

from gencorres.geometry.nearest import nearest

UP_AXIS = 2  # z is up in our data


# --------------------------------------------------------------------------- helpers

def nearest_vertex(P: np.ndarray, VX: np.ndarray) -> np.ndarray:
    """Index of the nearest vertex of X for every point. (n, 3), (n_X, 3) -> (n,) int64"""
    return nearest(P, VX)


def rotation_about_axis(angle: float, axis: int = UP_AXIS) -> np.ndarray:
    """The (4, 4) homogeneous rotation by ``angle`` radians about a coordinate axis."""
    i, j = [a for a in range(3) if a != axis]
    c, s = np.cos(angle), np.sin(angle)
    T = np.eye(4)
    T[i, i], T[i, j], T[j, i], T[j, j] = c, -s, s, c
    return T


def translation(t: np.ndarray) -> np.ndarray:
    """The (4, 4) homogeneous translation by t (3,)."""
    T = np.eye(4)
    T[:3, 3] = t
    return T


def apply(T: np.ndarray, V: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) rigid motion to points. (n, 3) -> (n, 3)"""
    return V @ T[:3, :3].T + T[:3, 3]


def rigid_align(VY: np.ndarray, FY: np.ndarray, VX: np.ndarray, FX: np.ndarray,
                n_angles: int = 8, scales=(0.10, 0.04, 0.015), eval_scale: float = 0.02,
                max_iter: int = 30) -> np.ndarray:
    """The rigid motion that best aligns Y onto X (Open3D point-to-plane ICP).

    Both shapes are centred (vertex mean); ICP starts from ``n_angles`` rotations about the
    vertical axis and runs coarse to fine with correspondence distances ``scales`` times
    the bounding-box diagonal of X. The start kept is the one with the highest fitness
    (share of Y vertices within ``eval_scale`` x diagonal of X), then the lowest inlier RMSE.
    FY is unused (the signature is that of the baselines).

    Returns T (4, 4): x = T[:3, :3] @ y + T[:3, 3] maps Y into X's frame."""
    import open3d as o3d

    del FY
    reg = o3d.pipelines.registration
    cY, cX = VY.mean(axis=0), VX.mean(axis=0)  # (3,), (3,)
    diag = float(np.linalg.norm(np.ptp(VX, axis=0)))
    mesh_X = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(VX - cX),
                                       o3d.utility.Vector3iVector(np.asarray(FX, np.int32)))
    mesh_X.compute_vertex_normals()
    target = o3d.geometry.PointCloud(mesh_X.vertices)
    target.normals = mesh_X.vertex_normals
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(VY - cY))
    criteria = reg.ICPConvergenceCriteria(max_iteration=max_iter)
    best, best_key = None, None
    for angle in np.arange(n_angles) * (2 * np.pi / n_angles):
        T = rotation_about_axis(angle)
        for s in scales:
            T = reg.registration_icp(source, target, s * diag, T,
                                     reg.TransformationEstimationPointToPlane(),
                                     criteria).transformation
        ev = reg.evaluate_registration(source, target, eval_scale * diag, T)
        key = (ev.fitness, -ev.inlier_rmse)
        if best_key is None or key > best_key:
            best, best_key = np.asarray(T).copy(), key
    return translation(cX) @ best @ translation(-cY)


# --------------------------------------------------------------------------- methods

def rigid_icp(VY: np.ndarray, FY: np.ndarray, VX: np.ndarray, FX: np.ndarray) -> np.ndarray:
    """Rigid ICP, then nearest vertex. Returns pred (n_Y,) int64: vertex of X per vertex of Y."""
    T = rigid_align(VY, FY, VX, FX)
    return nearest_vertex(apply(T, VY), VX)


def zoomout(VY: np.ndarray, FY: np.ndarray, VX: np.ndarray, FX: np.ndarray,
            k_init: int = 20, k_final: int = 100, step: int = 5, n_descr: int = 100,
            w_orient: float = 1.0) -> np.ndarray:
    """Functional map (pyFM) refined by ZoomOut, as a vertex map Y -> X.

    Both meshes are scaled to unit area and centred. Spectrum: ``k_final`` eigenpairs of
    the cotangent Laplacian; ``n_descr`` WKS descriptors (every second one kept) from the
    same eigenpairs; a (k_init, k_init) map fitted with pyFM's README weights, including the
    orientation-preserving term (``w_orient`` > 0, ``orient_reversing=False``; pyFM's README
    warns that without it maps often come out symmetry-flipped); then ZoomOut in steps of
    ``step`` up to (k_final, k_final) and the nearest-neighbour conversion to a pointwise map.
    The result depends much on ``k_init``: on the 15 pairs of ``gencorres synth --n 6
    --seed 0`` the mean error x100 is 8.1 with k_init = 30 (pyFM's README value), 3.4 with
    20 and 3.8 with 50; the difference is a few pairs with partly swapped limbs. We use 20,
    the stronger peer (chosen on that 6-shape set, not on the 20-shape benchmark).

    pyFM's direction: FM_12 (k2, k1) carries functions of mesh1 to mesh2, and the pointwise
    map it gives goes the other way, mesh2 -> mesh1 (``p2p_21``). So mesh1 = X, mesh2 = Y.

    Vertices in no face (a scan's holes keep theirs, to index the truth) are left out, as
    trimesh's loading would: pyFM gives them no area and its mass matrix divides by it. A
    loose vertex of Y takes the map of its nearest used one.

    Returns pred (n_Y,) int64: vertex of X per vertex of Y."""
    from pyFM.functional import FunctionalMapping
    from pyFM.mesh import TriMesh

    if (k_final - k_init) % step:
        raise ValueError(f"k_final - k_init = {k_final - k_init} is not a multiple of {step}")
    uY, uX = np.unique(FY), np.unique(FX)  # the vertices in some face
    if len(uY) < len(VY) or len(uX) < len(VX):
        inv_Y = np.full(len(VY), -1)
        inv_Y[uY] = np.arange(len(uY))
        inv_X = np.full(len(VX), -1)
        inv_X[uX] = np.arange(len(uX))
        pred = zoomout(VY[uY], inv_Y[FY], VX[uX], inv_X[FX], k_init, k_final, step, n_descr,
                       w_orient)  # (|uY|,) into uX
        return uX[pred[nearest_vertex(VY, VY[uY])]]
    mesh1 = TriMesh(np.asarray(VX, np.float64), np.asarray(FX, np.int64), normalize=True)
    mesh2 = TriMesh(np.asarray(VY, np.float64), np.asarray(FY, np.int64), normalize=True)
    model = FunctionalMapping(mesh1, mesh2)
    model.preprocess(n_descr=n_descr, descr_type="WKS", subsample_step=2,
                     k_process=k_final, k_descr=k_final)
    model.fit(K=k_init, w_descr=1.0, w_lap=0.1, w_dcomm=1.0, w_orient=w_orient,
              orient_reversing=False)
    FM_zo = model.zoomout_refine(nit=(k_final - k_init) // step, step=step)  # (k_final,) * 2
    p2p_21 = model.get_p2p(FM_zo)  # (n_Y,) vertex of mesh1 = X for each vertex of mesh2 = Y
    return np.asarray(p2p_21, dtype=np.int64)


# Stages (ws, wl, wn, max_iter) of nricp_amberg: smoothness ws from stiff (nearly one affine
# map) to looser, no landmarks (wl = 0), normal-compatibility weight wn = 1 (cos^wn), five
# iterations each. Chosen on three pairs of posed anny bodies (a stopgap set, not the
# benchmark's): looser stages (ws < 1) let the one-sided closest-point term shrink Y into
# part of X, which loses accuracy.
NRICP_STEPS = (
    (10.0, 0.0, 1.0, 5),
    (3.0, 0.0, 1.0, 5),
    (1.0, 0.0, 1.0, 5),
)
NRICP_DISTANCE = 0.05  # closest points farther than this (x Y's bounding-box diagonal) ignored


def nricp(VY: np.ndarray, FY: np.ndarray, VX: np.ndarray, FX: np.ndarray,
          max_vertices: int = 2500, steps=NRICP_STEPS,
          distance_threshold: float = NRICP_DISTANCE) -> np.ndarray:
    """Rigid alignment, then non-rigid ICP of Y onto X (trimesh's ``nricp_amberg``), then
    nearest vertex.

    Meshes of more than ``max_vertices`` vertices are decimated first (fast_simplification,
    quadric collapses); every vertex of Y then moves with the decimated vertex it was
    collapsed into, so the map still covers every vertex of Y.

    Returns pred (n_Y,) int64: vertex of X per vertex of Y."""
    import trimesh
    from trimesh.registration import nricp_amberg

    T = rigid_align(VY, FY, VX, FX)
    VYa = apply(T, VY)  # (n_Y, 3) Y in X's frame
    FY = np.asarray(FY, np.int64)
    if len(VYa) > max_vertices:
        Vs, Fs, owner = decimate(VYa, FY, max_vertices)  # (n_s, 3), (m_s, 3), (n_Y,)
    else:
        Vs, Fs, owner = VYa, FY, np.arange(len(VYa))
    source = trimesh.Trimesh(Vs, Fs, process=False)
    target = trimesh.Trimesh(np.asarray(VX, np.float64), np.asarray(FX, np.int64),
                             process=False)
    Vs_def = nricp_amberg(source, target, steps=[list(s) for s in steps],
                          distance_threshold=distance_threshold)  # (n_s, 3)
    VY_def = VYa + (Vs_def - Vs)[owner]  # (n_Y, 3)
    return nearest_vertex(VY_def, VX)


def decimate(V: np.ndarray, F: np.ndarray, n_target: int):
    """Quadric decimation to about ``n_target`` vertices, with the vertex each original
    vertex was collapsed into.

    Returns (Vd (n_d, 3), Fd (m_d, 3) int64, owner (n,) int64 index into Vd)."""
    import fast_simplification as fs

    V32 = np.asarray(V, np.float32)
    F32 = np.asarray(F, np.int32)
    _, _, collapses = fs.simplify(V32, F32, target_count=2 * n_target, return_collapses=True)
    Vd, Fd, owner = fs.replay_simplification(V32, F32, collapses)
    Vd, Fd = np.asarray(Vd, np.float64), np.asarray(Fd, np.int64)  # (n_d, 3), (m_d, 3)
    owner = np.asarray(owner, np.int64)  # (n,)
    lost = owner < 0  # vertices in no face: replay maps them to -1
    if lost.any():
        owner[lost] = nearest_vertex(V[lost], Vd)
    return Vd, Fd, owner


def zoomout_poisson(VY: np.ndarray, FY: np.ndarray | None, VX: np.ndarray,
                    FX: np.ndarray | None) -> np.ndarray:
    """``zoomout`` where Y or X may be a point cloud (F None or empty): a cloud is replaced
    by its screened-Poisson mesh (``models/meshing.cloud_mesh``), the map is made between
    the meshes, and each point of Y is sent where its nearest vertex of Y's mesh goes, then
    to the point of X nearest that vertex of X's mesh.

    Returns pred (n_Y,) int64: point (vertex) of X per point of Y."""
    from gencorres.models.meshing import cloud_mesh

    def as_mesh(V, F, label):
        if F is not None and len(F):
            return V, F
        mesh = cloud_mesh(V)
        if mesh is None:
            raise ValueError(f"{label}: screened Poisson gave no surface")
        return mesh

    (MY, GY), (MX, GX) = as_mesh(VY, FY, "Y"), as_mesh(VX, FX, "X")
    pred = zoomout(MY, GY, MX, GX)  # (n_MY,) vertex of X's mesh
    return nearest_vertex(MX[pred[nearest_vertex(VY, MY)]], VX)


METHODS = {"rigid": rigid_icp, "zoomout": zoomout, "nricp": nricp,
           "zoomout_poisson": zoomout_poisson}

# What each method imports on its first call (a worker imports them before it starts timing).
IMPORTS = {
    "rigid": ("open3d",),
    "zoomout": ("pyFM.functional", "pyFM.mesh"),
    "nricp": ("open3d", "trimesh", "trimesh.registration", "rtree", "fast_simplification"),
    "zoomout_poisson": ("pyFM.functional", "pyFM.mesh", "open3d"),
}
