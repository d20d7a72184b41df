"""Spectral map refinement: Laplace-Beltrami bases and ZoomOut, numpy in and numpy out.

The paper's pairwise results apply a non-rigid post-processing step to the generator's
maps (Table "Quantitative:Pairwise:Results": "both NM and our method apply non-rigid
registration as a post-processing step"). Ours is intrinsic: ZoomOut (Melzi et al. 2019)
started from the map that the mesh generator induces. The generator supplies what
ZoomOut alone lacks, a map without symmetry flips or swapped limbs; ZoomOut supplies what
template fitting lacks, a map that does not slide tangentially over near-isometric
surfaces.

Conventions (one pair A -> B):
    Phi_A (n_A, k)   eigenvectors of A's Laplacian, M_A-orthonormal (A scaled to area 1)
    Pi    (n_A, n_B) a pointwise or barycentric map A -> B; it pulls functions on B back
                     to A: f_A = Pi f_B
    C     (k, k)     the functional map B -> A in the two bases, C = Phi_A^T M_A Pi Phi_B,
                     so that Pi Phi_B ~ Phi_A C
The pointwise map of a C gives each vertex a of A the vertex b of B for which Phi_B[b] C^T
is nearest to Phi_A[a] (the adjoint recovery of pyFM and the ZoomOut paper).

The schedule starts coarse (k = 5): the coarsest maps can move a whole limb back, later
steps only sharpen. Measurements of these choices: docs/benchmarks.md, "Map refinement".
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as sla

from gencorres.geometry.nearest import nearest


class SpectralError(RuntimeError):
    """The eigensolver failed on a shape."""


@dataclass
class Basis:
    """The first k Laplace-Beltrami eigenpairs of a shape scaled to unit area."""

    evals: np.ndarray  # (k,) ascending, evals[0] ~ 0
    Phi: np.ndarray  # (n, k) M-orthonormal eigenvectors
    M: np.ndarray  # (n,) lumped vertex areas of the unit-area shape (sum 1)

    def project(self, G: np.ndarray) -> np.ndarray:
        """Spectral coefficients of functions G (n, d): Phi^T M G -> (k, d)."""
        return self.Phi.T @ (self.M[:, None] * G)


def laplacian(V: np.ndarray, F: np.ndarray | None):
    """Stiffness L (n, n) (positive semi-definite) and lumped mass M (n,) of the shape scaled
    to unit area (the stiffness does not change with scale; the mass is divided by the
    area). Meshes use the intrinsic-Delaunay ("robust") Laplacian of Sharp and Crane
    (2020), which stays valid on the non-manifold and sliver triangles of raw scans; point
    clouds use its point-cloud version (tufted local triangulations)."""
    import robust_laplacian

    V = np.asarray(V, dtype=np.float64)
    if F is not None and len(F):
        L, M = robust_laplacian.mesh_laplacian(V, np.asarray(F, dtype=np.int64))
    else:
        L, M = robust_laplacian.point_cloud_laplacian(V)
    m = np.asarray(M.diagonal(), dtype=np.float64)  # (n,)
    return sp.csr_matrix(L), m / m.sum()


def basis(V: np.ndarray, F: np.ndarray | None, k: int = 100) -> Basis:
    """The first ``k`` eigenpairs of the generalized problem L phi = lambda M phi
    (shift-invert Lanczos near 0). (n, 3), (m, 3) or None -> Basis with Phi (n, k).

    A mesh in pieces (a raw scan: islands cut off by holes, debris, loose vertices) is
    solved on its largest connected piece only: every other piece would add an
    eigenvalue 0 of its own (an indicator function), and loose vertices have no mass, so
    the first eigenvectors of the whole would say nothing about the body (on scans with
    six holes and a missing hand, 5-8 of the first 8 eigenvalues were 0 and ZoomOut from
    the generator's maps went from 11.6 to 56 template-to-all; docs/benchmarks.md). The
    other vertices take the basis of their nearest vertex of that piece and no mass, so
    they follow a map without weighing in its functional map.

    A point cloud is solved on its inliers (``geometry/points.inliers``), and its stray
    points take the rows of their nearest inliers in the same way: a stray's tufted
    triangles join parts of the body that lie apart (on the hard set's clouds with 2 %
    strays the first nonzero eigenvalues were 10.1, 13.6, 15.9 against 4.1, 4.5, 6.8
    without them, the spectrum of a body whose limbs are glued)."""
    Fc, kept = core(V, F)
    if len(kept) == len(V):
        return _basis(V, F, k)
    b = _basis(V[kept], Fc, k)
    row = nearest(V, V[kept])  # (n,) the core vertex nearest each vertex: its row
    row[kept] = np.arange(len(kept))
    m = np.zeros(len(V))
    m[kept] = b.M
    return Basis(b.evals, b.Phi[row], m)


def core(V: np.ndarray, F: np.ndarray | None):
    """The part of a shape that its Laplacian basis is solved on (:func:`basis`): a mesh's
    largest connected piece (a loose vertex is a piece of one), a point cloud's inliers
    (``geometry/points.inliers``). (n, 3), (m, 3) or None -> (the piece's faces in its own
    vertex numbering (m_c, 3) or None, kept (n_c,) indices into V)."""
    if F is not None and len(F):
        from gencorres.geometry.mesh import largest_component

        _, Fc, kept = largest_component(V, F)
        return Fc, kept
    from gencorres.geometry.points import inliers

    return None, inliers(V)


def _basis(V: np.ndarray, F: np.ndarray | None, k: int) -> Basis:
    return eigenbasis(*laplacian(V, F), k)


def eigenbasis(L, m: np.ndarray, k: int) -> Basis:
    """The first ``k`` eigenpairs of L phi = lambda diag(m) phi for a stiffness L (n, n)
    and lumped mass m (n,), as from :func:`laplacian` (or such a pair edited: a
    benchmark's Laplacian with edges cut). -> Basis with Phi (n, min(k, n - 2))."""
    n = L.shape[0]
    k = min(k, n - 2)
    M = sp.diags(m)
    rng = np.random.default_rng(0)  # a fixed start vector: the same basis every run
    try:
        evals, Phi = sla.eigsh(L, k=k, M=M, sigma=-1e-3, which="LM",
                               v0=rng.standard_normal(n))
    except (sla.ArpackError, sla.ArpackNoConvergence, RuntimeError) as exc:
        raise SpectralError(f"Laplacian eigenvectors: {exc}") from exc
    order = np.argsort(evals)
    evals, Phi = evals[order], Phi[:, order]
    # a sign convention, so that bases of the same shape agree across runs
    Phi *= np.where(Phi.sum(0) < 0, -1.0, 1.0)[None]
    return Basis(np.maximum(evals, 0.0), Phi, m)


def pullback(Pi, Phi_B: np.ndarray) -> np.ndarray:
    """Pi Phi_B: B's basis at the points that A's vertices map to, (n_A, k). ``Pi`` is a
    vertex map (n_A,) of indices into B or a sparse (n_A, n_B) barycentric matrix."""
    if sp.issparse(Pi):
        return np.asarray(Pi @ Phi_B)
    return Phi_B[np.asarray(Pi)]


def functional_map(A: Basis, B: Basis, Pi, k: int) -> np.ndarray:
    """C = Phi_A^T M_A Pi Phi_B in the first k eigenvectors of both: (k, k)."""
    return A.project(pullback(Pi, B.Phi[:, :k]))[:k]


def pointwise(A: Basis, B: Basis, C: np.ndarray) -> np.ndarray:
    """The vertex map A -> B of a functional map C (k, k): (n_A,) indices into B, each
    vertex a to the b with Phi_B[b] C^T nearest Phi_A[a]."""
    k = C.shape[0]
    return nearest(A.Phi[:, :k], B.Phi[:, :k] @ C.T)


def schedule(k_init: int = 5, k_fine: int = 20, k_final: int = 100, step: int = 5,
             wide_from: int = 100) -> list:
    """Basis sizes of the ZoomOut iterations: steps of 1 from ``k_init`` to ``k_fine``, then
    of ``step`` up to ``wide_from``, then of 2 ``step`` up to ``k_final`` (which is always
    the last; up to ``k_final`` = 100 the same as before the wider steps). The wider steps
    at the top cost a third less time than ``step`` all the way to 150 and end on maps as
    accurate (three hard pairs: 1.85 / 1.82 against 1.85 / 1.83 x100; docs/benchmarks.md,
    "The refinement's final basis size")."""
    k_fine = min(k_fine, k_final)
    wide = min(max(wide_from, k_fine), k_final)
    return (list(range(k_init, k_fine)) + list(range(k_fine, wide, step))
            + list(range(wide, k_final, 2 * step)) + [k_final])


def zoomout(A: Basis, B: Basis, Pi, ks: list | None = None) -> np.ndarray:
    """ZoomOut (Melzi et al. 2019): for each k of ``ks`` (default ``schedule()``), C of size
    k from the map, then the map from C. ``Pi``: the initial map A -> B (indices (n_A,) or
    a sparse barycentric (n_A, n_B)). Returns the vertex map (n_A,) int64."""
    k_max = min(A.Phi.shape[1], B.Phi.shape[1])
    T = Pi
    for k in sorted({min(k, k_max) for k in (ks or schedule())}):
        T = pointwise(A, B, functional_map(A, B, T, k))
    return T


def zoomout_smooth(A: Basis, B: Basis, U_B: np.ndarray, T: np.ndarray, w: float = 3.0,
                   k: int = 150, steps: int = 10) -> np.ndarray:
    """ZoomOut steps at one basis size k whose nearest-neighbour step also asks the map to
    be smooth in space. With C the functional map of T (k x k) and

        Y = Phi_A Phi_A^T M_A U_B[T]      (n_A, 3): where T sends A's vertices, in B's
                                          coordinates U_B (n_B, 3), band-limited to k on A

    each vertex a of A goes to the vertex b of B nearest in [Phi_B C^T, w U_B] to
    [Phi_A, w Y] at a: the spectral match of ZoomOut, pulled towards where its neighbours
    on A are sent. Plain ZoomOut matches each vertex on its own, so a map keeps the
    scatter that the basis cannot see (on a point cloud, whose Laplacian glues limbs that
    touch and carries the noise, ZoomOut started from the true maps drifts to 3.2 x100);
    with the term it stays at 2.5. ``U_B``: B's vertices divided by sqrt(area), so that
    ``w`` does not depend on the shapes' size. -> (n_A,) int64.

    `eval` applies it to each refined map before the consensus ([maps] smooth): on the
    hard set's vertex-only clouds 5.33 -> 4.01 x100 all pairs, clean meshes 1.98 -> 1.96,
    merged-limb scans 6.61 -> 6.62 (docs/benchmarks.md, "The final maps smoothed in
    space")."""
    k = min(k, A.Phi.shape[1], B.Phi.shape[1])
    Phi_A, Phi_B = A.Phi[:, :k], B.Phi[:, :k]  # (n_A, k), (n_B, k)
    U_B = np.asarray(U_B, dtype=np.float64)
    T = np.asarray(T)
    for _ in range(steps):
        C = functional_map(A, B, T, k)  # (k, k)
        Y = Phi_A @ A.project(U_B[T])[:k]  # (n_A, 3)
        T = nearest(np.hstack([Phi_A, w * Y]), np.hstack([Phi_B @ C.T, w * U_B]))
    return T


# ----------------------------------------------------------------------------- maps from scratch

def wks(b: Basis, n_energies: int = 100, sigma_steps: float = 7.0) -> np.ndarray:
    """Wave-kernel signatures (Aubry et al. 2011) of a shape from its basis: at log-energies
    e spread over [log lambda_1, log lambda_k],
        WKS(x, e) = sum_i phi_i(x)^2 exp(-(e - log lambda_i)^2 / 2 sigma^2) / sum_i (same)
    with sigma = sigma_steps energy steps, each column scaled to unit M-norm.
    -> (n, n_energies)."""
    lam = np.maximum(b.evals[1:], 1e-12)  # (k-1,) the constant eigenvector carries nothing
    Phi = b.Phi[:, 1:]
    log_l = np.log(lam)
    e = np.linspace(log_l[0], log_l[-1], n_energies)  # (q,)
    sigma = sigma_steps * (e[1] - e[0])
    G = np.exp(-(e[None, :] - log_l[:, None]) ** 2 / (2 * sigma ** 2))  # (k-1, q)
    D = (Phi ** 2) @ G / G.sum(0)[None]  # (n, q)
    return D / np.sqrt((b.M[:, None] * D ** 2).sum(0))[None]


def face_gradients(V: np.ndarray, F: np.ndarray, U: np.ndarray):
    """Per-face gradients of piecewise-linear functions U (n, k) on the mesh (V, F):
    grad u = (1 / 2A) N x sum_i u_i e_i over each face's vertices i, e_i its opposite edge.
    -> (gradients (m, 3, k), unit face normals (m, 3), face areas (m,))."""
    P = V[F]  # (m, 3, 3)
    E = np.stack([P[:, 2] - P[:, 1], P[:, 0] - P[:, 2], P[:, 1] - P[:, 0]], axis=1)  # (m,3,3)
    Nf = np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0])  # (m, 3)
    dbl = np.maximum(np.linalg.norm(Nf, axis=1), 1e-30)  # 2A
    Nf = Nf / dbl[:, None]
    NxE = np.cross(Nf[:, None, :], E)  # (m, 3, 3)
    grad = np.einsum("mic,mik->mck", NxE, U[F]) / dbl[:, None, None]  # (m, 3, k)
    return grad, Nf, dbl / 2


