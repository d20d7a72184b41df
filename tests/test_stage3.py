"""The mesh generator's pieces: barycentric lookups, the hierarchy, Chebyshev filters, the PCA
start, the Chamfer term and r_d's known answers."""

import numpy as np
import pytest
import torch
from conftest import grid, sphere

from gencorres.geometry.mesh import (
    barycentric_matrix,
    closest_barycentric,
    unique_edges,
    vertex_normals,
)
from gencorres.geometry.nearest import Nearest
from gencorres.models.mesh_generator import (
    ChebConv,
    MeshGenerator,
    anchor_term,
    build_hierarchy,
    chamfer,
    codes_init,
    hierarchy_arrays,
    load_hierarchy,
    pca_init,
    r_d,
    scaled_laplacian,
    to_torch_sparse,
)
from gencorres.models.regularizers import acap_hessian


def test_closest_barycentric_reproduces_points_on_the_mesh():
    V, F = sphere(resolution=12)
    rng = np.random.default_rng(0)
    f = rng.integers(0, len(F), 200)
    w = rng.dirichlet(np.ones(3), 200)
    Q = np.einsum("nc,ncd->nd", w, V[F[f]])
    face, W = closest_barycentric(V, F, Q)
    assert np.allclose(np.einsum("nc,ncd->nd", W, V[F[face]]), Q, atol=1e-5)
    M = barycentric_matrix(V, F, Q)
    assert np.allclose(M.sum(axis=1), 1.0) and np.allclose(M @ V, Q, atol=1e-5)


def test_hierarchy_levels_operators_and_round_trip(tmp_path):
    V, F = sphere(resolution=40)
    h = build_hierarchy(V, F, levels=3)
    n = [len(v) for v in h["V"]]
    assert n[0] == len(V) and all(a > b for a, b in zip(n[:-1], n[1:], strict=True))
    for k, (U, D) in enumerate(zip(h["up"], h["down"], strict=True)):
        assert U.shape == (n[k], n[k + 1]) and D.shape == (n[k + 1], n[k])
        assert np.allclose(U.sum(axis=1), 1.0) and U.min() >= 0
        # a coarse mesh's interpolation of its own vertices lands near the fine vertices
        E = unique_edges(h["F"][k + 1])
        edge = np.linalg.norm(h["V"][k + 1][E[:, 0]] - h["V"][k + 1][E[:, 1]], axis=1).mean()
        assert np.abs(U @ h["V"][k + 1] - h["V"][k]).max() < edge
        assert h["F"][k + 1].max() < n[k + 1]  # no dangling vertices
    np.savez(tmp_path / "h.npz", **hierarchy_arrays(h))
    back = load_hierarchy(tmp_path / "h.npz")
    assert all(np.array_equal(a, b) for a, b in zip(back["V"], h["V"], strict=True))
    assert all((a != b).nnz == 0 for a, b in zip(back["up"], h["up"], strict=True))


def test_chebyshev_conv_is_the_matrix_polynomial():
    V, F = grid(6)
    Lt = scaled_laplacian(len(V), F).toarray()
    assert np.linalg.eigvalsh(Lt).min() >= -1 - 1e-9  # spectrum in [-1, 1]
    conv = ChebConv(2, 3, K=4)
    x = torch.randn(2, len(V), 2)
    y = conv(x, to_torch_sparse(scaled_laplacian(len(V), F)))
    T = [np.eye(len(V)), Lt]
    for _ in range(2, 4):
        T.append(2 * Lt @ T[-1] - T[-2])
    W = conv.weight.detach().numpy()
    ref = sum(np.einsum("ij,bjc,cd->bid", T[k], x.numpy(), W[k]) for k in range(4))
    ref = ref + conv.bias.detach().numpy()
    assert np.allclose(y.detach().numpy(), ref, atol=1e-5)


def test_pca_start_reproduces_the_targets():
    V, F = sphere(resolution=16)
    rng = np.random.default_rng(1)
    X = np.stack([V * rng.uniform(0.8, 1.2, 3) + rng.normal(0, 0.01, V.shape)
                  for _ in range(5)])
    Z, mean, basis = pca_init(X, d=6)
    assert Z.shape == (5, 6) and np.allclose(Z[:, 4:], 0)
    assert np.allclose(mean + np.einsum("sd,dnc->snc", Z, basis), X, atol=1e-5)
    h = build_hierarchy(V, F, levels=2)
    gen = MeshGenerator(h, 6, (8, 4), mean, basis)
    with torch.no_grad():
        Y = gen(torch.as_tensor(Z)).numpy()
    assert np.abs(Y - X).max() < 0.02  # the convolution head starts near zero


def test_the_start_from_given_codes_reproduces_the_targets_at_those_codes():
    """models/mesh_generator.codes_init (stage III's codes tied to stage I's encoder): the
    linear part alone maps each given code, centred and scaled, to its target."""
    V, _ = sphere(resolution=16)
    rng = np.random.default_rng(2)
    X = np.stack([V * rng.uniform(0.8, 1.2, 3) for _ in range(5)])  # (5, n, 3)
    M = rng.normal(3.0, 0.1, size=(5, 8))  # codes off the origin and small, as mu are
    Z, mean, basis = codes_init(X, M)
    assert Z.shape == (5, 8) and np.allclose(Z.mean(0), 0, atol=1e-6)
    assert np.isclose((Z ** 2).mean(), 1.0, atol=1e-5)
    Zc = M - M.mean(0)
    assert np.allclose(Z, Zc / np.sqrt((Zc ** 2).mean()), atol=1e-5)  # the codes, not others
    assert np.allclose(mean + np.einsum("sd,dnc->snc", Z, basis), X, atol=1e-4)


