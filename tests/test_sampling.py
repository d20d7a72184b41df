"""SALD samples on a sphere: exact distances, gradients, the point-cloud branch, determinism."""

import numpy as np
import pytest
from conftest import lopsided_sphere, sphere
from scipy.spatial import cKDTree

from gencorres.models.sampling import (
    local_sigmas,
    mesh_distance,
    sald_queries,
    sald_samples,
    sample_mesh_surface,
    sample_point_cloud,
)

R = 0.5


@pytest.fixture(scope="module")
def ball():
    """Open3D's UV sphere of radius 0.5 (resolution 30) and its faceting error: how far the
    mesh (inscribed, convex) comes inside the true sphere, bounded per face by its plane."""
    V, F = sphere(radius=R, resolution=30)
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    n = np.cross(b - a, c - a)
    ok = np.linalg.norm(n, axis=1) > 1e-12
    n = n[ok] / np.linalg.norm(n[ok], axis=1, keepdims=True)
    facet = R - np.abs((n * a[ok]).sum(axis=1)).min()
    return V, F, facet


@pytest.fixture(scope="module")
def mesh_samples(ball):
    V, F, _ = ball
    return sald_samples(V, F, n_surface=4096, n_query=8192, rng=np.random.default_rng(0))


def test_shapes_and_dtypes(mesh_samples):
    d = mesh_samples
    assert d["surface"].shape == (4096, 3) and d["normals"].shape == (4096, 3)
    assert d["query"].shape == (8192, 3) and d["dist"].shape == (8192,)
    assert d["grad"].shape == (8192, 3)
    assert all(v.dtype == np.float32 for v in d.values())
    assert np.allclose(np.linalg.norm(d["normals"], axis=1), 1, atol=1e-5)
    assert np.allclose(np.linalg.norm(d["grad"], axis=1), 1, atol=1e-5)
    assert (d["dist"] >= 0).all()


def test_surface_samples_lie_on_the_mesh_with_outward_normals(ball, mesh_samples):
    _, _, facet = ball
    P, N = mesh_samples["surface"].astype(float), mesh_samples["normals"]
    r = np.linalg.norm(P, axis=1)
    assert (r <= R + 1e-5).all() and (r >= R - facet - 1e-5).all()
    assert ((N * P / r[:, None]).sum(axis=1) > 0.99).all()  # face normals: within a facet


def test_mesh_distance_is_the_sphere_distance(ball, mesh_samples):
    _, _, facet = ball
    q = mesh_samples["query"].astype(float)
    r = np.linalg.norm(q, axis=1)
    err = np.abs(mesh_samples["dist"] - np.abs(r - R))
    assert facet < 2e-3
    assert err.max() <= facet + 1e-5


def test_mesh_gradient_is_radial(ball, mesh_samples):
    _, _, facet = ball
    q = mesh_samples["query"].astype(float)
    r = np.linalg.norm(q, axis=1)
    clear = (np.abs(r - R) > 2 * facet) & (r > 0.05)  # off the faceting band and the centre
    sign = np.where(r < R, -1.0, 1.0)[:, None]  # inside: towards the centre
    radial = sign * q / r[:, None]
    cos = (mesh_samples["grad"].astype(float) * radial).sum(axis=1)
    assert clear.mean() > 0.9
    assert cos[clear].min() > np.cos(np.radians(8))  # facets span 6 degrees


def test_queries_follow_the_sald_mixture(ball, mesh_samples):
    P = mesh_samples["surface"].astype(float)
    q = mesh_samples["query"]
    local, rest = mesh_samples["dist"][:4096], mesh_samples["dist"][4096:]
    sigma = np.median(local_sigmas(P, 50))
    assert np.median(local) < sigma < np.median(rest)  # local: ~0.7 sigma off the surface
    uniform = q[-512:]  # the last 1/16 is uniform in the cube
    assert (np.abs(uniform) <= 1).all() and np.abs(uniform).max() > 0.9


