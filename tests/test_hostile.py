"""Hostile input, property-based (hypothesis): truncated, random and oversized files in every
format we parse. A reader returns a usable shape or raises ShapeError naming the file,
never another exception, never a hang, and never allocates what a header merely declares."""

import resource
import struct

import numpy as np
from conftest import sphere
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gencorres.errors import ShapeError
from gencorres.io import read_shape, write_off, write_ply

SETTINGS = settings(max_examples=40, deadline=2000, derandomize=True,
                    suppress_health_check=[HealthCheck.function_scoped_fixture,
                                           HealthCheck.too_slow])


def _good_files(tmp_path):
    V, F = sphere(resolution=10)
    write_off(tmp_path / "g.off", V, F)
    write_ply(tmp_path / "g.ply", V, F)
    (tmp_path / "g.obj").write_text("".join(f"v {a} {b} {c}\n" for a, b, c in V)
                                    + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in F))
    np.save(tmp_path / "g.npy", V)
    return {ext: (tmp_path / f"g{ext}").read_bytes() for ext in (".off", ".ply", ".obj", ".npy")}


def _read_or_refuse(path):
    try:
        shape = read_shape(path)
    except ShapeError as exc:
        assert str(path) in str(exc)
        return None
    assert np.isfinite(shape.V).all() and len(shape.V) >= 100
    if shape.F is not None:
        assert shape.F.min() >= 0 and shape.F.max() < len(shape.V)
    return shape


@SETTINGS
@given(data=st.data())
def test_truncated_and_corrupted_files_are_refused_cleanly(tmp_path, data):
    good = _good_files(tmp_path)
    ext = data.draw(st.sampled_from(sorted(good)))
    raw = bytearray(good[ext])
    cut = data.draw(st.integers(0, len(raw)))
    raw = raw[:cut]
    for _ in range(data.draw(st.integers(0, 4))):  # flip a few bytes
        if raw:
            raw[data.draw(st.integers(0, len(raw) - 1))] = data.draw(st.integers(0, 255))
    p = tmp_path / f"x{ext}"
    p.write_bytes(bytes(raw))
    _read_or_refuse(p)


@SETTINGS
@given(ext=st.sampled_from([".off", ".ply", ".obj", ".npy", ".stl", ".xyz"]),
       blob=st.binary(max_size=4096))
def test_random_bytes_are_refused_cleanly(tmp_path, ext, blob):
    p = tmp_path / f"r{ext}"
    p.write_bytes(blob)
    _read_or_refuse(p)


@SETTINGS
@given(n=st.integers(10**6, 10**15), kind=st.sampled_from(["off", "ply", "plyb", "stl"]))
def test_huge_declared_counts_do_not_allocate(tmp_path, n, kind):
    if kind == "off":
        raw = f"OFF\n{n} {n} 0\n0 0 0\n".encode()
    elif kind == "ply":
        raw = (f"ply\nformat ascii 1.0\nelement vertex {n}\nproperty float x\nproperty float y\n"
               "property float z\nend_header\n0 0 0\n").encode()
    elif kind == "plyb":
        raw = (f"ply\nformat binary_little_endian 1.0\nelement vertex {n}\nproperty float x\n"
               "property float y\nproperty float z\nend_header\n").encode() + bytes(12)
    else:
        raw = bytes(80) + struct.pack("<I", n % 2**32) + bytes(50)
    p = tmp_path / f"h.{kind[:3]}"
    p.write_bytes(raw)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    assert _read_or_refuse(p) is None
    grown_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before
    assert grown_kb < 200_000  # far below what the header declares
