"""Shared test fixtures: small analytic shapes made on the fly (no data is downloaded)."""

import os

if os.environ.get("PYTEST_XDIST_WORKER"):
    # one thread per worker (`pytest -n 2` on 2 cores): torch's and BLAS's thread pools
    # spin while they wait, and two workers of two threads each on two cores ran some
    # steps 10x slower than one worker alone (set before numpy and torch load them)
    for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402
import pytest  # noqa: E402


def pytest_configure(config):
    if os.environ.get("PYTEST_XDIST_WORKER"):
        import torch

        torch.set_num_threads(1)


def sphere(radius=1.0, resolution=20):
    """A triangulated sphere (Open3D's UV sphere): V (n,3), F (m,3)."""
    import open3d as o3d

    m = o3d.geometry.TriangleMesh.create_sphere(radius=radius, resolution=resolution)
    return np.asarray(m.vertices).copy(), np.asarray(m.triangles).astype(np.int64).copy()


def lopsided_sphere(radius, rng, n=12000, noise=0.004):
    """A point cloud of a sphere whose +x half is sampled 10x more sparsely (a scanner's
    near side), with radial noise of ``noise`` x radius: (P (p, 3), U (p, 3) the unit
    directions of the points)."""
    U = rng.normal(size=(n, 3))
    U /= np.linalg.norm(U, axis=1, keepdims=True)
    U = U[(U[:, 0] < 0) | (rng.random(len(U)) < 0.1)]
    return radius * U * (1 + noise * rng.standard_normal((len(U), 1))), U


def grid(n=20, size=1.0):
    """A flat triangulated square in the z = 0 plane: V (n*n,3), F."""
    x, y = np.meshgrid(np.linspace(0, size, n), np.linspace(0, size, n), indexing="ij")
    V = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], axis=1)
    idx = np.arange(n * n).reshape(n, n)
    a, b = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel()
    c, d = idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    F = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return V, F


@pytest.fixture
def sphere_mesh():
    return sphere()


# ground-truth samples of the test bodies: the evaluator's geodesic rows (one per sampled
# vertex) were most of the time of every `eval` in the suite with the default 5000
SYNTH_SAMPLES = 1500


@pytest.fixture(scope="session")
def synth_set(tmp_path_factory):
    """Six synthetic humans from anny (skipped where the synth extra is not installed)."""
    pytest.importorskip("anny")
    from gencorres.synth import synthesize

    out = tmp_path_factory.mktemp("synth6")
    synthesize(out, 6, seed=0, samples=SYNTH_SAMPLES)
    return out


@pytest.fixture(scope="session")
def ellipsoid_scans(tmp_path_factory):
    """Four ellipsoids of different proportions sharing the sphere's vertex order (so
    vertex i of each truly corresponds to vertex i of the others), as OFF files."""
    from gencorres.io import write_off

    d = tmp_path_factory.mktemp("ellipsoid_scans")
    V, F = sphere(resolution=16)
    for k, axes in enumerate([(1, 1, 1), (1.3, 1, 0.85), (0.85, 1.15, 1.25), (1.2, 0.8, 1)]):
        write_off(d / f"e{k}.off", V * np.array(axes) * 30.0, F)
    return d
