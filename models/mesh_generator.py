"""The mesh generator of stage III (paper section 6, appendix B.2; ARAPReg's architecture).

m(z) = V_0 + z B + D(z): a latent code z (d,) becomes vertex positions (n_0, 3) in the
template's topology. D is ARAPReg's decoder: a linear layer onto the coarsest level of a
mesh hierarchy, then four blocks of [up-sampling, Chebyshev graph convolution (K = 6), ELU],
and a last Chebyshev convolution to 3 channels. V_0 (the mean of the stage II fits) and the
linear path B (d, n_0, 3) start as the PCA of the stage II fits, whose whitened scores are
the initial codes; so the generator starts at the rank-d PCA of its regression targets and
the convolutions learn the non-linear rest. (A departure from the paper, which regresses a
network from scratch: on 2 CPU cores that costs thousands of steps to reach the accuracy
the PCA start has at step 0; both B and D are trained in every phase.)

    hierarchy    level 0 is the template, level k+1 a quadric decimation of level k to
                 1/4 of its vertices (fast-simplification)
    up U_k       (n_k, n_{k+1}): each level-k vertex interpolates the level-(k+1) vertices
                 of its closest point on the coarser mesh (barycentric, Open3D)
    down D_k     (n_{k+1}, n_k): the same, the other way (kept for encoders and tools)
    Chebyshev    y = sum_{k<K} T_k(L~) x W_k + b with L~ = -D^-1/2 A D^-1/2 (the normalized
                 Laplacian scaled by lambda_max = 2) and T_0 = x, T_1 = L~ x,
                 T_k = 2 L~ T_{k-1} - T_{k-2}

Everything is torch sparse matrices: no torch_geometric, no pytorch3d.

r_d (``Eq:Explicit:Regu``): E_z E_v v^T J(z)^T L_acap(m(z)) J(z) v with J = dm/dz (3 n_0, d),
estimated with a few random unit directions v and J v by a forward finite difference (the
generator is cheap, so two forward passes beat forward-mode AD through sparse products).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import torch
from torch import nn

from gencorres.geometry.mesh import adjacency, barycentric_matrix

LEVELS = 4  # coarser levels below the template (the paper: 4)
CHEB_K = 6  # Chebyshev polynomials (the paper: 6)


# ----------------------------------------------------------------------------- hierarchy

def build_hierarchy(V: np.ndarray, F: np.ndarray, levels: int = LEVELS, factor: int = 4) -> dict:
    """The template (V (n0,3), F) and ``levels`` decimations of it, each with ~1/factor of
    the vertices of the one above, plus the operators between consecutive levels.

    Returns {"V": [V_0..V_L], "F": [F_0..F_L], "up": [U_0..U_{L-1}], "down": [...]} with
    U_k (n_k, n_{k+1}) and D_k (n_{k+1}, n_k) scipy CSR matrices."""
    from gencorres.models.meshing import simplify

    Vs, Fs = [np.asarray(V, np.float64)], [np.asarray(F, np.int64)]
    for _ in range(levels):
        target = max(8, len(Fs[-1]) // factor)
        Vc, Fc = simplify(Vs[-1], Fs[-1], target)
        used = np.unique(Fc)  # fast-simplification can leave unreferenced points
        remap = np.full(len(Vc), -1)
        remap[used] = np.arange(len(used))
        Vs.append(Vc[used])
        Fs.append(remap[Fc])
    up = [barycentric_matrix(Vs[k + 1], Fs[k + 1], Vs[k]) for k in range(levels)]
    down = [barycentric_matrix(Vs[k], Fs[k], Vs[k + 1]) for k in range(levels)]
    return {"V": Vs, "F": Fs, "up": up, "down": down}


def hierarchy_arrays(h: dict) -> dict:
    """The hierarchy as named arrays (for np.savez; ``load_hierarchy`` reads them back)."""
    arrays = {"levels": np.array(len(h["up"]))}
    for k, (V, F) in enumerate(zip(h["V"], h["F"], strict=True)):
        arrays[f"V{k}"], arrays[f"F{k}"] = V, F
    for name in ("up", "down"):
        for k, M in enumerate(h[name]):
            M = M.tocoo()
            arrays[f"{name}{k}_ij"] = np.vstack([M.row, M.col])
            arrays[f"{name}{k}_w"] = M.data
            arrays[f"{name}{k}_shape"] = np.array(M.shape)
    return arrays


def load_hierarchy(path) -> dict:
    with np.load(path) as z:
        L = int(z["levels"])
        h = {"V": [z[f"V{k}"] for k in range(L + 1)], "F": [z[f"F{k}"] for k in range(L + 1)]}
        for name in ("up", "down"):
            h[name] = [sp.csr_matrix((z[f"{name}{k}_w"], tuple(z[f"{name}{k}_ij"])),
                                     shape=tuple(z[f"{name}{k}_shape"])) for k in range(L)]
    return h


def scaled_laplacian(n: int, F: np.ndarray) -> sp.csr_matrix:
    """L~ = -D^-1/2 A D^-1/2 (n, n): the normalized Laplacian I - D^-1/2 A D^-1/2 rescaled
    to [-1, 1] with lambda_max = 2, as Chebyshev filters want."""
    A = adjacency(n, F).astype(np.float64)
    d = np.asarray(A.sum(axis=1)).ravel()
    s = 1.0 / np.sqrt(np.maximum(d, 1.0))
    return (-(sp.diags(s) @ A @ sp.diags(s))).tocsr()


def to_torch_sparse(M: sp.spmatrix) -> torch.Tensor:
    M = M.tocoo()
    idx = torch.as_tensor(np.vstack([M.row, M.col]), dtype=torch.int64)
    return torch.sparse_coo_tensor(idx, torch.as_tensor(M.data, dtype=torch.float32),
                                   M.shape, check_invariants=False).coalesce()


def _spmm(M: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Sparse (p, n) times a batch (B, n, c) -> (B, p, c)."""
    B, n, c = x.shape
    y = torch.sparse.mm(M, x.transpose(0, 1).reshape(n, B * c))  # (p, B c)
    return y.reshape(-1, B, c).transpose(0, 1)