def orientation_operators(V: np.ndarray, F: np.ndarray, b: Basis, D: np.ndarray, k: int):
    """For each descriptor d (column of D (n, q)), the operator g -> <N x grad d, grad g>
    in the first k basis functions (Ren et al. 2018): an orientation-preserving map C
    commutes with it (C O_B = O_A C), a mirror map anticommutes. -> (q, k, k)."""
    Phi = b.Phi[:, :k]
    gPhi, Nf, area = face_gradients(V, F, Phi)  # (m, 3, k)
    gD, _, _ = face_gradients(V, F, D)  # (m, 3, q)
    rot = np.cross(Nf[:, :, None], gD, axis=1)  # (m, 3, q) N x grad d
    w = area / area.sum()  # (m,) the unit-area shape's face weights
    Phi_f = Phi[F].mean(1) * w[:, None]  # (m, k)
    h = np.einsum("mcq,mck->qmk", rot, gPhi)  # (q, m, k)
    return np.einsum("mi,qmj->qij", Phi_f, h)  # (q, k, k)


def resolvent_mask(lam_A: np.ndarray, lam_B: np.ndarray, gamma: float = 0.5) -> np.ndarray:
    """The Laplacian-commutativity weights of C (k_A, k_B) in the resolvent form of Ren et
    al. (2019): |R(lam_A_i) - R(lam_B_j)|^2 with R(x) = 1 / (x^gamma - i) on spectra divided
    by their common largest value; bounded, unlike (lam_A_i - lam_B_j)^2, and zero on the
    same pairs. -> (k_A, k_B)."""
    scale = max(np.abs(lam_A).max(), np.abs(lam_B).max(), 1e-12)
    ga, gb = (np.abs(lam_A) / scale) ** gamma, (np.abs(lam_B) / scale) ** gamma
    re_a, im_a = ga / (ga ** 2 + 1), 1 / (ga ** 2 + 1)
    re_b, im_b = gb / (gb ** 2 + 1), 1 / (gb ** 2 + 1)
    return (re_a[:, None] - re_b[None]) ** 2 + (im_a[:, None] - im_b[None]) ** 2


