"""The induced-correspondence regularizers of GenCorres (paper section 4, appendix A).

A mesh with vertices g (n, 3) discretizes f(x, z) = 0. Moving the latent by eps*v moves the
surface; the induced displacement d^v (3n,) of the vertices is the most rigid/conformal one
that stays on the moving surface (``Eq:Quad:Programming``):

    d^v = argmin_d  d^T L_bar d + mu |d|^2   s.t.  C d = -eps F v
    d^v = -eps G v,   G = L_mu^-1 C^T (C L_mu^-1 C^T)^-1 F       (``Eq:Displacement:Defn``)

with L_bar = alpha L_arap + L_acap (alpha = 10; appendix A.1, A.2), C (n, 3n) the block
diagonal of the normals df/dx(g_i, z)^T and F (n, d) the rows df/dz(g_i, z)^T (appendix A.3).

    r_geo = Tr(E)  (or sum sqrt eig E),  E = F^T (C L_mu^-1 C^T)^-1 F   (``Eq:Geo:Regu:Term``,
                                                                        ``Eq:Geo:Regu:Loss``)
    r_cyc = |dG/dz e_i|_F^2 by finite differences        (``Eq:3:Cycle:Consistency``,
                                                           ``Eq:Corres:Consistency``)

How it is computed (never a dense 3n x 3n inverse): L_bar is assembled sparse from its
blocks; the saddle-point (KKT) system [[L_mu, C^T], [C, 0]] is factorized once per
evaluation (scipy SuperLU) and solved for the d columns of F, or for a few random latent
directions (Hutchinson) when ``n_dirs`` is set. The gradient reaches the decoder through C
and F only (L_bar is a constant of the mesh, as in the paper): a custom autograd function
back-propagates through the solve with one more KKT solve (adjoint method), and C and F are
themselves gradients of f built with ``create_graph=True`` (double backprop).

``dense_reference`` is the paper's formula with dense matrices, kept small and exact, for the
tests and the benchmark to compare against.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import torch

from gencorres.geometry.mesh import directed_edges, graph_laplacian, scatter_add

ALPHA = 10.0
MU = 1e-4


# ----------------------------------------------------------------------------- L_bar

def cross_matrix(e: np.ndarray) -> np.ndarray:
    """[e]x, the matrix of the cross product e x ., for each row: (m, 3) -> (m, 3, 3)."""
    X = np.zeros(e.shape[:-1] + (3, 3))
    X[..., 0, 1], X[..., 0, 2] = -e[..., 2], e[..., 1]
    X[..., 1, 0], X[..., 1, 2] = e[..., 2], -e[..., 0]
    X[..., 2, 0], X[..., 2, 1] = -e[..., 1], e[..., 0]
    return X


def block_sparse(rows: np.ndarray, cols: np.ndarray, blocks: np.ndarray,
                 shape_blocks: tuple[int, int]) -> sp.csr_matrix:
    """Sparse matrix from (b, p, q) blocks placed at block positions (rows[k], cols[k]);
    repeated positions add up. Shape (shape_blocks[0] p, shape_blocks[1] q)."""
    b, p, q = blocks.shape
    r = (rows[:, None, None] * p + np.arange(p)[None, :, None]) + np.zeros((1, 1, q), int)
    c = (cols[:, None, None] * q + np.arange(q)[None, None, :]) + np.zeros((1, p, 1), int)
    M = sp.coo_matrix((blocks.ravel(), (r.ravel(), c.ravel())),
                      shape=(shape_blocks[0] * p, shape_blocks[1] * q))
    return M.tocsr()


def _hessian(g: np.ndarray, F: np.ndarray, conformal: bool) -> sp.csr_matrix:
    """2 L (x) I_3 - B D B^T of appendix A.1 (ARAP) or A.2 (ACAP, conformal=True)."""
    n = len(g)
    E = directed_edges(F)  # (2e, 2): j in N_i
    i, j = E[:, 0], E[:, 1]
    e = g[i] - g[j]  # (2e, 3) e_ij
    ee = e[:, :, None] * e[:, None, :]  # (2e, 3, 3)
    sq = (e * e).sum(axis=1)  # (2e,)
    if conformal:  # B_ij = (-e_ij, [e_ij]x) (3 x 4); D_ii^-1 = sum |e|^2 I_4 - diag(0, e e^T)
        Bij = np.concatenate([-e[:, :, None], cross_matrix(e)], axis=2)  # (2e, 3, 4)
        Dinv_terms = sq[:, None, None] * np.eye(4)
        Dinv_terms[:, 1:, 1:] -= ee
    else:  # B_ij = [e_ij]x; D_ii^-1 = sum |e|^2 I_3 - e e^T
        Bij = cross_matrix(e)  # (2e, 3, 3)
        Dinv_terms = sq[:, None, None] * np.eye(3) - ee
    Dinv = scatter_add(i, Dinv_terms, n)  # (n, k, k), k = 4 (conformal) or 3
    D = np.linalg.pinv(Dinv)  # (n, k, k); pinv: a 1-ring of parallel edges is rank-deficient
    Bii = scatter_add(i, Bij, n)  # (n, 3, k)
    ar = np.arange(n)
    B = block_sparse(np.concatenate([ar, i]), np.concatenate([ar, j]),
                     np.concatenate([Bii, Bij]), (n, n))  # (3n, kn)
    Dm = block_sparse(ar, ar, D, (n, n))  # (kn, kn)
    L = sp.kron(graph_laplacian(n, F), sp.identity(3), format="csr")
    return (2.0 * L - B @ Dm @ B.T).tocsr()


def arap_hessian(g: np.ndarray, F: np.ndarray) -> sp.csr_matrix:
    """L_bar^arap (3n, 3n): d^T L_bar^arap d = sum_i min_c sum_j |c x e_ij - (d_i - d_j)|^2
    (``Eq:ARAP:Implicit:Obj``). Infinitesimal rigid motions are its null space."""
    return _hessian(np.asarray(g, np.float64), F, conformal=False)


def acap_hessian(g: np.ndarray, F: np.ndarray) -> sp.csr_matrix:
    """L_bar^acap (3n, 3n) (``Eq:ACAP:Implicit:Obj``): infinitesimal similarities are its
    null space."""
    return _hessian(np.asarray(g, np.float64), F, conformal=True)


def deformation_hessian(g: np.ndarray, F: np.ndarray, alpha: float = ALPHA,
                        arap_only: bool = False) -> sp.csr_matrix:
    """L_bar = alpha L_arap + L_acap (3n, 3n), or L_arap alone for the paper's ablation."""
    if arap_only:
        return arap_hessian(g, F)
    return (alpha * arap_hessian(g, F) + acap_hessian(g, F)).tocsr()


