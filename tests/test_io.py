"""Shape readers and writers: every format, every bad-input class, normals, normalization."""

import numpy as np
import pytest
from conftest import sphere

from gencorres.errors import GencorresError, ShapeError
from gencorres.io import (
    Normalization,
    estimate_normals,
    fit_normalization,
    read_map,
    read_shape,
    read_vts,
    require_folder,
    scan_folder,
    write_map,
    write_off,
    write_ply,
    write_vts,
)


def _o3d():
    import open3d as o3d

    return o3d


def write_with_open3d(path, V, F=None):
    o3d = _o3d()
    if F is None:
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(V))
        assert o3d.io.write_point_cloud(str(path), pc)
    else:
        m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(V), o3d.utility.Vector3iVector(F))
        if str(path).endswith(".stl"):
            m.compute_triangle_normals()
        assert o3d.io.write_triangle_mesh(str(path), m)


@pytest.mark.parametrize("ext", [".ply", ".obj", ".off", ".stl"])
def test_mesh_formats_round_trip(tmp_path, ext):
    V, F = sphere()
    p = tmp_path / f"s{ext}"
    write_with_open3d(p, V, F)
    s = read_shape(p)
    assert s.kind == "mesh"
    assert len(s.F) == len(F)
    assert np.allclose(np.linalg.norm(s.V, axis=1), 1.0, atol=1e-5)
    if ext != ".stl":  # STL stores a triangle soup: no vertex order to keep
        assert np.allclose(s.V, V, atol=1e-5), "the file's vertex order must be kept"
        assert np.array_equal(s.F, F)


def test_stl_is_welded_into_one_connected_mesh(tmp_path):
    """STL stores three corners per triangle; read unwelded, a sphere is a soup of
    separate triangles (7080 vertices in 1800 components was seen)."""
    from gencorres.geometry.mesh import components, face_areas

    V, F = sphere()
    write_with_open3d(tmp_path / "s.stl", V, F)
    s = read_shape(tmp_path / "s.stl")
    assert len(s.V) == len(V) and len(s.F) == len(F)
    assert len(np.unique(components(len(s.V), s.F))) == 1
    assert np.isclose(face_areas(s.V, s.F).sum(), face_areas(V, F).sum(), rtol=1e-5)


@pytest.mark.parametrize("ext", [".ply", ".pcd", ".xyz", ".pts", ".npy"])
def test_point_formats(tmp_path, ext):
    V, _ = sphere()
    p = tmp_path / f"pc{ext}"
    if ext == ".npy":
        np.save(p, V)
    else:
        write_with_open3d(p, V)
    s = read_shape(p)
    assert s.kind == "points"
    assert s.V.shape == V.shape
    assert np.allclose(s.V, V, atol=1e-5)


def test_own_writers_round_trip(tmp_path):
    V, F = sphere()
    write_off(tmp_path / "a.off", V, F)
    write_ply(tmp_path / "b.ply", V, F)
    write_ply(tmp_path / "c.ply", V, None, N=V)
    for name, kind in [("a.off", "mesh"), ("b.ply", "mesh"), ("c.ply", "points")]:
        s = read_shape(tmp_path / name)
        assert s.kind == kind
        assert np.allclose(s.V, V, atol=1e-5)
    assert np.allclose(read_shape(tmp_path / "c.ply").N, V, atol=1e-5)
    assert not list(tmp_path.glob(".*part*"))  # no temporary files left behind


def test_npy_with_normals(tmp_path):
    V, _ = sphere()
    np.save(tmp_path / "p.npy", np.hstack([V, V]))
    s = read_shape(tmp_path / "p.npy")
    assert np.allclose(s.N, V)