# ----------------------------------------------------------------------------- layers

class ChebConv(nn.Module):
    """Chebyshev graph convolution: (B, n, c_in) -> (B, n, c_out)."""

    def __init__(self, c_in: int, c_out: int, K: int = CHEB_K):
        super().__init__()
        self.K = K
        self.weight = nn.Parameter(torch.empty(K, c_in, c_out))
        self.bias = nn.Parameter(torch.zeros(c_out))
        nn.init.xavier_uniform_(self.weight.view(K * c_in, c_out))
        with torch.no_grad():
            self.weight /= np.sqrt(K)

    def forward(self, x: torch.Tensor, L: torch.Tensor) -> torch.Tensor:
        T0 = x
        out = T0 @ self.weight[0]
        if self.K > 1:
            T1 = _spmm(L, x)
            out = out + T1 @ self.weight[1]
            for k in range(2, self.K):
                T0, T1 = T1, 2.0 * _spmm(L, T1) - T0
                out = out + T1 @ self.weight[k]
        return out + self.bias


class MeshGenerator(nn.Module):
    """z (B, d) -> template-topology vertices (B, n_0, 3) in the normalized frame."""

    def __init__(self, hierarchy: dict, latent: int, channels=(64, 32, 32, 16),
                 mean: np.ndarray | None = None, basis: np.ndarray | None = None):
        super().__init__()
        Vs, Fs = hierarchy["V"], hierarchy["F"]
        L = len(hierarchy["up"])
        if len(channels) != L:
            raise ValueError(f"{len(channels)} channel widths for {L} levels")
        self.latent = latent
        self.n = [len(V) for V in Vs]
        V0 = Vs[0] if mean is None else mean
        self.register_buffer("V0", torch.as_tensor(V0, dtype=torch.float32))  # (n0, 3)
        # the linear (PCA) path: z @ basis, (d, n0, 3), trained with the rest
        self.basis = nn.Parameter(torch.zeros(latent, len(Vs[0]), 3) if basis is None else
                                  torch.as_tensor(basis, dtype=torch.float32))
        # the fixed sparse operators are buffers, so that .to(device / dtype) moves them;
        # not persistent: they are rebuilt from the hierarchy, not stored in checkpoints
        for k, (V, F) in enumerate(zip(Vs, Fs, strict=True)):
            self.register_buffer(f"lap{k}", to_torch_sparse(scaled_laplacian(len(V), F)),
                                 persistent=False)  # (n_k, n_k)
        for k, U in enumerate(hierarchy["up"]):
            self.register_buffer(f"up{k}", to_torch_sparse(U), persistent=False)  # (n_k, n_k+1)
        self.c0 = channels[0]
        self.fc = nn.Linear(latent, self.n[L] * channels[0])
        # block b: up from level L-b to L-b-1, conv channels[b] -> channels[b+1] (or last)
        outs = list(channels[1:]) + [channels[-1]]
        self.convs = nn.ModuleList(ChebConv(ci, co) for ci, co in zip(channels, outs, strict=True))
        self.head = ChebConv(outs[-1], 3)
        with torch.no_grad():  # start at the template: zero displacement
            self.head.weight.mul_(0.01)

    @property
    def lap(self) -> list[torch.Tensor]:
        """L~ of every level, level 0 (the template) first."""
        return [getattr(self, f"lap{k}") for k in range(len(self.n))]

    @property
    def up(self) -> list[torch.Tensor]:
        """U_k (n_k, n_{k+1}) for k = 0 .. L-1."""
        return [getattr(self, f"up{k}") for k in range(len(self.n) - 1)]

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        L = len(self.up)
        x = self.fc(z).view(len(z), self.n[L], self.c0)  # (B, n_L, c0)
        for b, conv in enumerate(self.convs):
            level = L - b - 1
            x = _spmm(self.up[level], x)  # (B, n_level, c)
            x = nn.functional.elu(conv(x, self.lap[level]))
        linear = torch.einsum("bd,dnc->bnc", z, self.basis)  # (B, n0, 3)
        return self.V0 + linear + self.head(x, self.lap[0])  # (B, n0, 3)