def commutator_gram(X_A: np.ndarray, X_B: np.ndarray) -> np.ndarray:
    """sum_d R_d^T R_d, where R_d c = vec(C X_B[d] - X_A[d] C) is C's failure to commute
    with the d-th pair of operators (c = C.ravel(), so R_d = kron(I, X_B[d]^T) -
    kron(X_A[d], I)). Expanded, kron(I, sum X_B X_B^T) + kron(sum X_A^T X_A, I) - sum
    kron(X_A, X_B) - sum kron(X_A^T, X_B^T): k^4 work per pair, not the k^6 of forming
    R_d^T R_d. (q, k, k), (q, k, k) -> (k^2, k^2)."""
    k = X_A.shape[1]
    Id = np.eye(k)
    G = (np.kron(Id, np.einsum("dij,dlj->il", X_B, X_B))
         + np.kron(np.einsum("dji,djl->il", X_A, X_A), Id))
    cross = np.einsum("dij,dkl->ikjl", X_A, X_B) + np.einsum("dji,dlk->ikjl", X_A, X_B)
    return G - cross.reshape(k * k, k * k)


def descriptor_map(VA, FA, A: Basis, VB, FB, B: Basis, k: int = 20, n_descr: int = 50,
                   w_descr: float = 1.0, w_lap: float = 0.1, w_dcomm: float = 0.3,
                   w_orient: float = 3.0, reversing: bool = False) -> np.ndarray:
    """A functional map C (k, k) B -> A from nothing but the two shapes: WKS descriptors
    preserved (C b = a), commuting with the Laplacians (C Lambda_B = Lambda_A C, in the
    resolvent form), with the descriptors' multiplication operators and with their
    orientation operators (so that the map is not the left-right mirror image that
    intrinsic descriptors alone cannot tell from the right one). All four terms are
    quadratic in C: one least-squares solve over its k^2 entries, each term scaled to the
    same mean curvature before its weight is applied. The recipe is pyFM's; the weights were
    chosen on 15 pairs of a hard synthetic set (docs/benchmarks.md, "Maps from scratch").

    ``reversing``: the map that reverses orientation instead (C O_B = -O_A C), e.g. a
    body's left-right symmetry when A and B are the same shape.

    (n_A, 3), (m_A, 3), Basis, ... -> C (k, k)."""
    k = min(k, A.Phi.shape[1], B.Phi.shape[1])
    DA = wks(A, 2 * n_descr)[:, ::2]  # (n_A, q)
    DB = wks(B, 2 * n_descr)[:, ::2]
    a = A.project(DA)[:k]  # (k, q)
    bb = B.project(DB)[:k]
    Id = np.eye(k)

    def normalized(H):  # (k^2, k^2) -> unit mean diagonal
        return H / max(np.trace(H) / len(H), 1e-30)

    # c = C.ravel(); C X -> kron(I, X^T) c; X C -> kron(X, Id) c
    K = np.kron(Id, bb.T)  # (k q, k^2)
    H_d = K.T @ K
    s_d = max(np.trace(H_d) / len(H_d), 1e-30)
    H = w_descr * H_d / s_d
    rhs = w_descr * K.T @ a.ravel() / s_d
    H += w_lap * normalized(np.diag(resolvent_mask(A.evals[:k], B.evals[:k]).ravel()))
    PA, PB = A.Phi[:, :k], B.Phi[:, :k]
    # the descriptors' multiplication operators Phi^T diag(M d_q) Phi (q, k, k); one
    # contraction (a batched (q, k, n) @ (n, k) matmul was 50x slower)
    X_A = np.einsum("nk,nq,nl->qkl", PA, A.M[:, None] * DA, PA, optimize=True)
    X_B = np.einsum("nk,nq,nl->qkl", PB, B.M[:, None] * DB, PB, optimize=True)
    H += w_dcomm * normalized(commutator_gram(X_A, X_B))
    if w_orient > 0:
        O_A = orientation_operators(VA, FA, A, DA, k)
        O_B = orientation_operators(VB, FB, B, DB, k)
        H += w_orient * normalized(commutator_gram(-O_A if reversing else O_A, O_B))
    try:
        C = np.linalg.solve(H + 1e-9 * np.eye(k * k), rhs).reshape(k, k)
    except np.linalg.LinAlgError as exc:
        raise SpectralError(f"functional map from descriptors: {exc}") from exc
    if not np.isfinite(C).all():  # degenerate triangles or a broken basis
        raise SpectralError("functional map from descriptors: not finite")
    return C