# ----------------------------------------------------------------------------- the solve

def constraint_matrix(normals: np.ndarray) -> sp.csr_matrix:
    """C (n, 3n): row i holds df/dx(g_i)^T in columns 3i..3i+2."""
    n = len(normals)
    return sp.csr_matrix((normals.ravel(), np.arange(3 * n), np.arange(0, 3 * n + 1, 3)),
                         shape=(n, 3 * n))


class InducedSystem:
    """The per-mesh constant L_mu = L_bar + mu I (3n, 3n)."""

    def __init__(self, L_bar: sp.csr_matrix, mu: float = MU):
        self.L_mu = (L_bar + mu * sp.identity(L_bar.shape[0])).tocsc()
        self.mu = mu

    @property
    def n(self) -> int:
        return self.L_mu.shape[0] // 3

    def kkt(self, normals: np.ndarray):
        """Factorization of K = [[L_mu, C^T], [C, 0]] (4n, 4n) for these normals."""
        C = constraint_matrix(normals)
        K = sp.bmat([[self.L_mu, C.T], [C, None]], format="csc")
        return spla.splu(K)


def _kkt_solve(lu, n: int, top: np.ndarray, bottom: np.ndarray):
    """K [x; y] = [top; bottom] for (3n, m) and (n, m) right-hand sides."""
    sol = lu.solve(np.concatenate([top, bottom], axis=0))
    return sol[:3 * n], sol[3 * n:]