def test_a_zero_or_nan_normal_in_a_file_takes_its_nearest_point_s(tmp_path):
    """A vertex in no face gets a zero normal when normals are computed from faces (three
    of hard12's `normals` clouds have one): Poisson reads it as bad data and the data
    term's normal gate drops it. Normals are made unit, and a zero or NaN one copies the
    nearest point's; fewer than half usable: none (they are estimated)."""
    V, _ = sphere()
    N = 2.0 * V  # not unit in the file
    N[5] = 0.0
    N[9] = np.nan
    np.save(tmp_path / "p.npy", np.hstack([V, N]))
    s = read_shape(tmp_path / "p.npy")
    assert np.allclose(np.linalg.norm(s.N, axis=1), 1.0)
    others = np.delete(np.arange(len(V)), [5, 9])
    for i in (5, 9):
        j = others[np.argmin(np.linalg.norm(V[others] - V[i], axis=1))]
        assert np.allclose(s.N[i], V[j])
    N[: len(V) // 2 + 1] = 0.0
    np.save(tmp_path / "q.npy", np.hstack([V, N]))
    assert read_shape(tmp_path / "q.npy").N is None


def _expect(path, fragment):
    with pytest.raises(ShapeError) as info:
        read_shape(path)
    assert fragment in info.value.reason
    assert str(path) in str(info.value)


def test_bad_inputs_each_class(tmp_path):
    V, F = sphere()
    _expect(tmp_path / "nope.ply", "missing")
    (tmp_path / "empty.off").write_bytes(b"")
    _expect(tmp_path / "empty.off", "empty")
    (tmp_path / "junk.ply").write_bytes(b"\x00\x13garbage" * 40)
    _expect(tmp_path / "junk.ply", "unreadable")
    (tmp_path / "junk.obj").write_text("this is not an obj file\n" * 10)
    _expect(tmp_path / "junk.obj", "")
    (tmp_path / "nopoints.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\n"
        "property float z\nend_header\n")
    _expect(tmp_path / "nopoints.ply", "no")
    Vn = V.copy()
    Vn[5] = np.nan
    np.save(tmp_path / "nan.npy", Vn)
    _expect(tmp_path / "nan.npy", "NaN/inf")
    Vi = V.copy()
    Vi[7, 1] = np.inf
    write_off(tmp_path / "inf.off", Vi, F)
    _expect(tmp_path / "inf.off", "NaN/inf")
    flat = V.copy()
    flat[:, 1:] = 0.0  # every triangle collapses onto the x axis
    write_off(tmp_path / "flat.off", flat, F)
    _expect(tmp_path / "flat.off", "zero surface area")
    np.save(tmp_path / "few.npy", V[:50])
    _expect(tmp_path / "few.npy", "fewer than 100")
    (tmp_path / "s.txt").write_text("x")
    _expect(tmp_path / "s.txt", "unsupported extension")


def test_truncated_and_huge_declared_counts(tmp_path):
    V, F = sphere()
    write_ply(tmp_path / "full.ply", V, F)
    data = (tmp_path / "full.ply").read_bytes()
    (tmp_path / "trunc.ply").write_bytes(data[: len(data) // 2])
    _expect(tmp_path / "trunc.ply", "truncated")
    (tmp_path / "huge.ply").write_text(
        "ply\nformat binary_little_endian 1.0\nelement vertex 2000000000\nproperty float x\n"
        "property float y\nproperty float z\nend_header\n")
    _expect(tmp_path / "huge.ply", "truncated")
    (tmp_path / "huge.off").write_text("OFF\n900000000 900000000 0\n0 0 0\n")
    _expect(tmp_path / "huge.off", "truncated")
    (tmp_path / "huge.stl").write_bytes(b"\0" * 80 + (10**8).to_bytes(4, "little") + b"\0" * 50)
    _expect(tmp_path / "huge.stl", "truncated")
    np.save(tmp_path / "ok.npy", V)
    raw = (tmp_path / "ok.npy").read_bytes()
    (tmp_path / "trunc.npy").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ShapeError):
        read_shape(tmp_path / "trunc.npy")


def test_folder_reports_every_bad_file_and_duplicates(tmp_path):
    V, F = sphere()
    write_off(tmp_path / "good.off", V, F)
    write_off(tmp_path / "twin.off", V, F)
    np.save(tmp_path / "twin.npy", V)
    (tmp_path / "empty.ply").write_bytes(b"")
    np.save(tmp_path / "nan.npy", np.full((200, 3), np.nan))
    (tmp_path / "notes.txt").write_text("not a shape")
    report = scan_folder(tmp_path)
    assert [s.name for s in report.shapes] == ["good"]
    bad = {k.split("/")[-1]: v for k, v in report.problems.items()}
    assert set(bad) == {"twin.off", "twin.npy", "empty.ply", "nan.npy"}
    assert any("duplicate name" in r for r in bad["twin.off"])
    assert [p.name for p in report.ignored] == ["notes.txt"]
    with pytest.raises(GencorresError) as info:
        require_folder(tmp_path)
    for name in ("twin.off", "empty.ply", "nan.npy"):
        assert name in str(info.value)


def test_point_cloud_normals_point_outward():
    V, _ = sphere(resolution=30)
    N = estimate_normals(V)
    assert np.allclose(np.linalg.norm(N, axis=1), 1.0)
    assert (np.einsum("ij,ij->i", N, V) > 0.9).mean() > 0.99


def test_normalization_round_trip():
    from gencorres.io import Shape

    rng = np.random.default_rng(0)
    shapes = [Shape(f"s{i}", None, rng.uniform(-1, 1, size=(300, 3)) * 40 + 100) for i in range(3)]
    norm = fit_normalization(shapes)
    unit = [norm.to_unit(s.V) for s in shapes]
    assert max(np.linalg.norm(u, axis=1).max() for u in unit) == pytest.approx(0.9)
    back = Normalization.from_dict(norm.to_dict())
    assert np.allclose(back.to_input(unit[1]), shapes[1].V)


def test_maps_and_vts(tmp_path):
    idx = np.array([0, 5, 2, 9])
    write_map(tmp_path / "m.txt", idx)
    write_map(tmp_path / "m.npy", idx)
    assert np.array_equal(read_map(tmp_path / "m.txt", 4, 10), idx)
    assert np.array_equal(read_map(tmp_path / "m.npy", 4, 10), idx)
    with pytest.raises(ShapeError, match="lines"):
        read_map(tmp_path / "m.txt", 5, 10)
    with pytest.raises(ShapeError, match="0-based"):
        read_map(tmp_path / "m.txt", 4, 9)
    write_vts(tmp_path / "a.vts", idx)
    assert (tmp_path / "a.vts").read_text().split()[0] == "1"  # 1-based on disk
    assert np.array_equal(read_vts(tmp_path / "a.vts", 10), idx)
    (tmp_path / "z.vts").write_text("0\n3\n")
    with pytest.raises(ShapeError, match="1-based"):
        read_vts(tmp_path / "z.vts", 10)


def test_stray_points_of_a_cloud_neither_move_nor_shrink_the_collection_s_frame():
    """Without the alignment, one similarity sizes the collection so that every shape lies
    in the unit ball: a stray point 2 m off a scanned body made the bodies a third of it."""
    from gencorres.io import Shape

    rng = np.random.default_rng(0)
    sphere = rng.normal(size=(2000, 3))
    sphere /= np.linalg.norm(sphere, axis=1, keepdims=True)
    clean = [Shape("a", None, sphere * 0.5), Shape("b", None, sphere * 0.5 + 0.1)]
    stray = Shape("b", None, np.vstack([clean[1].V, [[2.0, 2.0, 2.0]]]))
    want, got = fit_normalization(clean), fit_normalization([clean[0], stray])
    assert got.scale == pytest.approx(want.scale, rel=1e-6)
    assert np.allclose(got.center, want.center)