def orientation(FA: np.ndarray, VB: np.ndarray, FB: np.ndarray | None, T: np.ndarray,
                normals_B: np.ndarray | None = None) -> float:
    """How much a vertex map A -> B keeps the orientation of A's triangles: the mean sign of
    <(B[T b] - B[T a]) x (B[T c] - B[T a]), normals of B at T a, T b, T c> over the faces
    (a, b, c) of A whose image is not collapsed. About +0.6 for good maps between
    consistently oriented meshes (noise flips some small images), near 0 or below where a
    map mirrors part of the shape (a left-right flip reverses orientation). B may be a
    point cloud: ``FB`` None and its consistently oriented ``normals_B`` (n_B, 3) given
    (e.g. those of a mesh fitted to it; its own estimated ones may flip)."""
    from gencorres.geometry.mesh import vertex_normals

    n_B = normals_B if normals_B is not None else vertex_normals(VB, FB)  # (n_B, 3)
    TF = T[FA]  # (m_A, 3)
    cr = np.cross(VB[TF[:, 1]] - VB[TF[:, 0]], VB[TF[:, 2]] - VB[TF[:, 0]])  # (m_A, 3)
    s = np.sign((cr * n_B[TF].sum(1)).sum(1))  # (m_A,)
    s = s[np.linalg.norm(cr, axis=1) > 0]
    return float(s.mean()) if len(s) else 0.0


