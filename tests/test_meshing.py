"""Marching cubes of analytic SDFs: accuracy, topology, coarse-to-fine savings, edge cases."""

import numpy as np
import pytest

from gencorres.geometry.mesh import components, unique_edges
from gencorres.models.meshing import extract_surface, refine_cells, sampled_volume, surface_cells


def ball(center=(0.0, 0.0, 0.0), radius=0.5):
    """The exact signed distance to a sphere: (P, 3) float32 -> (P,)"""
    c = np.asarray(center, dtype=np.float32)
    return lambda X: np.linalg.norm(X - c, axis=1) - radius


def euler(V, F):
    return len(V) - len(unique_edges(F)) + len(F)


def n_components(V, F):
    return len(np.unique(components(len(V), F)))


def edge_face_counts(F):
    """How many faces hold each undirected edge: 2 everywhere for a closed manifold."""
    E = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    return np.unique(E, axis=0, return_counts=True)[1]


def signed_volume(V, F):
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    return np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0


@pytest.fixture(scope="module")
def sphere64():
    stats = {}
    V, F = extract_surface(ball(), resolution=64, stats=stats)
    return V, F, stats


def test_sphere_is_accurate_and_closed(sphere64):
    V, F, _ = sphere64
    assert V.dtype == np.float64 and F.dtype == np.int64
    assert V.shape[1] == 3 and F.shape[1] == 3 and F.max() < len(V)
    r = np.linalg.norm(V, axis=1)
    assert abs(r.mean() - 0.5) < 0.005 * 0.5
    assert np.abs(r - 0.5).max() < 2.0 / 64  # within a cell of the sphere
    assert n_components(V, F) == 1
    assert euler(V, F) == 2
    assert (edge_face_counts(F) == 2).all()
    assert signed_volume(V, F) == pytest.approx(4 / 3 * np.pi * 0.5**3, rel=0.02)  # outwards


def test_coarse_to_fine_evaluates_few_points_and_loses_nothing(sphere64):
    V, F, stats = sphere64
    assert stats["dense"] == 65**3
    assert stats["evaluated"] == stats["coarse"] + stats["fine"]
    assert stats["evaluated"] < 0.3 * stats["dense"]
    dense = {}
    Vd, Fd = extract_surface(ball(), resolution=64, coarse=0, stats=dense)
    assert dense["evaluated"] == dense["dense"]
    assert len(Vd) == len(V) and len(Fd) == len(F)  # the same mesh as from the dense grid
    assert np.allclose(np.sort(Vd, axis=0), np.sort(V, axis=0), atol=1e-6)


def test_fill_values_have_the_right_sign():
    g = np.linspace(-1, 1, 33)
    X = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    truth = ball()(X).reshape((33,) * 3)
    values, evaluated = sampled_volume(ball(), 32, coarse=9)
    assert not evaluated.all()
    assert np.allclose(values[evaluated], truth[evaluated], atol=1e-6)
    assert (np.sign(values) == np.sign(truth)).all()


def test_refine_cells_on_grids_that_do_not_nest():
    coarse = np.zeros((3, 3, 3), dtype=bool)
    coarse[1, 1, 1] = True  # the middle third of the cube
    fine = refine_cells(coarse, 5)  # fine cells of 1/5: cells 1..3 overlap the middle third
    expect = np.zeros((5, 5, 5), dtype=bool)
    expect[1:4, 1:4, 1:4] = True
    assert (fine == expect).all()


def test_surface_cells_keep_crossings_and_drop_far_cells():
    values = np.full((3, 3, 3), 5.0, dtype=np.float32)
    values[0, 0, 0] = -1.0  # a sign change in cell (0, 0, 0) only
    cells = surface_cells(values, spacing=0.1)
    assert cells[0, 0, 0] and cells.sum() == 1


def test_uneven_coarse_grid_gives_the_sphere():
    V, F = extract_surface(ball(), resolution=40, coarse=7)  # 6 coarse cells, 40 fine
    assert abs(np.linalg.norm(V, axis=1).mean() - 0.5) < 0.005
    assert euler(V, F) == 2


def test_no_surface_returns_none():
    stats = {}
    assert extract_surface(lambda X: np.ones(len(X)), resolution=64, stats=stats) is None
    assert stats["fine"] == 0  # nothing near a surface: only the coarse grid was evaluated
    assert extract_surface(lambda X: np.full(len(X), 0.01), resolution=16) is None
    assert extract_surface(lambda X: -np.ones(len(X)), resolution=16) is None


