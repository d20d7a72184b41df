"""Nearest-neighbour search and Chamfer (geometry/nearest.py): every backend against brute
force, and known answers."""

import numpy as np
import pytest

from gencorres.geometry.nearest import Nearest, chamfer, chamfer_pairs, nearest


@pytest.mark.parametrize("d", [3, 8, 40])  # Open3D, k-d tree, blocked products
def test_nearest_and_knn_match_brute_force(d):
    rng = np.random.default_rng(d)
    Q, R = rng.standard_normal((300, d)), rng.standard_normal((500, d))
    D = np.sqrt(((Q[:, None] - R[None]) ** 2).sum(-1))  # (300, 500)
    truth = np.argsort(D, axis=1)[:, :5]
    assert (nearest(Q, R) == truth[:, 0]).mean() > 0.99  # float32 ties aside
    idx, dist = Nearest(R).knn(Q, 5)
    assert idx.shape == dist.shape == (300, 5)
    assert (idx == truth).mean() > 0.99
    np.testing.assert_allclose(dist, np.take_along_axis(D, idx, 1), rtol=1e-6, atol=1e-9)
    assert (np.diff(dist, axis=1) >= -1e-9).all()  # nearest first
    blocked = Nearest(R, chunk=64).knn(Q, 5)  # queries in several blocks: the same answer
    assert np.array_equal(blocked[0], idx) and np.array_equal(blocked[1], dist)


def test_chamfer_known_answers():
    rng = np.random.default_rng(0)
    A = rng.standard_normal((200, 3))
    assert chamfer(A, A) == pytest.approx(0.0, abs=1e-12)
    assert chamfer(A, A[::-1].copy()) == pytest.approx(0.0, abs=1e-12)
    # a single far point: every A point's nearest is it, and it is 5 from the nearest A
    far = np.array([[0.0, 0.0, 100.0]])
    iA, iB = chamfer_pairs(A, far)
    assert (iA == 0).all() and iB[0] == np.argmin(np.linalg.norm(A - far, axis=1))
    expect = 0.5 * (np.linalg.norm(A - far, axis=1).mean() + np.linalg.norm(A - far, axis=1).min())
    assert chamfer(A, far) == pytest.approx(expect, rel=1e-9)


def test_nearest_refuses_an_empty_set():
    with pytest.raises(ValueError, match="non-empty"):
        Nearest(np.zeros((0, 3)))


@pytest.mark.parametrize("d", [3, 64])
def test_knn_graph_and_medoid_match_the_dense_formulas(d):
    from gencorres.geometry.nearest import medoid
    from gencorres.registration.guided import knn_graph

    rng = np.random.default_rng(1)
    Z = rng.standard_normal((60, d))
    D = np.linalg.norm(Z[:, None] - Z[None], axis=2)  # (S, S): the dense reference
    assert medoid(Z, chunk=7) == int(D.sum(1).argmin())
    k = 5
    nbr = np.argsort(D, axis=1)[:, 1:k + 1]
    dense = np.zeros_like(D)
    dense[np.repeat(np.arange(60), k), nbr.ravel()] = D[np.repeat(np.arange(60), k),
                                                         nbr.ravel()]
    dense = np.maximum(dense, dense.T)
    np.testing.assert_allclose(knn_graph(Z, k).toarray(), dense, rtol=1e-9, atol=1e-12)