def choose(VA: np.ndarray, FA: np.ndarray, VB: np.ndarray, FB: np.ndarray | None,
           T0: np.ndarray, candidates: list, n_sources: int = 24,
           normals_B: np.ndarray | None = None,
           area_B: float | None = None) -> tuple[int, dict]:
    """Which map A -> B to keep: the generator's T0 or one of the refined ``candidates``
    (each (n_A,)), from geodesics only (no ground truth). From ``n_sources`` farthest-point
    vertices s of A,

        distortion(T) = geodesic.isometry_distortion (how far T is from an isometry)
        moved(T)      = median over s of d_B(T0 s, T s) / sqrt(area_B)

    A candidate is out if it mirrors the shape where T0 does not: the left-right flip of a
    body is as isometric as the right map, so the geodesics cannot tell them apart, but it
    reverses orientation (``orientation`` below half of T0's; where T0's own is under 0.2,
    the meshes are not consistently oriented and this test is skipped). It is out too if it
    is more than twice as distorted as T0 (a broken map). The best remaining candidate
    minimizes distortion + moved (as isometric as possible and as close as possible to the
    generator's map) and replaces T0; T0 stays only where every candidate is out.

    Distortion is not asked to improve on T0's: between bodies of different builds the
    true map is not an isometry, and a generator's map that slides smoothly over the
    surface can be less distorted than a far more accurate ZoomOut map. ZoomOut from a
    coarse start sometimes lands on a half-mirrored map, which the orientation test
    catches (docs/benchmarks.md).

    B may be a point cloud (``FB`` None): its geodesics on the kNN graph, scaled by
    ``area_B``, its orientation from ``normals_B`` (both e.g. of a mesh fitted to it); a
    point cloud A is passed as a mesh fitted to it, with the maps read at that mesh's
    vertices (``Refiner`` does both).

    Returns (index into candidates, or -1 for T0; a dict of the numbers)."""
    from gencorres.geometry.geodesic import isometry_distortion

    maps = [T0, *candidates]
    dist, D_B, s = isometry_distortion(VA, FA, VB, FB, maps, n_sources,
                                       area_B=area_B)  # (c,), (c, s, n_B)
    moved = np.array([np.median(D_B[0][np.arange(len(s)), T[s]]) for T in maps])  # (c,)
    orient = np.array([orientation(FA, VB, FB, T, normals_B) for T in maps])  # (c,)
    score = dist + moved
    if orient[0] >= 0.2:
        score[orient < 0.5 * orient[0]] = np.inf  # mirrored where T0 is not
    score[dist > 2.0 * dist[0]] = np.inf  # broken
    score[0] = np.inf  # T0 is the fallback, not a candidate
    best = int(np.argmin(score)) if np.isfinite(score).any() else 0
    kept = best > 0
    info = {"kept": bool(kept), "distortion_before": float(dist[0]),
            "distortion_after": float(dist[best]), "moved": float(moved[best]),
            "orientation_before": float(orient[0]), "orientation_after": float(orient[best]),
            "candidate": best - 1}
    return (best - 1 if kept else -1), info