def test_simplified_to_target_faces():
    V, F = extract_surface(ball(), resolution=64, target_faces=2000)
    assert len(F) <= 2000 and len(F) > 1500
    r = np.linalg.norm(V, axis=1)
    assert abs(r.mean() - 0.5) < 0.005 and np.abs(r - 0.5).max() < 0.02
    assert n_components(V, F) == 1 and euler(V, F) == 2
    assert np.unique(F).size == len(V)  # no unreferenced vertices


def test_keep_largest_of_two_spheres():
    big, small = ball((0.4, 0, 0), 0.4), ball((-0.65, 0, 0), 0.2)

    def two(X):
        return np.minimum(big(X), small(X))

    V, F = extract_surface(two, resolution=48)
    assert n_components(V, F) == 1
    assert np.abs(np.linalg.norm(V - [0.4, 0, 0], axis=1) - 0.4).max() < 2.0 / 48
    V2, F2 = extract_surface(two, resolution=48, keep_largest=False)
    assert n_components(V2, F2) == 2 and len(V2) > len(V)


def test_batches_do_not_change_the_result():
    calls = []

    def f(X):
        calls.append(len(X))
        assert X.dtype == np.float32 and X.ndim == 2 and X.shape[1] == 3
        return ball()(X)

    V, F = extract_surface(f, resolution=32, batch=1000)
    assert max(calls) <= 1000
    V1, F1 = extract_surface(ball(), resolution=32)
    assert np.array_equal(V, V1) and np.array_equal(F, F1)


def test_poisson_depth_follows_the_spacing_of_the_points():
    """Finer cells than the samples' spacing grow handles and holes on sparse, noisy points;
    the default depth is matched to the spacing, so a noisy sphere comes back closed."""
    from gencorres.geometry.mesh import handles_and_holes
    from gencorres.models.meshing import poisson, poisson_depth

    rng = np.random.default_rng(0)

    def on_sphere(n):
        P = rng.normal(size=(n, 3))
        return P / np.linalg.norm(P, axis=1, keepdims=True)

    sparse, dense = on_sphere(2000), on_sphere(50000)
    assert poisson_depth(sparse) < poisson_depth(dense) <= 10
    assert poisson_depth(sparse * 1000.0) == poisson_depth(sparse)  # units do not matter
    noisy = sparse + rng.normal(scale=0.01, size=sparse.shape)
    V, F = poisson(noisy, sparse)
    assert handles_and_holes(V, F) == (0, 0)
    assert np.abs(np.linalg.norm(V, axis=1) - 1).mean() < 0.03


