"""Stage I network: a SALD-style VAE (Atzmon & Lipman 2021), as GenCorres uses it.

Encoder h(P) -> (mu, log sigma^2): a PointNet with max-pooled context (as in SALD/IGR).
Decoder f(x, z) -> R: an MLP with one skip connection, Softplus activations and the
geometric initialization of SAL, so that f starts near the signed distance of a sphere
(and does not depend on z at first). Loss: the sign-agnostic SALD loss on unsigned distances
and their gradients, plus SALD's latent regularizer.
"""

from __future__ import annotations

import math

import torch
from torch import nn


class PointNetEncoder(nn.Module):
    """(B, P, 3) points -> mu (B, d), logvar (B, d)."""

    def __init__(self, latent: int, width: int = 128):
        super().__init__()
        self.fc_in = nn.Linear(3, 2 * width)
        self.blocks = nn.ModuleList([nn.Linear(2 * width, width) for _ in range(3)])
        self.fc_mu = nn.Linear(2 * width, latent)
        self.fc_logvar = nn.Linear(2 * width, latent)
        self.act = nn.ReLU()
        # mu keeps its default init, so shapes are told apart from the first step; a small
        # initial sigma keeps the sampling noise from drowning that difference (collapse).
        nn.init.zeros_(self.fc_logvar.weight)
        nn.init.constant_(self.fc_logvar.bias, -6.0)

    def forward(self, P: torch.Tensor):
        h = self.fc_in(P)  # (B, P, 2w)
        for block in self.blocks:
            h = self.act(block(self.act(h)))  # (B, P, w)
            pooled = h.max(dim=1, keepdim=True).values.expand_as(h)  # (B, P, w)
            h = torch.cat([h, pooled], dim=-1)  # (B, P, 2w)
        g = self.act(h.max(dim=1).values)  # (B, 2w)
        return self.fc_mu(g), self.fc_logvar(g)


class ImplicitDecoder(nn.Module):
    """f(x, z): x (..., 3), z (..., d) -> (...,). ``layers`` hidden layers of ``width``, the
    input concatenated again at the middle layer (scaled by 1/sqrt 2)."""

    def __init__(self, latent: int, width: int = 256, layers: int = 8, radius: float = 0.6,
                 beta: float = 100.0):
        super().__init__()
        self.latent = latent
        self.skip = layers // 2
        dims = [3 + latent] + [width] * layers + [1]
        self.lins = nn.ModuleList()
        for k in range(len(dims) - 1):
            out_dim = dims[k + 1] - (3 + latent if k + 1 == self.skip else 0)
            lin = nn.Linear(dims[k], out_dim)
            self._geometric_init(lin, k, len(dims) - 2, latent, radius, k == self.skip)
            self.lins.append(lin)
        self.act = nn.Softplus(beta=beta)

    @staticmethod
    def _geometric_init(lin: nn.Linear, k: int, last: int, latent: int, radius: float,
                        skip: bool):
        """SAL's initialization: f(x, z) ~ |x| - radius for every z."""
        out_dim, in_dim = lin.weight.shape
        if k == last:
            nn.init.normal_(lin.weight, mean=math.sqrt(math.pi) / math.sqrt(in_dim), std=1e-5)
            nn.init.constant_(lin.bias, -radius)
        else:
            nn.init.normal_(lin.weight, 0.0, math.sqrt(2.0) / math.sqrt(out_dim))
            nn.init.zeros_(lin.bias)
            if k == 0 or skip:  # the latent enters with zero weight (input order: x, z)
                nn.init.zeros_(lin.weight[:, in_dim - latent:])

    def forward(self, x: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        inp = torch.cat([x, z], dim=-1)  # (..., 3 + d)
        h = inp
        for k, lin in enumerate(self.lins):
            if k == self.skip:
                h = torch.cat([h, inp], dim=-1) / math.sqrt(2.0)
            h = lin(h)
            if k < len(self.lins) - 1:
                h = self.act(h)
        return h.squeeze(-1)


class ImplicitVAE(nn.Module):
    def __init__(self, latent: int = 64, width: int = 256, layers: int = 8,
                 encoder_width: int = 128):
        super().__init__()
        self.latent = latent
        self.encoder = PointNetEncoder(latent, encoder_width)
        self.decoder = ImplicitDecoder(latent, width, layers)

    def encode(self, P: torch.Tensor, sample: bool = True, noise: torch.Tensor | None = None):
        """P (B, P, 3) -> z (B, d), mu (B, d), logvar (B, d). ``noise`` (B, d): the standard
        normal draw of the reparametrization (default: drawn here)."""
        mu, logvar = self.encoder(P)
        if not sample:
            return mu, mu, logvar
        eps = torch.randn_like(mu) if noise is None else noise
        return mu + eps * torch.exp(0.5 * logvar), mu, logvar


def sald_loss(decoder: ImplicitDecoder, z: torch.Tensor, query: torch.Tensor,
              dist: torch.Tensor, grad: torch.Tensor, grad_weight: float = 0.1):
    """The SALD loss of a batch: z (B, d), query (B, Q, 3), dist (B, Q) unsigned distances,
    grad (B, Q, 3) their unit gradients (normals on the surface, where dist = 0).

    | |f(x)| - h(x) |  +  grad_weight * min(|grad f - grad h|, |grad f + grad h|)."""
    x = query.detach().requires_grad_(True)
    zq = z[:, None, :].expand(-1, x.shape[1], -1)  # (B, Q, d)
    f = decoder(x, zq)  # (B, Q)
    (df,) = torch.autograd.grad(f.sum(), x, create_graph=True)  # (B, Q, 3)
    value = (f.abs() - dist).abs().mean()
    g = torch.minimum((df - grad).norm(dim=-1), (df + grad).norm(dim=-1)).mean()
    return value + grad_weight * g, value.detach(), g.detach()


def latent_regularizer(mu: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    """SALD's VAE term: |mu|_1 + |log sigma^2 + 1|_1, averaged over the batch."""
    return (mu.abs().sum(dim=-1) + (logvar + 1.0).abs().sum(dim=-1)).mean()