@torch.no_grad()
def generate_all(generator: MeshGenerator, Z: torch.Tensor, batch: int = 8) -> np.ndarray:
    """The meshes of every code Z (S, d), in batches, without gradients: (S, n0, 3) float64."""
    Y = torch.cat([generator(Z[b:b + batch]) for b in range(0, len(Z), batch)])
    return Y.cpu().numpy().astype(np.float64)


# ----------------------------------------------------------------------------- latents

def pca_init(X: np.ndarray, d: int):
    """The auto-decoder's start from the stage II results X (S, n, 3): codes Z (S, d) = the
    first d principal scores, whitened (unit variance each; components beyond the S - 1 the
    data has are zero), the mean shape (n, 3) and the basis (d, n, 3) with
    mean + Z @ basis = the rank-d PCA reconstruction of X (exact when d >= S - 1)."""
    S, n, _ = X.shape
    mean = X.mean(axis=0)
    A = (X - mean).reshape(S, -1)
    U, sig, Vt = np.linalg.svd(A, full_matrices=False)  # (S, S), (S,), (S, 3n)
    k = min(d, S - 1)
    Z = np.zeros((S, d), np.float32)
    basis = np.zeros((d, n, 3), np.float32)
    if k > 0:
        Z[:, :k] = U[:, :k] * np.sqrt(S)
        basis[:k] = ((sig[:k] / np.sqrt(S))[:, None] * Vt[:k]).reshape(k, n, 3)
    return Z, mean.astype(np.float32), basis


def codes_init(X: np.ndarray, M: np.ndarray):
    """The start from given codes M (S, d) of the stage II results X (S, n, 3) (the
    implicit generator's encoder codes mu_i = h^psi(S_i), so that the mesh generator's
    m(z_i) sits at the input's own latent, as in the paper's stage III): codes Z (S, d) =
    M centred and scaled to unit mean variance per coordinate, the mean shape (n, 3), and
    the least-norm basis (d, n, 3) with mean + Z @ basis = X (exact where the centred codes
    have rank S - 1, as S codes in d >= S dimensions generically do)."""
    S, n, _ = X.shape
    mean = X.mean(axis=0)
    Zc = M - M.mean(axis=0)
    Z = (Zc / max(float(np.sqrt((Zc ** 2).mean())), 1e-12)).astype(np.float64)  # (S, d)
    A = (X - mean).reshape(S, -1)  # (S, 3n)
    basis = np.linalg.lstsq(Z, A, rcond=None)[0]  # (d, 3n), least norm
    return (Z.astype(np.float32), mean.astype(np.float32),
            basis.reshape(-1, n, 3).astype(np.float32))


# ----------------------------------------------------------------------------- losses