class _Induced(torch.autograd.Function):
    """(normals (n,3), W (n,m)) -> (Y = S^-1 W (n,m), G = L_mu^-1 C^T Y (n,3,m)),
    S = C L_mu^-1 C^T, from one KKT solve: K [d; lam] = [0; -W] gives lam = Y, d = -G.

    With W = F this is Eq:Displacement:Defn: G is the map v -> -d^v / eps and F^T Y = E.
    Backward (adjoint method), K being symmetric: a = K^-1 [dl/dd; dl/dlam], then
    dl/dW = -a_lam and dl/dC = -(lam a_d^T + a_lam d^T), of which only C's blocks (the
    normals) are kept. One more solve with the same factorization."""

    @staticmethod
    def forward(ctx, normals, W, system):
        ctx.set_materialize_grads(False)
        n = normals.shape[0]
        nrm = normals.detach().cpu().double().numpy()
        Wn = W.detach().cpu().double().numpy()
        lu = system.kkt(nrm)
        d, lam = _kkt_solve(lu, n, np.zeros((3 * n, Wn.shape[1])), -Wn)
        ctx.lu, ctx.d, ctx.lam = lu, d, lam
        ctx.meta = (normals.dtype, normals.device, W.dtype, W.device)
        like = dict(dtype=W.dtype, device=W.device)
        return torch.as_tensor(lam, **like), torch.as_tensor(-d.reshape(n, 3, -1), **like)

    @staticmethod
    def backward(ctx, gY, gG):
        d, lam = ctx.d, ctx.lam
        n, m = lam.shape
        g_d = np.zeros_like(d) if gG is None else -gG.detach().cpu().double().numpy().reshape(
            3 * n, m)
        g_lam = np.zeros_like(lam) if gY is None else gY.detach().cpu().double().numpy()
        a_d, a_lam = _kkt_solve(ctx.lu, n, g_d, g_lam)
        grad_nrm = -(np.einsum("ik,iak->ia", lam, a_d.reshape(n, 3, m))
                     + np.einsum("ik,iak->ia", a_lam, d.reshape(n, 3, m)))
        nd, ndev, wd, wdev = ctx.meta
        return (torch.as_tensor(grad_nrm, dtype=nd, device=ndev),
                torch.as_tensor(-a_lam, dtype=wd, device=wdev), None)


def induced(normals: torch.Tensor, W: torch.Tensor, system: InducedSystem):
    """Y = (C L_mu^-1 C^T)^-1 W (n, m) and G = L_mu^-1 C^T Y (n, 3, m), differentiable in
    normals (n, 3) = df/dx at the vertices and W (n, m) (F, or F times latent directions)."""
    return _Induced.apply(normals, W, system)


def latent_directions(d: int, n_dirs: int | None, generator: torch.Generator | None = None,
                      dtype=torch.float64) -> torch.Tensor:
    """V (d, m): the identity when n_dirs is None (exact traces), else m Rademacher columns
    scaled by 1/sqrt(m) so that tr(V^T E V) estimates tr(E) (Hutchinson)."""
    if n_dirs is None or n_dirs >= d:
        return torch.eye(d, dtype=dtype)
    V = torch.randint(0, 2, (d, n_dirs), generator=generator).to(dtype) * 2 - 1
    return V / np.sqrt(n_dirs)


