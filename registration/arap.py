"""Non-rigid ARAP ICP: deform a source mesh onto a target mesh or point cloud.

    E(x) = w_point sum_i |x_i - c_i|^2 + w_plane sum_i ((x_i - c_i) . n_i)^2   (source -> target)
         + w_reverse sum_t |x_v(t) - t|^2                                     (target -> source)
         + w_arap sum_i sum_{j in N_i} |(x_i - x_j) - R_i (p_i - p_j)|^2       (ARAP)

c_i is the closest target point of deformed vertex x_i, v(t) the closest deformed vertex
of target point t (Open3D KNN both ways); pairs farther than ``max_dist`` or whose normals
disagree by more than ``max_angle`` are dropped, and so is every pair x_i -> c_i whose c_i
is a ``rim`` point of the target (a partial scan: the source over a hole or a missing
limb then follows ARAP alone instead of being dragged onto the hole's rim; the rim's own
points still pull through the reverse term, as in Amberg et al.'s non-rigid ICP).
Minimized by alternation: per-vertex rotations R_i by Procrustes (batched SVD), then
positions by one sparse SPD solve of
(2 w_arap L (x) I_3 + D_data) x = b, with L the graph Laplacian (``solve_reusing``: one
factorization per stage, CG preconditioned by it on the stage's later iterations).
``w_arap`` is relaxed along a schedule (stiff first, then more and more data-driven); each
stage runs up to ``iters`` iterations, fewer once no vertex moves more than ``tol`` mean
edge lengths.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from gencorres.geometry.mesh import (
    directed_edges,
    graph_laplacian,
    mean_edge_length,
    scatter_add,
    unique_edges,
    vertex_normals,
)
from gencorres.geometry.nearest import Nearest

log = logging.getLogger("gencorres")

DEFAULT_SCHEDULE = (50.0, 20.0, 8.0, 3.0, 1.0)


@dataclass
class ArapResult:
    V: np.ndarray  # (n, 3) deformed source
    residual: float  # mean distance source -> target of the kept pairs, last iteration
    coverage: float  # share of source vertices with a kept pair
    distortion: float  # mean |log(edge length ratio)| over the source's edges
    history: list = field(default_factory=list)


def procrustes_rotations(P: np.ndarray, X: np.ndarray, E: np.ndarray) -> np.ndarray:
    """Per-vertex best rotations R_i (n, 3, 3) mapping rest edges p_i - p_j onto deformed
    edges x_i - x_j over the 1-ring. E: (2e, 2) directed edges."""
    n = len(P)
    i, j = E[:, 0], E[:, 1]
    S = scatter_add(i, (P[i] - P[j])[:, :, None] * (X[i] - X[j])[:, None, :], n)  # sum e_p e_x^T
    U, _, Vt = np.linalg.svd(S)
    R = np.einsum("nji,nkj->nik", Vt, U)  # V U^T
    flip = np.linalg.det(R) < 0
    if flip.any():
        U[flip, :, 2] *= -1
        R[flip] = np.einsum("nji,nkj->nik", Vt[flip], U[flip])
    return R


def kabsch(A: np.ndarray, B: np.ndarray, w: np.ndarray | None = None):
    """Best rigid motion (R (3,3), t (3,)) with R a + t ~ b for rows of A, B (k, 3)."""
    w = np.ones(len(A)) if w is None else w
    ca, cb = (w[:, None] * A).sum(0) / w.sum(), (w[:, None] * B).sum(0) / w.sum()
    H = ((A - ca) * w[:, None]).T @ (B - cb)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return R, cb - R @ ca


def rigid_align(X: np.ndarray, nearest, max_dist: float, normals: np.ndarray | None = None,
                iters: int = 30, tol: float = 1e-7) -> np.ndarray:
    """Rigid ICP of X (n, 3) onto the target behind ``nearest`` (a Nearest): point-to-plane
    (linearized rotation, a 6x6 least-squares step) when target ``normals`` are given, else
    point-to-point (Kabsch). Returns the moved X."""
    from scipy.spatial.transform import Rotation

    for _ in range(iters):
        ci, cd = nearest(X)
        keep = cd < max_dist
        if keep.sum() < 6:
            break
        C = nearest.R[ci[keep]]
        if normals is None:
            R, t = kabsch(X[keep], C)
        else:
            Xk, Nk = X[keep], normals[ci[keep]]
            J = np.hstack([np.cross(Xk, Nk), Nk])  # (k, 6): d/d(omega, t) of (Rx+t-c).n
            r = np.einsum("ij,ij->i", C - Xk, Nk)
            sol, *_ = np.linalg.lstsq(J, r, rcond=None)
            R, t = Rotation.from_rotvec(sol[:3]).as_matrix(), sol[3:]
        X_new = X @ R.T + t
        moved = float(np.abs(X_new - X).max())
        X = X_new
        if moved < tol:
            break
    return X


def edge_distortion(P: np.ndarray, X: np.ndarray, F: np.ndarray) -> float:
    """Mean |log(|x_i - x_j| / |p_i - p_j|)| over the mesh edges (0 for an isometry)."""
    E = unique_edges(F)
    lp = np.linalg.norm(P[E[:, 0]] - P[E[:, 1]], axis=1)
    lx = np.linalg.norm(X[E[:, 0]] - X[E[:, 1]], axis=1)
    ok = lp > 0
    return float(np.mean(np.abs(np.log(np.maximum(lx[ok], 1e-12) / lp[ok]))))


ANCHOR = 1e-6  # see arap_icp's linear solve


def solve_reusing(A: sp.csc_matrix, b: np.ndarray, x0: np.ndarray, lu=None,
                  rtol: float = 1e-7, maxiter: int = 60):
    """x with A x = b for the SPD A (N, N) of one ARAP-ICP iteration, and the
    factorization to reuse. Within a stage of the schedule only the data term's blocks of
    A change from one iteration to the next, so the factorization ``lu`` of the stage's
    first A preconditions conjugate gradients on the later ones, warm-started at ``x0``
    (a handful of triangular solves instead of a factorization: these were half of stage
    II's time). Where CG does not reach ``rtol``, or no ``lu`` is given, A itself is
    factorized (and returned for reuse). -> (x (N,), lu)."""
    if lu is not None:
        M = spla.LinearOperator(A.shape, matvec=lu.solve, dtype=np.float64)
        x, info = spla.cg(A, b, x0=x0, rtol=rtol, maxiter=maxiter, M=M)
        if info == 0:
            return x, lu
    lu = factorize(A)
    return lu.solve(b), lu


def factorize(A: sp.csc_matrix):
    """SuperLU of the SPD A (N, N) with a symmetric ordering (minimum degree on A^T + A)
    and pivots kept on the diagonal, as for a Cholesky factor: half the fill of SuperLU's
    default (COLAMD, an ordering for unsymmetric matrices) on ARAP ICP's systems, so every
    triangular solve of the CG above costs half (benchmarks/bench_arap.py)."""
    return spla.splu(A, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                     options={"SymmetricMode": True})


def landmark_arap(V: np.ndarray, F: np.ndarray, targets: np.ndarray, w: np.ndarray,
                  init: np.ndarray | None = None, iters: int = 10) -> np.ndarray:
    """ARAP deformation of the mesh (V (n, 3), F (m, 3)) whose vertices are pulled to
    ``targets`` (n, 3) with weights ``w`` (n,) (0: a free vertex, ``targets`` unread there):

        E(x) = sum_i sum_{j in N_i} |(x_i - x_j) - R_i (p_i - p_j)|^2 + sum_i w_i |x_i - t_i|^2

    (the ARAP term of ``arap_icp`` at w_arap = 1, its data term replaced by fixed
    correspondences). Minimized by alternation from ``init`` (default: ``targets`` where
    w > 0, else V): rotations R_i by Procrustes, then positions by one factorization of
    (2 L + diag(w)) reused for every iteration and all three coordinates (the system does
    not change: the correspondences are fixed). -> x (n, 3)."""
    P = np.asarray(V, dtype=np.float64)
    n = len(P)
    w = np.asarray(w, dtype=np.float64)
    t = np.where(w[:, None] > 0, np.asarray(targets, dtype=np.float64), 0.0)
    X = (np.where(w[:, None] > 0, t, P) if init is None
         else np.asarray(init, dtype=np.float64).copy())
    E = directed_edges(F)
    i, j = E[:, 0], E[:, 1]
    lu = factorize((2.0 * graph_laplacian(n, F) + sp.diags(w + ANCHOR)).tocsc())
    for _ in range(iters):
        R = procrustes_rotations(P, X, E)  # (n, 3, 3)
        b = scatter_add(i, np.einsum("nab,nb->na", R[i] + R[j], P[i] - P[j]), n)
        X = lu.solve(b + w[:, None] * t + ANCHOR * X)  # (n, 3)
    return X


def arap_icp(V: np.ndarray, F: np.ndarray, target: np.ndarray,
             target_normals: np.ndarray | None = None, *, init: np.ndarray | None = None,
             schedule=DEFAULT_SCHEDULE, iters: int = 15, w_point: float = 0.1,
             w_plane: float = 1.0, w_reverse: float = 0.5, max_dist: float | None = None,
             max_angle: float = 60.0, tol: float = 0.05, rigid: bool = True,
             unoriented: bool = False, rim: np.ndarray | None = None) -> ArapResult:
    """Deform the source mesh (V (n,3), F (m,3)), starting from ``init`` (default V), onto
    target points (N, 3) with optional unit normals (N, 3). ``max_dist`` defaults to 10
    mean edge lengths of the source. With ``rigid``, a rigid ICP first moves the start onto
    the target. Pairs whose normals differ by more than ``max_angle`` are dropped; with
    ``unoriented`` (normals estimated on a point cloud, whose sign may flip from patch to
    patch) the angle between the lines is used, so a flipped normal drops nothing (the
    point-to-plane term is sign-free already). ``rim`` (bool (N,), geometry/mesh.rim of a
    target mesh): target points no source vertex is pulled onto. Returns the deformed
    vertices and fit statistics."""
    P = np.asarray(V, dtype=np.float64)
    X = P.copy() if init is None else np.asarray(init, dtype=np.float64).copy()
    T = np.asarray(target, dtype=np.float64)
    n = len(P)
    E = directed_edges(F)
    h = mean_edge_length(P, F)
    max_dist = 10.0 * h if max_dist is None else max_dist
    cos_max = np.cos(np.radians(max_angle))
    agree = np.abs if unoriented else (lambda c: c)  # cosines of normals -> compared
    L2 = sp.kron(2.0 * graph_laplacian(n, F), sp.identity(3), format="csr")  # (3n, 3n)
    to_target = Nearest(T)
    if rigid:
        X = rigid_align(X, to_target, max_dist, target_normals)
    history = []
    residual, coverage = np.inf, 0.0
    lu = None
    for w_arap in schedule:
        for it in range(iters):
            NX = vertex_normals(X, F)
            # source -> target
            ci, cd = to_target(X)
            C = T[ci]
            Nn = target_normals[ci] if target_normals is not None else NX
            keep = cd < max_dist
            if rim is not None:
                keep &= ~rim[ci]
            if target_normals is not None:
                keep &= agree(np.einsum("ij,ij->i", NX, target_normals[ci])) > cos_max
            # target -> source
            vi, vd = Nearest(X)(T)
            rkeep = vd < max_dist
            if target_normals is not None:
                rkeep &= agree(np.einsum("ij,ij->i", NX[vi], target_normals)) > cos_max
            # rotations, then the linear solve
            R = procrustes_rotations(P, X, E)
            i, j = E[:, 0], E[:, 1]
            b_arap = scatter_add(i, np.einsum("nab,nb->na", R[i] + R[j], P[i] - P[j]), n)
            w = keep.astype(np.float64)
            A_blocks = (w_point * w)[:, None, None] * np.eye(3) + (w_plane * w)[:, None, None] * (
                Nn[:, :, None] * Nn[:, None, :])  # (n, 3, 3)
            b = w_arap * b_arap + np.einsum("nab,nb->na", A_blocks, C)
            cnt = np.bincount(vi[rkeep], minlength=n).astype(np.float64)
            A_blocks = A_blocks + (w_reverse * cnt)[:, None, None] * np.eye(3)
            for k in range(3):
                b[:, k] += w_reverse * np.bincount(vi[rkeep], weights=T[rkeep, k], minlength=n)
            rows = (np.arange(n)[:, None, None] * 3 + np.arange(3)[None, :, None]).repeat(3, 2)
            cols = (np.arange(n)[:, None, None] * 3 + np.arange(3)[None, None, :]).repeat(3, 1)
            D = sp.coo_matrix((A_blocks.ravel(), (rows.ravel(), cols.ravel())),
                              shape=(3 * n, 3 * n))
            # a vanishing pull to where each vertex is: a piece of the mesh with no data
            # pair at all (a loose vertex, a pinched-off bit) would make A singular
            A = (w_arap * L2 + D + ANCHOR * sp.identity(3 * n)).tocsc()
            rhs = b.reshape(-1) + ANCHOR * X.reshape(-1)
            X_new, lu = solve_reusing(A, rhs, X.reshape(-1), lu if it else None)
            X_new = X_new.reshape(n, 3)
            step = float(np.abs(X_new - X).max()) / h
            X = X_new
            residual = float(cd[keep].mean()) if keep.any() else np.inf
            coverage = float(keep.mean())
            history.append({"w_arap": w_arap, "iter": it, "residual": residual,
                            "coverage": coverage, "step": step})
            log.debug("arap_icp w=%.3g it=%d residual=%.5f coverage=%.3f step=%.2e", w_arap, it,
                      residual, coverage, step)
            if step < tol:
                break
    return ArapResult(X, residual, coverage, edge_distortion(P, X, F), history)