def chamfer(Y: torch.Tensor, P: torch.Tensor, nearest_P, normals_Y=None) -> torch.Tensor:
    """Two-sided Chamfer distance (mean squared) between generated vertices Y (n, 3) and
    input points P (p, 3). ``nearest_P`` is a KNN index of P (geometry.nearest.Nearest):
    the neighbour search needs no gradient; the distances carry it."""
    from gencorres.geometry.nearest import chamfer_pairs

    # (n,) nearest input point of each vertex, (p,) nearest vertex of each point
    iy, ip = chamfer_pairs(Y.detach().cpu().numpy(), P.detach().cpu().numpy(), nearest_P)
    iy = torch.as_tensor(iy, device=Y.device)
    ip = torch.as_tensor(ip, device=Y.device)
    return ((Y - P[iy]) ** 2).sum(-1).mean() + ((P - Y[ip]) ** 2).sum(-1).mean()


def anchor_term(Y: torch.Tensor, X: torch.Tensor, N: torch.Tensor | None = None) -> torch.Tensor:
    """``[stage3] anchor``'s term: the mean squared distance of the generated vertices Y
    (b, n, 3) from the stage II fits X (b, n, 3) they were regressed onto; with the fits'
    unit vertex normals N (b, n, 3) (``anchor_tangent``) only the part of Y - X in each
    vertex's tangent plane, so that the Chamfer term may still move the surface along its
    normal onto the input while each vertex keeps the place on the body that the fit (the
    correspondence) gave it."""
    d = Y - X  # (b, n, 3)
    if N is not None:
        d = d - (d * N).sum(-1, keepdim=True) * N
    return (d ** 2).sum(-1).mean()


class _Quadratic(torch.autograd.Function):
    """Per column k of X (m, c): X_k^T L X_k for a fixed symmetric scipy matrix L (m, m);
    the gradient is 2 L X. scipy's CSR product is several times faster than torch's sparse
    COO product here, and L needs no gradient."""

    @staticmethod
    def forward(ctx, X, L):
        Xn = X.detach().cpu().double().numpy()
        LX = L @ Xn  # (m, c)
        ctx.save_for_backward(torch.as_tensor(LX, dtype=X.dtype, device=X.device))
        return torch.as_tensor((Xn * LX).sum(axis=0), dtype=X.dtype, device=X.device)

    @staticmethod
    def backward(ctx, g):
        (LX,) = ctx.saved_tensors
        return 2.0 * LX * g[None, :], None


def quadratic_form(X: torch.Tensor, L) -> torch.Tensor:
    """(m, c) tensor, scipy (m, m) symmetric -> (c,) values X_k^T L X_k, differentiable in X."""
    return _Quadratic.apply(X, L)


def r_d(generator: MeshGenerator, z: torch.Tensor, Y: torch.Tensor, L_acap: list,
        n_dirs: int = 2, h: float = 1e-2, norm: str = "trace",
        generator_rng: torch.Generator | None = None,
        directions: torch.Tensor | None = None) -> torch.Tensor:
    """r_d (``Eq:Explicit:Regu``) at latents z (B, d) whose meshes are Y (B, n, 3), with the
    ACAP Hessians L_acap (B scipy sparse (3n, 3n), of the meshes m(z), held fixed).
    ``directions`` (n_dirs, B, d): the random latent directions (default: drawn here from
    ``generator_rng``), normalized here.

    ``trace``: mean over v of v^T J^T L J v (E over the unit sphere of directions: Tr / d).
    ``nuclear``: the same with each direction's energy square-rooted (sum sqrt eig when the
    directions are the eigenvectors; a cheap surrogate otherwise)."""
    B, d = z.shape
    v = torch.randn(n_dirs, B, d, generator=generator_rng) if directions is None else directions
    v = v.to(device=z.device, dtype=z.dtype)
    v = v / v.norm(dim=-1, keepdim=True)  # (n_dirs, B, d)
    Yp = generator((z[None] + h * v).reshape(-1, d)).reshape(n_dirs, B, -1, 3)
    Jv = ((Yp - Y[None]) / h).reshape(n_dirs, B, -1)  # (n_dirs, B, 3n)
    total = z.new_zeros(())
    for b in range(B):
        e = quadratic_form(Jv[:, b].T, L_acap[b])  # (n_dirs,)
        total = total + (e.clamp_min(0).sqrt().mean() if norm == "nuclear" else e.mean())
    return total / B
