"""The real-scan conditions of benchmarks/conditions.py: each writes a collection that the
evaluator reads, with ground truth that still holds."""

import shutil

import numpy as np
import pytest

from gencorres.dataset import gt_names, load_gt
from gencorres.io import read_shape


@pytest.fixture(scope="module")
def two_bodies(synth_set, tmp_path_factory):
    d = tmp_path_factory.mktemp("two")
    for sub in ("off", "corres"):
        (d / sub).mkdir()
    for name in ("anny_000", "anny_001"):
        shutil.copy(synth_set / "off" / f"{name}.off", d / "off")
        shutil.copy(synth_set / "corres" / f"{name}.vts", d / "corres")
    shutil.copy(synth_set / "meta.json", d)
    return d


@pytest.mark.parametrize("name", ["clean", "merged", "holes", "noisy", "points", "normals",
                                  "outliers", "points_2k", "rotated", "scan"])
def test_every_condition_is_an_evaluable_collection(two_bodies, tmp_path, name):
    from benchmarks.conditions import inputs_of, make_condition

    out = tmp_path / name
    make_condition(name, two_bodies, out)
    meshes, gt = load_gt(out, gt_names(out))
    ref_meshes, ref_gt = load_gt(two_bodies, ["anny_000", "anny_001"])
    assert sorted(meshes) == ["anny_000", "anny_001"]
    for n, (V, _F) in meshes.items():
        V0 = ref_meshes[n][0]
        inp = [p for p in inputs_of(out).iterdir() if p.stem == n][0]
        shape = read_shape(inp)
        assert len(shape.V) == len(V)  # one map line per input point fits the truth's mesh
        assert (shape.F is None) == (name in ("points", "normals", "outliers", "points_2k"))
        # the truth still points at the same body parts (up to the remeshing and the
        # condition's own motion): its samples keep their pairwise distances
        a, b = V[gt[n]], V0[ref_gt[n]]
        pick = np.arange(0, len(a), 50)
        da = np.linalg.norm(a[pick, None] - a[None, pick], axis=2)
        db = np.linalg.norm(b[pick, None] - b[None, pick], axis=2)
        scale = np.median(da[db > 0] / db[db > 0])
        assert np.abs(da - scale * db).mean() < 0.02 * db.max()
    if name in ("holes", "scan"):  # the input has holes; the truth's mesh is whole
        scan = read_shape(inputs_of(out) / "anny_000.off")
        assert len(scan.F) < 0.99 * len(meshes["anny_000"][1])
    if name == "scan":  # dense, and merged where the Poisson surface bridges
        assert len(meshes["anny_000"][0]) > 20000
    if name == "outliers":
        V = meshes["anny_000"][0]
        assert len(V) > len(ref_meshes["anny_000"][0])  # outliers kept as loose vertices
