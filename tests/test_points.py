"""Normals of point clouds signed from outside (geometry/points.py): known answers on
shapes whose outside is known, and a body whose limbs come close."""

from pathlib import Path

import numpy as np
import pytest
from conftest import lopsided_sphere, sphere

from gencorres.geometry.mesh import surface_area, vertex_normals
from gencorres.geometry.points import orient_normals, outer_offset
from gencorres.io import estimate_normals


def test_the_outer_sheet_of_a_sphere_is_a_closed_surface_wound_outward():
    V, _ = sphere(resolution=30)
    W, F, r = outer_offset(V)
    radius = np.linalg.norm(W, axis=1)
    assert abs(radius.mean() - (1.0 + r)) < 0.05  # the offset at r, not the inner sheet
    assert (np.einsum("ij,ij->i", vertex_normals(W, F), W / radius[:, None]) > 0.9).all()


def test_a_sphere_sampled_ten_times_more_densely_on_one_half_gets_outward_normals():
    """A scanner's near side: the offset radius is a quantile over the surface, not over
    the points, so the sparse half is closed too (a quantile over the points, which the
    dense half outnumbers 10 to 1, left it open, the offset's inner and outer sheets
    joined through it, and 45 % of the normals pointed inward)."""
    P, U = lopsided_sphere(0.5, np.random.default_rng(0))
    N = estimate_normals(P)
    assert np.mean(np.einsum("ij,ij->i", N, U) < 0) < 0.01


def test_two_spheres_that_nearly_touch_get_outward_normals_on_both():
    V, _ = sphere(resolution=30)
    P = np.vstack([V, V + [2.05, 0.0, 0.0]])  # a gap of 0.05 radii, inside the offset
    centre = np.where(np.arange(len(P))[:, None] < len(V), 0.0, [2.05, 0.0, 0.0])
    rng = np.random.default_rng(0)
    N = P - centre
    N *= rng.choice([-1.0, 1.0], size=len(P))[:, None]  # unsigned: any sign to start
    N = orient_normals(P, N)
    assert (np.einsum("ij,ij->i", N, P - centre) > 0).mean() > 0.99


def test_the_normals_of_a_body_point_cloud_point_outward_and_poisson_keeps_its_area(
        synth_set):
    from gencorres.io import read_shape
    from gencorres.models.meshing import poisson

    body = read_shape(sorted((synth_set / "off").glob("*.off"))[0])
    rng = np.random.default_rng(1)
    height = np.ptp(body.V, axis=0).max()
    P = body.V + rng.normal(scale=0.002 * height, size=body.V.shape)  # 0.2 % noise
    N = estimate_normals(P)
    right = np.einsum("ij,ij->i", N, vertex_normals(body.V, body.F)) > 0
    assert right.mean() > 0.85
    V, F = poisson(P, N)
    assert surface_area(V, F) == pytest.approx(surface_area(body.V, body.F), rel=0.2)


def test_strays_in_the_bounding_box_leave_a_body_cloud_s_normals_and_poisson_mesh_as_they_were(
        synth_set):
    """2 % outliers anywhere in the (10 % larger) bounding box, as benchmarks/conditions.py
    makes them: each grew an offset bubble of its own, the outer sheet enclosed the wrong
    side of the body, and the Poisson mesh of the points came out with several times the
    body's area and handles (the alignment then turned 7 of 10 such clouds 100-180
    degrees)."""
    from gencorres.geometry.mesh import handles_and_holes
    from gencorres.io import read_shape
    from gencorres.models.meshing import cloud_mesh

    body = read_shape(sorted((synth_set / "off").glob("*.off"))[0])
    rng = np.random.default_rng(1)
    height = np.ptp(body.V, axis=0).max()
    P = body.V + rng.normal(scale=0.002 * height, size=body.V.shape)
    lo, hi = P.min(0), P.max(0)
    pad = 0.05 * (hi - lo)
    stray = rng.uniform(lo - pad, hi + pad, size=(int(0.02 * len(P)), 3))
    Q = np.vstack([P, stray])
    N = estimate_normals(Q)
    assert N.shape == Q.shape
    right = np.einsum("ij,ij->i", N[:len(P)], vertex_normals(body.V, body.F)) > 0
    assert right.mean() > 0.85
    V, F = cloud_mesh(Q, N)
    assert surface_area(V, F) == pytest.approx(surface_area(body.V, body.F), rel=0.2)
    assert sum(handles_and_holes(V, F)) <= sum(handles_and_holes(*cloud_mesh(P, None))) + 1


def test_a_point_cloud_target_leaves_its_outliers_out(synth_set):
    from gencorres.io import Normalization, Shape, read_shape
    from gencorres.stage2 import target_of

    body = read_shape(sorted((synth_set / "off").glob("*.off"))[0])
    rng = np.random.default_rng(2)
    lo, hi = body.V.min(0), body.V.max(0)
    stray = rng.uniform(lo - 0.05 * (hi - lo), hi + 0.05 * (hi - lo), size=(60, 3))
    cloud = Shape("c", Path("c.xyz"), np.vstack([body.V, stray]))
    P, N = target_of(cloud, Normalization(np.zeros(3), 1.0))
    assert len(P) == len(N)
    from gencorres.geometry.nearest import Nearest

    d = Nearest(body.V)(P)[1]
    assert len(P) >= 0.99 * len(body.V)  # the body's own points stay
    assert np.quantile(d, 0.999) < 0.05 * np.ptp(body.V, axis=0).max()  # strays near none


def test_a_cloud_s_strays_change_neither_its_laplacian_basis_nor_its_geodesics(synth_set):
    """ZoomOut and its checks on a point cloud read its Laplacian basis and its kNN-graph
    geodesics: a stray point's edges glue parts of the body that lie apart (on the hard
    set's clouds with 2 % strays the first eigenvalues rose 2-2.5x, the spectrum of a
    body whose limbs are glued)."""
    from gencorres.geometry.geodesic import point_cloud_rows
    from gencorres.io import read_shape
    from gencorres.registration.spectral import basis

    body = read_shape(sorted((synth_set / "off").glob("*.off"))[0])
    rng = np.random.default_rng(3)
    P = body.V + rng.normal(scale=0.002 * np.ptp(body.V, axis=0).max(), size=body.V.shape)
    lo, hi = P.min(0), P.max(0)
    stray = rng.uniform(lo - 0.05 * (hi - lo), hi + 0.05 * (hi - lo),
                        size=(int(0.02 * len(P)), 3))
    Q = np.vstack([P, stray])
    clean, dirty = basis(P, None, 8), basis(Q, None, 8)
    assert dirty.Phi.shape == (len(Q), 8)
    assert (dirty.M[len(P):] == 0.0).mean() > 0.7  # the strays found weigh nothing
    np.testing.assert_allclose(dirty.evals[1:6], clean.evals[1:6], rtol=0.1)
    s = np.arange(0, len(P), max(1, len(P) // 12))
    D_clean, D_dirty = point_cloud_rows(P, s), point_cloud_rows(Q, s)[:, :len(P)]
    assert np.abs(D_dirty - D_clean).mean() < 0.005 * D_clean.mean()  # (with them: 2 %)