def test_chamfer_is_zero_on_identical_sets_and_carries_gradients():
    V, _ = sphere(resolution=10)
    P = torch.as_tensor(V, dtype=torch.float32)
    near = Nearest(V)
    assert float(chamfer(P.clone(), P, near)) == pytest.approx(0.0, abs=1e-12)
    Y = (P * 1.1).requires_grad_(True)
    loss = chamfer(Y, P, near)
    loss.backward()
    assert float(loss.detach()) > 0 and Y.grad.abs().sum() > 0


def test_the_tangent_anchor_lets_a_vertex_move_along_its_normal_and_not_across():
    V, F = sphere(resolution=10)
    N = vertex_normals(V, F)  # (n, 3) unit
    X, Nt = torch.as_tensor(V[None]), torch.as_tensor(N[None])
    grown = X + 0.2 * Nt  # along the normals only
    assert float(anchor_term(grown, X, Nt)) == pytest.approx(0.0, abs=1e-10)
    assert float(anchor_term(grown, X)) == pytest.approx(0.04, rel=1e-6)
    # a rotation about z slides every vertex in its tangent plane: both anchors see it all
    c, s = np.cos(0.1), np.sin(0.1)
    turned = X @ torch.as_tensor([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    full = float(anchor_term(turned, X))
    assert full > 1e-3
    assert float(anchor_term(turned, X, Nt)) == pytest.approx(full, rel=0.02)


def _linear_generator(V0, directions):
    """m(z) = V0 + sum_k z_k D_k: the Jacobian's columns are the fields D_k."""
    V0t = torch.as_tensor(V0, dtype=torch.float32)
    D = torch.as_tensor(np.stack(directions), dtype=torch.float32)  # (d, n, 3)
    return lambda z: V0t + torch.einsum("bd,dnc->bnc", z, D)


def test_r_d_vanishes_on_similarities_and_not_on_stretches():
    V, F = sphere(resolution=12)
    omega = np.array([0.3, -0.5, 0.8])
    sim = [np.cross(omega, V), V, np.tile([1.0, 2.0, 0.0], (len(V), 1))]  # rotate, scale, move
    L = [acap_hessian(V, F)]
    z = torch.zeros(1, 3)
    Y = torch.as_tensor(V, dtype=torch.float32)[None]
    g = torch.Generator().manual_seed(0)
    e_sim = float(r_d(_linear_generator(V, sim), z, Y, L, n_dirs=4, generator_rng=g))
    stretch = [V * np.array([1.0, 0.0, 0.0])] * 3
    e_str = float(r_d(_linear_generator(V, stretch), z, Y, L, n_dirs=4, generator_rng=g))
    assert e_sim < 1e-4 * e_str and e_str > 0


def test_quadratic_form_gradient_matches_finite_differences():
    import scipy.sparse as sp

    from gencorres.models.mesh_generator import quadratic_form

    A = sp.random(30, 30, 0.2, random_state=0)
    L = (A + A.T).tocsr()
    X = torch.randn(30, 2, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda X: quadratic_form(X, L), (X,))
    assert np.allclose(quadratic_form(X, L).detach().numpy(),
                       np.einsum("ik,ij,jk->k", X.detach().numpy(), L.toarray(),
                                 X.detach().numpy()))


def test_a_checkpoint_of_another_round_is_left_unread(tmp_path):
    """``training.load_checkpoint(..., expect={"round": r})``: a checkpoint written for
    another round restores nothing (the stage's generators and torch's global one stay as
    a fresh start made them) and gives None; its own round's restores all three."""
    from gencorres.training import load_checkpoint, save_checkpoint

    path = tmp_path / "checkpoint.pt"
    rng, gen = np.random.default_rng(1), torch.Generator().manual_seed(1)
    torch.manual_seed(1)
    save_checkpoint(path, {"round": 1, "epoch": 3}, rng, gen)
    saved = (rng.random(), torch.rand(1, generator=gen).item(), torch.rand(1).item())

    def fresh():
        torch.manual_seed(7)
        return np.random.default_rng(7), torch.Generator().manual_seed(7)

    rng3, gen3 = fresh()
    untouched = (rng3.random(), torch.rand(1, generator=gen3).item(), torch.rand(1).item())
    rng2, gen2 = fresh()
    assert load_checkpoint(path, "cpu", rng2, gen2, expect={"round": 2}) is None
    assert (rng2.random(), torch.rand(1, generator=gen2).item(), torch.rand(1).item()) \
        == untouched
    rng2, gen2 = fresh()
    state = load_checkpoint(path, "cpu", rng2, gen2, expect={"round": 1})
    assert state["epoch"] == 3
    assert (rng2.random(), torch.rand(1, generator=gen2).item(), torch.rand(1).item()) \
        == saved
