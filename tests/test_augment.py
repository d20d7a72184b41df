"""Augmentation (`fit --augment N`, `--augment-from DIR`): the inputs' frame is found, the
shapes are learnt from and get no outputs, stage I keeps its step budget, and the latent
path through the augmentation codes follows them."""

import json
import shutil

import numpy as np
from click.testing import CliRunner

from gencorres.augment import collection_frame, place, snap_to_axis, synthetic_bodies
from gencorres.cli import cli
from gencorres.io import read_shape, write_off
from gencorres.registration.guided import latent_waypoints, polyline_points
from gencorres.stage1 import epoch_batches, epoch_count


def test_epoch_batches_keep_a_share_of_inputs():
    rng = np.random.default_rng(0)
    # no augmentation: one permutation of all shapes, the last batch of one topped up
    plain = epoch_batches(rng, 9, 9, 4, 0.5)
    assert [len(b) for b in plain] == [4, 4, 4]
    assert sorted(np.concatenate(plain[:2]).tolist() + plain[2][:1].tolist()) == list(range(9))
    assert len(set(plain[2].tolist())) == 4
    # 12 inputs among 48 shapes, batches of 8: 4 inputs in every batch, no repeats within
    # a batch, every input once before any comes again
    batches = epoch_batches(rng, 48, 12, 8, 0.5)
    assert len(batches) == 6
    for b in batches:
        assert len(b) == 8 and len(set(b.tolist())) == 8
        assert (b < 12).sum() == 4 and b.min() >= 0 and b.max() < 48
    first = np.concatenate([b[b < 12] for b in batches[:3]])
    assert sorted(first.tolist()) == list(range(12))
    # share 0: the plain shuffle, where inputs are a quarter of the shapes
    assert sorted(np.concatenate(epoch_batches(rng, 48, 12, 8, 0.0)).tolist()) == list(range(48))
    # at least one input, and at least one augmentation shape
    assert all((b < 12).sum() == 1 for b in epoch_batches(rng, 48, 12, 8, 0.01))
    assert all((b < 12).sum() == 7 for b in epoch_batches(rng, 48, 12, 8, 1.0))


def test_epoch_count_keeps_the_step_budget():
    c = {"epochs": 6, "batch": 4, "steps": 0}
    assert epoch_count(c, 4, 4) == 6  # no augmentation: the epochs as given
    assert epoch_count(c, 7, 4) == 3  # 6 steps of one batch; 7 shapes take 2 a epoch
    assert epoch_count({**c, "steps": 10}, 7, 4) == 5
    assert epoch_count({"epochs": 700, "batch": 8, "steps": 0}, 48, 12) == 234  # 1400 steps


def test_latent_path_follows_the_codes_near_the_segment():
    z0, z1 = np.zeros(3), np.array([4.0, 0.0, 0.0])
    on_line = np.array([[1.0, 0.05, 0.0], [2.0, -0.05, 0.0], [3.0, 0.0, 0.05]])
    far = np.array([[2.0, 3.0, 0.0], [0.0, 0.0, 5.0]])
    W = latent_waypoints(np.vstack([far, on_line]), z0, z1, k=4)
    assert np.allclose(W, on_line)  # in order, the far codes skipped
    assert len(latent_waypoints(far, z0, z1, k=4)) == 0  # nothing near: the straight line
    P = polyline_points(np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]]), 3)
    assert np.allclose(P, [[0.5, 0.0], [1.0, 0.0], [1.0, 0.5]])


def test_snap_to_axis():
    assert np.allclose(snap_to_axis(np.array([0.1, -0.99, 0.05])), [0, -1, 0])
    u = np.array([0.5, 0.5, 0.7071])
    assert np.allclose(snap_to_axis(u), u)  # 45 degrees off every axis: kept


def test_frame_of_a_rotated_rescaled_collection(synth_set):
    """Bodies stored in millimetres with y up and facing +x: the frame found places anny's
    bodies the same way, so the shape space need not learn two orientations."""
    R0 = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]])  # z up -> y, -y -> x
    assert np.isclose(np.linalg.det(R0), 1.0)
    shapes = []
    for p in sorted((synth_set / "off").glob("*.off"))[:4]:
        s = read_shape(p)
        s.V = 1000.0 * s.V @ R0.T
        shapes.append(s)
    bodies, body = synthetic_bodies(8, seed=1)
    frame = collection_frame(shapes, body.V_rest, bodies)
    assert np.allclose(frame["up"], R0 @ [0, 0, 1])  # snapped onto the axis
    assert 700 < frame["scale"] < 1400  # millimetres per metre, up to the builds' spread
    assert len(frame["headings"]) == 1  # the mild set faces one way (within 20 degrees)
    assert frame["headings"][0] @ (R0 @ [0, -1, 0]) > np.cos(np.radians(40))
    X = place(body.V_rest, frame, 0)  # the rest body placed stands on the inputs' up axis
    extent = np.ptp(X, axis=0)
    assert np.argmax(extent) == 1 and 800 < extent[1] < 2500


def test_fit_with_augmentation(synth_set, tmp_path):
    scans, extra = tmp_path / "scans", tmp_path / "mine"
    scans.mkdir()
    extra.mkdir()
    offs = sorted((synth_set / "off").glob("*.off"))
    for p in offs[:4]:
        shutil.copy(p, scans / p.name)
    for p in offs[4:6]:  # the user's own unlabelled shapes
        shutil.copy(p, extra / p.name)
    write_off(extra / "anny_000.off", *(lambda s: (s.V, s.F))(read_shape(offs[5])))
    out = tmp_path / "run"
    # stage II's extra hypotheses and the check of the maps are tested elsewhere
    cfg = tmp_path / "fast.toml"
    cfg.write_text('[stage2]\nhypotheses = "off"\n\n[maps]\ncheck_hubs = 0\n')
    args = ["fit", str(scans), "--out", str(out), "--profile", "tiny", "--workers", "1",
            "--config", str(cfg), "--augment", "1", "--augment-from", str(extra)]
    res = CliRunner().invoke(cli, args + ["--implicit-only"])  # stage III has its own tests
    assert res.exit_code == 0, res.output + str(res.exception)
    assert "learnt with 4 augmentation shapes" in res.output
    info = json.loads((out / "inputs.json").read_text())
    aug = [e["name"] for e in info["augment"]]
    # the user's own, named apart from the inputs even where a file name repeats one
    assert sorted(aug) == ["aug_000", "aug_anny_000", "aug_anny_004", "aug_anny_005"]
    assert info["augment_made"]["frame"]["up"] == [0.0, 0.0, 1.0]
    with np.load(out / "stage1" / "latents.npz") as z:
        assert list(z["names"]) == [p.stem for p in offs[:4]] + aug
    # outputs for the inputs only
    assert sorted(p.stem for p in (out / "maps").iterdir()) == [p.stem for p in offs[:4]]
    r2 = json.loads((out / "stage2" / "report.json").read_text())
    assert sorted(r2["shapes"]) == [p.stem for p in offs[:4]]
    assert json.loads((out / "report.json").read_text())["augmentation_shapes"] == 4
    # another augmentation on the same run is refused, not mixed in
    res = CliRunner().invoke(cli, args[:-3] + ["3"])
    assert res.exit_code != 0 and "[augment] n: 1 vs 3" in str(res.exception)
    # --force starts over: the old augmentation shapes go with the rest
    res = CliRunner().invoke(cli, args[:10] + ["--implicit-only", "--force"])
    assert res.exit_code == 0, res.output + str(res.exception)
    assert not (out / "augment").exists()
    assert "augment" not in json.loads((out / "inputs.json").read_text())
