"""The induced-correspondence regularizers: null spaces, fast = dense formula, gradients."""

import numpy as np
import pytest
import torch
from conftest import sphere

from gencorres.models.regularizers import (
    Capped,
    InducedSystem,
    acap_hessian,
    arap_hessian,
    deformation_hessian,
    dense_reference,
    implicit_jacobians,
    induced,
    latent_directions,
    r_cyc,
    r_geo,
)


def bumpy_sphere(resolution=8):
    V, F = sphere(resolution=resolution)
    rng = np.random.default_rng(0)
    return V * (1 + 0.1 * rng.random((len(V), 1))), F


def test_null_spaces_rigid_and_similarity():
    g, F = bumpy_sphere()
    rng = np.random.default_rng(1)
    c, t, s = rng.normal(size=3), rng.normal(size=3), 0.7
    rigid = np.cross(c, g) + t  # infinitesimal rotation + translation, (n, 3)
    similar = s * g + rigid
    La, Lc = arap_hessian(g, F), acap_hessian(g, F)
    for L in (La, Lc):
        assert abs(rigid.ravel() @ (L @ rigid.ravel())) < 1e-9
        assert np.abs(L @ rigid.ravel()).max() < 1e-9
    assert np.abs(Lc @ similar.ravel()).max() < 1e-9
    assert similar.ravel() @ (La @ similar.ravel()) > 1e-2  # a scaling is not rigid
    bend = rng.normal(size=g.shape)
    assert bend.ravel() @ (Lc @ bend.ravel()) > 1e-2
    assert abs((La - La.T)).max() < 1e-12 and abs((Lc - Lc.T)).max() < 1e-12


def _setup(d=6, resolution=8, seed=0):
    g, F = bumpy_sphere(resolution)
    rng = np.random.default_rng(seed)
    normals = torch.tensor(g / np.linalg.norm(g, axis=1, keepdims=True)
                           + 0.1 * rng.normal(size=g.shape))
    Fz = torch.tensor(rng.normal(size=(len(g), d)))
    L_bar = deformation_hessian(g, F)
    return normals, Fz, L_bar


@pytest.mark.parametrize("mu", [1e-4, 1e-2])
def test_fast_displacement_and_r_geo_equal_dense_formula(mu):
    normals, Fz, L_bar = _setup()
    system = InducedSystem(L_bar, mu)
    Y, G = induced(normals, Fz, system)
    G_ref, E_ref = dense_reference(normals, Fz, L_bar, mu)
    rel = lambda a, b: float((a - b).abs().max() / b.abs().max())  # noqa: E731
    assert rel(G, G_ref) < 1e-6
    assert rel(Fz.T @ Y, E_ref) < 1e-6
    assert rel(r_geo(normals, Fz, system), torch.trace(E_ref)) < 1e-6
    nuc_ref = torch.linalg.eigvalsh(E_ref).clamp_min(0).sqrt().sum()
    assert rel(r_geo(normals, Fz, system, norm="nuclear"), nuc_ref) < 1e-6
    # the displacement satisfies the implicit constraint C d = -eps F v
    v = torch.randn(Fz.shape[1], dtype=torch.float64)
    eps = 1e-3
    d = -eps * (G @ v)  # (n, 3)
    assert torch.allclose((normals * d).sum(1), -eps * (Fz @ v), atol=1e-12)


def test_small_mu_limit_of_the_quadratic_program():
    """Eq:Quad:Programming is a limit mu -> 0: it converges, and it is never above the
    closed form with pseudo-inverses (which forbids the free rigid part of d)."""
    normals, Fz, L_bar = _setup()
    _, E6 = dense_reference(normals, Fz, L_bar, mu=1e-6)
    _, E7 = dense_reference(normals, Fz, L_bar, mu=1e-7)
    _, E_pinv = dense_reference(normals, Fz, L_bar, mu=0.0)
    assert float((E6 - E7).abs().max() / E7.abs().max()) < 1e-4
    assert torch.trace(E7) <= torch.trace(E_pinv) * (1 + 1e-9)