def test_a_point_clouds_mesh_leaves_out_stray_points_and_is_reproducible():
    """models/meshing.cloud_mesh on a sphere's points with 2 % strays around it: one
    closed surface of the sphere's area (the strays would grow blobs), the same mesh to
    the last digit on a second call (the alignment's intrinsic maps are computed on it)."""
    from conftest import sphere

    from gencorres.geometry.mesh import surface_area
    from gencorres.models.meshing import cloud_mesh

    V, F = sphere(resolution=60)
    rng = np.random.default_rng(2)
    strays = rng.normal(size=(len(V) // 50, 3))
    strays = 1.3 * strays / np.linalg.norm(strays, axis=1, keepdims=True)
    P = np.vstack([V, strays])
    M1, M2 = cloud_mesh(P), cloud_mesh(P)
    assert abs(surface_area(*M1) / (4 * np.pi) - 1.0) < 0.05
    assert np.array_equal(M1[0], M2[0]) and np.array_equal(M1[1], M2[1])


def test_an_unevenly_sampled_cloud_keeps_its_sparse_parts_and_loses_its_strays():
    """geometry/points.inliers tests each point against its local spacing: on a sphere
    sampled 11x denser at one pole than at the other (a body's vertices are denser at the
    face and hands) every surface point stays (Open3D's statistical filter dropped 2 %,
    all at the sparse pole), strays beside the surface and strays far off in the box go,
    and the Poisson mesh has the sphere's area. (The normals are given: signing estimated
    ones from outside fails at such a sparse pole, where the offset sheet has holes: noted
    in docs/benchmarks.md.)"""
    from gencorres.geometry.mesh import surface_area
    from gencorres.geometry.points import inliers
    from gencorres.models.meshing import cloud_mesh

    rng = np.random.default_rng(0)
    X = rng.normal(size=(40000, 3))
    X /= np.linalg.norm(X, axis=1, keepdims=True)
    density = np.exp(1.2 * (X[:, 2] - 1.0))  # 1 at the north pole, e^-2.4 at the south
    P = X[rng.random(len(X)) < density][:4000]  # (4000, 3)
    near = rng.normal(size=(80, 3))
    near = 1.3 * near / np.linalg.norm(near, axis=1, keepdims=True)
    far = rng.uniform(-3.0, 3.0, size=(400, 3))
    far = far[np.linalg.norm(far, axis=1) > 1.6][:80]
    Q = np.vstack([P, near, far])
    keep = inliers(Q)
    assert (keep < len(P)).sum() == len(P)
    assert (keep >= len(P) + len(near)).sum() == 0
    assert (keep >= len(P)).sum() <= 0.2 * len(near)
    N = np.vstack([P, rng.normal(size=(len(near) + len(far), 3))])  # strays: any normal
    V, F = cloud_mesh(Q, N / np.linalg.norm(N, axis=1, keepdims=True))
    assert abs(surface_area(V, F) / (4 * np.pi) - 1.0) < 0.05


def test_a_scan_with_holes_gets_a_closed_surface_on_it():
    """models/meshing.closed_surface: a unit sphere with a cap cut off (a rim) and a
    second hole comes back watertight, genus 0, on the sphere and over the holes."""
    from conftest import sphere

    from gencorres.geometry.mesh import handles_and_holes, rim
    from gencorres.models.meshing import closed_surface

    V, F = sphere(1.0, 40)
    c = V[F].mean(1)  # (m, 3) face centres
    keep = (c[:, 2] < 0.8) & ~((c[:, 0] > 0.9) & (np.abs(c[:, 2]) < 0.3))
    F_open = F[keep]
    assert rim(len(V), F_open).any() and handles_and_holes(V, F_open)[1] == 2
    W, G = closed_surface(V, F_open)
    assert handles_and_holes(W, G) == (0, 0) and not rim(len(W), G).any()
    r = np.linalg.norm(W, axis=1)
    assert np.abs(r - 1.0).max() < 0.05  # the smoothest surface through the rims
    assert W[:, 2].max() > 0.9  # the cap is closed over, not left open
    W, G = closed_surface(V, F)  # nothing to close: the mesh itself
    assert W is V and G is F


def test_a_cloud_whose_poisson_mesh_leaves_a_part_off_is_named():
    """Two balls joined by a neck, sampled as a cloud: with the normals of the neck's middle
    signed the wrong way, Poisson's largest piece is one ball (a hand cut off at the wrist on
    anny's vertex clouds, where stage I then learns the body without it). stage1.left_off
    gives the share of the points left off and warns with the shape's name; with the true
    normals nothing is left off and nothing is said."""
    import logging

    from gencorres.models.meshing import poisson
    from gencorres.stage1 import left_off

    rng = np.random.default_rng(0)

    def f(X):  # (n, 3) -> (n,) a signed distance to the dumbbell (balls of radius 1 at +-1.6)
        balls = np.minimum(np.linalg.norm(X - [1.6, 0, 0], axis=1),
                           np.linalg.norm(X + [1.6, 0, 0], axis=1)) - 1.0
        neck = np.maximum(np.linalg.norm(X[:, 1:], axis=1) - 0.35, np.abs(X[:, 0]) - 1.6)
        return np.minimum(balls, neck)

    def grad(X):
        return np.stack([f(X + 1e-4 * e) - f(X - 1e-4 * e) for e in np.eye(3)], axis=1) / 2e-4

    X = rng.uniform([-2.7, -1.1, -1.1], [2.7, 1.1, 1.1], (160000, 3))
    X = X[np.abs(f(X)) < 0.05]
    for _ in range(5):  # onto the surface
        g = grad(X)
        X = X - f(X)[:, None] * g / np.maximum((g * g).sum(1, keepdims=True), 1e-12)
    P = X[rng.choice(len(X), 4000, replace=False)]  # (4000, 3)
    N = grad(P)
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    wrong = N * np.where((P[:, 0] > 0) & (P[:, 0] < 0.4), -1.0, 1.0)[:, None]
    log = logging.getLogger("gencorres")
    said = []
    handler = logging.Handler()
    handler.emit = lambda record: said.append(record.getMessage())
    log.addHandler(handler)
    try:
        assert left_off("whole", P, poisson(P, N)) == 0.0
        assert not said
        assert left_off("dumbbell", P, poisson(P, wrong)) > 0.3  # one ball is not in it
    finally:
        log.removeHandler(handler)
    assert len(said) == 1 and said[0].startswith("dumbbell: the Poisson surface")