def r_geo(normals: torch.Tensor, Fz: torch.Tensor, system: InducedSystem,
          norm: str = "trace", V: torch.Tensor | None = None) -> torch.Tensor:
    """r_geo of one latent (``Eq:Geo:Regu:Term``, ``Eq:Geo:Regu:Loss``, without the constant
    Vol(B_d)/d): Tr(E) with norm='trace', sum_k sqrt(lambda_k(E)) with norm='nuclear' (the
    authors' code). normals (n, 3), Fz (n, d); V (d, m) latent directions (trace only)."""
    if norm == "nuclear":
        Y, _ = induced(normals, Fz, system)
        E = Fz.T @ Y  # (d, d)
        lam = torch.linalg.eigvalsh(0.5 * (E + E.T))
        return lam.clamp_min(1e-12).sqrt().sum()
    if norm != "trace":
        raise ValueError(f"unknown norm {norm!r}: 'trace' or 'nuclear'")
    W = Fz if V is None else Fz @ V.to(Fz.dtype)  # (n, m)
    Y, _ = induced(normals, W, system)
    return (W * Y).sum()


def r_cyc(normals0: torch.Tensor, Fz0: torch.Tensor, normals1: torch.Tensor,
          Fz1: torch.Tensor, system: InducedSystem, eps: float,
          V: torch.Tensor | None = None) -> torch.Tensor:
    """|G(z + eps e_i) - G(z)|_F^2 / eps^2, the finite-difference estimate of
    |dG/dz e_i|_F^2 (``Eq:Corres:Consistency``), both G on the mesh of z. The paper's text
    divides by eps once; we use the derivative's eps^2, which only rescales lambda_cyc."""
    W0 = Fz0 if V is None else Fz0 @ V.to(Fz0.dtype)
    W1 = Fz1 if V is None else Fz1 @ V.to(Fz1.dtype)
    _, G0 = induced(normals0, W0, system)
    _, G1 = induced(normals1, W1, system)
    return ((G1 - G0) ** 2).sum() / eps ** 2


# ----------------------------------------------------------------------------- C and F

def implicit_jacobians(decoder, g: torch.Tensor, z: torch.Tensor, create_graph: bool = True):
    """normals = df/dx (n, 3) and F = df/dz (n, d) at mesh vertices g (n, 3) for latent z (d,),
    kept differentiable in the decoder's parameters (double backprop)."""
    x = g.detach().clone().requires_grad_(True)
    zr = z.detach().reshape(1, -1).expand(len(g), -1).clone().requires_grad_(True)
    out = decoder(x, zr).reshape(-1)
    nrm, Fz = torch.autograd.grad(out.sum(), (x, zr), create_graph=create_graph)
    return nrm, Fz


# ----------------------------------------------------------------------------- reference

def dense_reference(normals: torch.Tensor, Fz: torch.Tensor, L_bar: np.ndarray,
                    mu: float = MU):
    """The paper's formulas with dense matrices (for tests and benchmarks only):
    returns (G (n, 3, d), E (d, d)) with L_mu = L_bar + mu I, or pseudo-inverses when mu = 0."""
    n, d = Fz.shape
    Lb = torch.as_tensor(np.asarray(L_bar.todense() if sp.issparse(L_bar) else L_bar),
                         dtype=Fz.dtype)
    C = (torch.eye(n, dtype=Fz.dtype)[:, :, None] * normals[:, None, :]).reshape(n, 3 * n)
    if mu > 0:
        Linv = torch.linalg.inv(Lb + mu * torch.eye(3 * n, dtype=Fz.dtype))
        S_pinv = torch.linalg.inv(C @ Linv @ C.T)
    else:
        Linv = torch.linalg.pinv(Lb, hermitian=True)
        S_pinv = torch.linalg.pinv(C @ Linv @ C.T, hermitian=True)
    G = Linv @ C.T @ S_pinv @ Fz  # (3n, d)
    E = Fz.T @ S_pinv @ Fz
    return G.reshape(n, 3, d), E


# ----------------------------------------------------------------------------- one latent

def decoder_as_numpy(decoder, z: torch.Tensor):
    """f(., z) as a numpy callable (P, 3) float32 -> (P,), for marching cubes (no grad)."""
    p0 = next(decoder.parameters())

    def f(pts):
        with torch.no_grad():
            x = torch.as_tensor(pts, dtype=p0.dtype, device=p0.device)
            zz = z.detach().reshape(1, -1).to(p0.dtype).expand(len(x), -1)
            return decoder(x, zz).cpu().numpy()

    return f