def test_point_cloud_branch_agrees_with_the_mesh(ball):
    V, F, _ = ball
    rng = np.random.default_rng(1)
    P, N = sample_mesh_surface(V, F, 30000, rng)
    d = sald_samples(P, None, N, n_surface=4096, n_query=4096, rng=np.random.default_rng(2))
    assert d["surface"].shape == (4096, 3)
    tree = cKDTree(P)
    dp, ip = tree.query(d["surface"])  # every surface sample is a point of the cloud ...
    assert dp.max() < 1e-6
    assert np.allclose(d["normals"], N[ip], atol=1e-6)  # ... with its normal
    gap = tree.query(sample_mesh_surface(V, F, 20000, rng)[0])[0].max()  # density
    dm, gm = mesh_distance(V, F, d["query"])
    diff = d["dist"] - dm
    assert diff.min() > -1e-5  # the cloud lies on the mesh: never closer than the mesh
    assert diff.max() <= 1.5 * gap
    far = dm > 0.15  # the nearest point is off the foot of the normal by up to a gap
    assert ((d["grad"][far] * gm[far]).sum(axis=1) > np.cos(np.radians(8))).all()


def test_a_cloud_ten_times_denser_on_one_half_is_sampled_evenly_by_area():
    """The left half of a unit square holds 10x the points of the right half (a scanner's
    near side, anny's hands): drawn by area, each half gets about half the samples;
    drawn uniformly, the dense half takes 10 of 11."""
    rng = np.random.default_rng(0)
    left = np.c_[rng.uniform(0.0, 0.5, 5000), rng.uniform(0, 1, 5000), np.zeros(5000)]
    right = np.c_[rng.uniform(0.5, 1.0, 500), rng.uniform(0, 1, 500), np.zeros(500)]
    V = np.vstack([left, right])
    N = np.tile([0.0, 0.0, 1.0], (len(V), 1))
    P, normals = sample_point_cloud(V, N, 20000, np.random.default_rng(1))
    assert abs(np.mean(P[:, 0] < 0.5) - 0.5) < 0.06
    assert np.allclose(normals, [0.0, 0.0, 1.0])
    P, _ = sample_point_cloud(V, N, 20000, np.random.default_rng(1), by_area=False)
    assert np.mean(P[:, 0] < 0.5) > 0.88


def test_point_cloud_needs_normals(ball):
    V, _, _ = ball
    with pytest.raises(ValueError, match="normals"):
        sald_samples(V, None, None, n_surface=100, n_query=100, rng=0)


def test_same_seed_same_arrays(ball):
    V, F, _ = ball
    a = sald_samples(V, F, n_surface=512, n_query=512, rng=np.random.default_rng(7))
    b = sald_samples(V, F, n_surface=512, n_query=512, rng=np.random.default_rng(7))
    c = sald_samples(V, F, n_surface=512, n_query=512, rng=np.random.default_rng(8))
    assert all(np.array_equal(a[k], b[k]) for k in a)
    assert not np.array_equal(a["query"], c["query"])


def test_query_counts_add_up():
    P = np.random.default_rng(0).normal(size=(200, 3))
    for n in (1, 7, 100):
        assert sald_queries(P, n, k_local=50, rng=0).shape == (n, 3)


def test_a_clouds_poisson_surface_gives_truer_distances_than_its_points():
    """[stage1] points_target = "poisson": on a sphere sampled 10x more densely on one half,
    with noise across the surface, the distances near the surface to the cloud's Poisson
    mesh are at least twice as close to the true ones as the distances to the nearest point
    (which are half a spacing too far between the points, and carry the noise)."""
    from gencorres.io import estimate_normals
    from gencorres.models.meshing import cloud_mesh

    P, _ = lopsided_sphere(R, np.random.default_rng(0))  # the +x half 10x sparser
    N = estimate_normals(P)
    V, F = cloud_mesh(P, N)
    errs = []
    for d in (sald_samples(P, None, N, 4096, 8192, rng=np.random.default_rng(1)),
              sald_samples(V, F, None, 4096, 8192, rng=np.random.default_rng(1))):
        q = d["query"][: len(d["query"]) // 2]  # the local queries
        errs.append(np.abs(d["dist"][: len(q)] - np.abs(np.linalg.norm(q, axis=1) - R)).mean())
    assert errs[1] < 0.5 * errs[0], errs
