"""The synthetic humans: deterministic, valid ground truth, a protocol floor near zero and
left-right flips far from it."""

import filecmp
import json

import numpy as np
import pytest

from gencorres.dataset import gt_names, load_gt
from gencorres.errors import GencorresError
from gencorres.eval.protocol import ground_truth_map, make_pairs, score_pairs, summarize
from gencorres.io import read_shape, read_vts
from gencorres.synth import synthesize

pytest.importorskip("anny")


def test_same_seed_same_files(synth_set, tmp_path):
    from conftest import SYNTH_SAMPLES

    synthesize(tmp_path / "again", 6, seed=0, samples=SYNTH_SAMPLES)
    cmp = filecmp.dircmp(synth_set, tmp_path / "again")
    assert not cmp.diff_files and not cmp.left_only and not cmp.right_only
    for sub in ("off", "corres"):
        c = filecmp.dircmp(synth_set / sub, tmp_path / "again" / sub)
        _, mismatch, errors = filecmp.cmpfiles(synth_set / sub, tmp_path / "again" / sub,
                                               c.common_files, shallow=False)
        assert not mismatch and not errors
    synthesize(tmp_path / "other", 1, seed=1)
    assert (tmp_path / "other/off/anny_000.off").read_bytes() != (
        synth_set / "off/anny_000.off").read_bytes()


def test_every_vts_line_is_a_valid_vertex_and_shapes_differ(synth_set):
    meta = json.loads((synth_set / "meta.json").read_text())
    assert meta["units"] == "metres" and meta["seed"] == 0
    sizes = set()
    for name in gt_names(synth_set):
        shape = read_shape(synth_set / "off" / f"{name}.off")
        n = len(shape.V)
        sizes.add(n)
        assert 4000 < n < 6000
        for f in (f"{name}.vts", f"{name}.sym.vts"):
            idx = read_vts(synth_set / "corres" / f, n)  # raises when out of 1..n
            assert len(idx) == meta["template_samples"]
        height = np.ptp(shape.V[:, 2])
        assert 1.0 < height < 2.2  # metres, standing or squatting adults
    assert len(sizes) > 1, "each body must be re-meshed on its own"


def test_ground_truth_floor_and_flipped_maps(synth_set):
    names = gt_names(synth_set)
    meshes, gt = load_gt(synth_set, names)
    sym = {n: read_vts(synth_set / "corres" / f"{n}.sym.vts") for n in names}
    pairs = make_pairs(names, "190")[:2]
    truth = {(Y, X): ground_truth_map(gt[Y], gt[X], meshes[Y][0]) for Y, X in pairs}
    flip = {(Y, X): ground_truth_map(gt[Y], sym[X], meshes[Y][0]) for Y, X in pairs}
    s_truth = summarize(score_pairs(meshes, gt, truth), pairs)
    s_flip = summarize(score_pairs(meshes, gt, flip), pairs)
    assert s_truth["mean_x100"] < 1.0
    assert s_flip["mean_x100"] > 20.0


def test_synth_keeps_a_finished_set_and_never_deletes_foreign_files(tmp_path):

    from gencorres.synth import prepare_dir

    opts = {"n": 3, "seed": 0, "points": False, "noise_m": 0.0, "target_vertices": 5000}
    out = tmp_path / "data"
    assert prepare_dir(out, False, opts) == "new"
    (out / "off").mkdir(parents=True)
    (out / "off" / "anny_000.off").write_text("OFF\n")
    assert prepare_dir(out, False, opts) == "new"  # an unfinished set: made again
    assert not (out / "off").exists()
    (out / "off").mkdir()
    (out / "meta.json").write_text(json.dumps({"generator": "gencorres 0.2.0 synth", **opts}))
    assert prepare_dir(out, False, opts) == "same"  # the demo line can run again
    # a set made before --samples has the default count; another count is another set
    assert prepare_dir(out, False, {**opts, "template_samples": 5000}) == "same"
    with pytest.raises(GencorresError, match="another synthetic set"):
        prepare_dir(out, False, {**opts, "template_samples": 1500})
    with pytest.raises(GencorresError, match="another synthetic set"):
        prepare_dir(out, False, {**opts, "seed": 1})
    assert prepare_dir(out, True, {**opts, "seed": 1}) == "replaced"
    assert not (out / "meta.json").exists() and not (out / "off").exists()
    (out / "notes.txt").write_text("mine")
    with pytest.raises(GencorresError, match="holds no synthetic set"):
        prepare_dir(out, True, opts)
    assert (out / "notes.txt").read_text() == "mine"