def from_scratch(VA, FA, A: Basis, VB, FB, B: Basis, ks: list | None = None) -> np.ndarray:
    """A vertex map A -> B that owes nothing to a generator: ``descriptor_map`` at the
    first basis size of ``ks`` (default ``schedule(20, 20)``), then ZoomOut along ``ks``.
    The map a user could make without us; ``prefer`` decides when it replaces ours.
    -> (n_A,) int64. Raises SpectralError where the shapes give no finite map."""
    ks = ks or schedule(20, 20)
    C = descriptor_map(VA, FA, A, VB, FB, B, k=ks[0])
    return zoomout(A, B, pointwise(A, B, C), ks)


def prefer(VA: np.ndarray, FA: np.ndarray, VB: np.ndarray, FB: np.ndarray, T: np.ndarray,
           T_new: np.ndarray, ratio: float = 1.0, n_sources: int = 24,
           distortion_T: float | None = None) -> tuple[bool, dict]:
    """Whether ``T_new`` (a map from scratch) should replace ``T`` (the generator's map or
    its refinement): it must keep orientation (``orientation`` at least 0.2: intrinsic
    descriptors cannot tell a body from its mirror image) and be less distorted than
    ``ratio`` times T's distortion (geodesic.isometry_distortion; ``distortion_T`` where
    it is known already, from ``choose``); no ground truth.
    -> (replace?, {"distortion": T_new's, "orientation": T_new's})."""
    from gencorres.geometry.geodesic import isometry_distortion

    if distortion_T is None:
        dist, _, _ = isometry_distortion(VA, FA, VB, FB, [T, T_new], n_sources)
    else:
        d_new, _, _ = isometry_distortion(VA, FA, VB, FB, [T_new], n_sources)
        dist = np.array([distortion_T, d_new[0]])
    orient = orientation(FA, VB, FB, T_new)
    keep = bool(orient >= 0.2 and dist[1] < ratio * dist[0])
    return keep, {"distortion": float(dist[1]), "orientation": float(orient),
                  "distortion_kept": float(dist[0])}