def test_a_latent_that_translates_the_shape_costs_nothing():
    """f(x - eps t): df/dz = -normal . t, the induced motion is the translation t."""
    normals, _, L_bar = _setup()
    t = torch.tensor([0.3, -0.5, 0.2], dtype=torch.float64)
    Fz = -(normals @ t)[:, None]  # (n, 1)
    system = InducedSystem(L_bar, mu=1e-8)
    Y, G = induced(normals, Fz, system)
    assert torch.allclose(G[:, :, 0], -t.expand_as(G[:, :, 0]), atol=1e-5)  # d = -eps G v
    assert float(r_geo(normals, Fz, system)) < 1e-5
    _, E_pinv = dense_reference(normals, Fz, L_bar, mu=0.0)
    assert float(E_pinv) > 1.0  # the pseudo-inverse formula would penalize a translation


def test_hutchinson_estimate_is_unbiased():
    normals, Fz, L_bar = _setup(d=8)
    system = InducedSystem(L_bar)
    exact = float(r_geo(normals, Fz, system))
    gen = torch.Generator().manual_seed(0)
    est = [float(r_geo(normals, Fz, system, V=latent_directions(8, 4, gen)))
           for _ in range(200)]
    assert np.mean(est) == pytest.approx(exact, rel=0.1)


class TinyDecoder(torch.nn.Module):
    def __init__(self, d=3):
        super().__init__()
        torch.manual_seed(0)
        self.net = torch.nn.Sequential(torch.nn.Linear(3 + d, 16), torch.nn.Softplus(beta=10),
                                       torch.nn.Linear(16, 1)).double()

    def forward(self, x, z):
        return self.net(torch.cat([x, z], dim=-1)).squeeze(-1) + x.norm(dim=-1) - 1.0


@pytest.mark.parametrize("which", ["trace", "nuclear", "cycle"])
def test_gradient_matches_finite_differences(which):
    g, F = bumpy_sphere(6)
    system = InducedSystem(deformation_hessian(g, F))
    dec = TinyDecoder()
    gt = torch.tensor(g)
    z = torch.tensor([0.3, -0.2, 0.5], dtype=torch.float64)

    def loss():
        nrm, Fz = implicit_jacobians(dec, gt, z)
        if which == "cycle":
            nrm1, Fz1 = implicit_jacobians(dec, gt, z + 1e-3 * torch.tensor([1.0, 0, 0]).double())
            return r_cyc(nrm, Fz, nrm1, Fz1, system, 1e-3)
        return r_geo(nrm, Fz, system, norm=which)

    params = list(dec.parameters())
    dec.zero_grad()
    loss().backward()
    grad = torch.cat([(torch.zeros_like(p) if p.grad is None else p.grad).reshape(-1)
                      for p in params])  # f's output bias does not reach df/dx, df/dz
    rng = torch.Generator().manual_seed(1)
    direction = torch.randn(grad.shape, generator=rng, dtype=torch.float64)
    h = 1e-6

    def shifted(steps):
        with torch.no_grad():
            k = 0
            for p in params:
                p.add_(steps * h * direction[k:k + p.numel()].reshape(p.shape))
                k += p.numel()
        return float(loss().detach())

    up = shifted(+1)
    down = shifted(-2)  # from +h to -h
    shifted(+1)  # back to the start
    fd = (up - down) / (2 * h)
    analytic = float(grad @ direction)
    assert analytic == pytest.approx(fd, rel=1e-4, abs=1e-8)


def test_an_outlying_regularizer_value_pulls_only_as_hard_as_the_cap():
    c = Capped(cap=3.0, window=32)
    assert c.weight("r_geo", 1e6) == 1.0  # no history yet: nothing to call an outlier
    c.add("r_geo", [10.0, 8.0, 12.0, 9.0, 11.0, 10.0, 10.0, 10.0])  # median 10
    assert c.weight("r_geo", 25.0) == 1.0  # under 3 x the median
    assert c.weight("r_geo", 300.0) == pytest.approx(30.0 / 300.0)
    assert c.weight("r_cyc", 300.0) == 1.0  # each term has its own window
    # the scaled term's gradient is the robust loss tau (1 + log(r / tau)) one's
    r = torch.tensor(300.0, requires_grad=True)
    (c.weight("r_geo", 300.0) * r).backward()
    assert float(r.grad) == pytest.approx(30.0 / 300.0)
    # the window keeps the last values only, and a run of large values becomes the norm
    c.add("r_geo", [float("nan")] + [400.0] * 32)
    assert c.history["r_geo"] == [400.0] * 32 and c.weight("r_geo", 1000.0) == 1.0
    # off, and resumed from its state
    assert Capped(0.0, 32, c.state()).weight("r_geo", 1e9) == 1.0
    assert Capped(3.0, 32, c.state()).weight("r_geo", 2400.0) == pytest.approx(0.5)