def test_hard_poses_are_hard_and_old_sets_read_as_mild(tmp_path):
    """--poses hard: its own pose kinds, builds and headings, the truth still exact; a set
    made before --poses existed counts as mild (kept, not remade)."""

    from gencorres.synth import HARD_KINDS, POSE_KINDS, prepare_dir

    meta = synthesize(tmp_path / "hard", 8, seed=5, poses="hard", target_vertices=2000)
    kinds = {s["pose_kind"] for s in meta["shapes"].values()}
    assert kinds <= set(HARD_KINDS) and kinds - set(POSE_KINDS), kinds
    yaws = [abs(s["yaw_deg"]) for s in meta["shapes"].values()]
    assert max(yaws) > 45  # any heading, not the mild +-20 degrees
    for name in meta["shapes"]:
        V = read_shape(tmp_path / "hard" / "off" / f"{name}.off").V
        vts = read_vts(tmp_path / "hard" / "corres" / f"{name}.vts", len(V))
        assert len(vts) == meta["template_samples"]
    with pytest.raises(GencorresError, match="--poses"):
        synthesize(tmp_path / "x", 1, poses="wild")
    old = json.loads((tmp_path / "hard" / "meta.json").read_text())
    old.pop("poses")
    old["poses_was"] = "removed"
    (tmp_path / "hard" / "meta.json").write_text(json.dumps(old))
    opts = {"n": 8, "seed": 5, "points": False, "target_vertices": 2000, "noise_m": 0.0}
    assert prepare_dir(tmp_path / "hard", False, dict(opts, poses="mild")) == "same"
    with pytest.raises(GencorresError, match="another synthetic set"):
        prepare_dir(tmp_path / "hard", False, dict(opts, poses="hard"))


def test_people_take_the_same_poses_in_their_own_bodies(tmp_path):
    """``people=K`` (FAUST's layout): shapes 0..n/K-1 are one body in poses 0, 1, ...; the
    next block another body in the same joint angles; the poses go through the kinds in
    order; headings and re-meshing stay each shape's own. Too many people is refused."""
    from gencorres.synth import HARD_KINDS

    meta = synthesize(tmp_path / "people", 6, seed=4, poses="hard", target_vertices=1500,
                      samples=200, people=2)
    s = [meta["shapes"][f"anny_{i:03d}"] for i in range(6)]
    assert [(x["person"], x["pose"]) for x in s] == [(0, 0), (0, 1), (0, 2), (1, 0), (1, 1),
                                                      (1, 2)]
    assert [x["pose_kind"] for x in s] == list(HARD_KINDS[:3]) * 2
    for i in range(3):
        same_person, other = s[0], s[3 + i]
        assert s[i]["phenotype"] == same_person["phenotype"]  # one body per person
        assert other["phenotype"] != same_person["phenotype"]
        assert s[i]["joint_angles_deg"] == other["joint_angles_deg"]  # one pose per number
        assert s[i]["yaw_deg"] != other["yaw_deg"]  # each shape its own heading
    assert s[0]["joint_angles_deg"] != s[1]["joint_angles_deg"]
    assert s[0]["rest_height_m"] == s[2]["rest_height_m"] != s[3]["rest_height_m"]
    # the same body in the same pose twice would be the same surface: the two people's
    # shapes of one pose are not (their vertex counts differ from the re-meshing anyway)
    A = read_shape(tmp_path / "people" / "off" / "anny_000.off").V
    B = read_shape(tmp_path / "people" / "off" / "anny_003.off").V
    assert abs(np.ptp(A, 0).max() - np.ptp(B, 0).max()) > 1e-3
    for bad in (7, 4):  # more people than shapes; shapes not a multiple of the people
        with pytest.raises(GencorresError, match=f"--people {bad}"):
            synthesize(tmp_path / "x", 6, people=bad)