def induced_losses(decoder, z: torch.Tensor, grid: int = 32, faces: int = 2000,
                   alpha: float = ALPHA, mu: float = MU, arap_only: bool = False,
                   norm: str = "trace", n_dirs: int | None = None, eps_cyc: float = 1e-3,
                   geo: bool = True, cycle: bool = True,
                   generator: torch.Generator | None = None) -> dict | None:
    """r_geo and r_cyc of the synthetic shape f(x, z) = 0, z (d,).

    The surface is meshed (coarse-to-fine marching cubes on a ``grid``^3 grid, simplified to
    ``faces`` faces), L_bar is built on that mesh, and C, F come from autograd at its
    vertices. Returns {'r_geo': tensor, 'r_cyc': tensor, 'n': vertices}, or None when the
    latent has no surface (the caller logs it and goes on)."""
    from gencorres.models.meshing import extract_surface

    mesh = extract_surface(decoder_as_numpy(decoder, z), resolution=grid, target_faces=faces)
    if mesh is None or len(mesh[0]) < 8:
        return None
    g, F = mesh
    system = InducedSystem(deformation_hessian(g, F, alpha, arap_only), mu)
    p0 = next(decoder.parameters())
    gt = torch.as_tensor(g, dtype=p0.dtype, device=p0.device)
    nrm, Fz = implicit_jacobians(decoder, gt, z)
    d = Fz.shape[1]
    V = latent_directions(d, n_dirs or None, generator, dtype=Fz.dtype).to(Fz.device)
    out: dict = {"n": len(g)}
    if geo:
        out["r_geo"] = r_geo(nrm, Fz, system, norm, V if norm == "trace" else None)
    if cycle:
        i = int(torch.randint(0, d, (1,), generator=generator))
        e_i = torch.zeros_like(z)
        e_i.reshape(-1)[i] = 1.0
        nrm1, Fz1 = implicit_jacobians(decoder, gt, z + eps_cyc * e_i)
        out["r_cyc"] = r_cyc(nrm, Fz, nrm1, Fz1, system, eps_cyc, V)
    return out


class Capped:
    """The weight of each regularizer evaluation in the loss, so that a rare outlying one
    pulls no harder than one at ``cap`` x the median of the last ``window`` values of its
    term (0 = off: every weight is 1). r_geo is heavy-tailed: latents between codes whose
    surface is thin or torn give 10-100x the median (measured in docs/benchmarks.md, "Stage
    I on clouds"), and each of those steps is then the regularizer's alone (``clip_grad``
    bounds the step, not its direction). The term's gradient is scaled by
    min(1, tau / r), tau = cap x median: for r > tau it is the gradient of tau (1 + log(r /
    tau)), a robust loss, while the logged value stays r. A step's weights come from the
    values before it and its values join after it (``add``), in latent order, so N
    processes weigh as one does. ``history`` (from ``state``) resumes a checkpoint."""

    def __init__(self, cap: float, window: int = 32, history: dict | None = None):
        self.cap, self.window = float(cap), max(int(window), 1)
        self.history = {k: list(v) for k, v in (history or {}).items()}

    def weight(self, key: str, value: float) -> float:
        """The weight of this evaluation of term ``key``: 1.0 unless it is above the cap
        (too few earlier values, or a cap of 0: 1.0)."""
        past = self.history.get(key, [])
        if self.cap <= 0 or len(past) < min(8, self.window) or not np.isfinite(value):
            return 1.0
        tau = self.cap * float(np.median(past))
        return tau / value if value > tau > 0 else 1.0

    def add(self, key: str, values) -> None:
        """A step's values of term ``key`` (finite ones) join its window."""
        past = self.history.setdefault(key, [])
        past.extend(float(v) for v in values if np.isfinite(v))
        del past[:-self.window]

    def state(self) -> dict:
        return {k: list(v) for k, v in self.history.items()}
