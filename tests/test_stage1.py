"""Stage I end to end on tiny data: train, resume, skip empty latents, interpolate."""

import csv
import json

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import sphere

from gencorres.cli import cli
from gencorres.io import write_off


@pytest.fixture(scope="module")
def ellipsoids(tmp_path_factory):
    """Four ellipsoids of different proportions (meshes in arbitrary units)."""
    d = tmp_path_factory.mktemp("ellipsoids")
    V, F = sphere(resolution=16)
    for k, axes in enumerate([(1, 1, 1), (1.4, 1, 0.8), (0.8, 1.2, 1.3), (1.2, 0.7, 1)]):
        write_off(d / f"e{k}.off", V * np.array(axes) * 30.0 + 5.0, F)
    return d


def invoke(*args):
    res = CliRunner().invoke(cli, [str(a) for a in args], catch_exceptions=False)
    return res


def test_implicit_trains_and_reports(ellipsoids, tmp_path):
    run = tmp_path / "run"
    res = invoke("-q", "implicit", ellipsoids, "--out", run, "--profile", "tiny")
    assert res.exit_code == 0, res.output
    st = run / "stage1"
    for f in ("checkpoint.pt", "loss.csv", "latents.npz", "report.json", "done.json"):
        assert (st / f).is_file(), f
    rows = list(csv.DictReader(open(st / "loss.csv")))
    assert len(rows) == 6 and float(rows[-1]["loss"]) < float(rows[0]["loss"])
    assert any(r["r_geo"] for r in rows) and any(r["r_cyc"] for r in rows)
    report = json.loads((st / "report.json").read_text())
    assert report["shapes"] == 4
    assert "profile = \"tiny\"" in (run / "config.toml").read_text()
    # a finished stage is skipped
    res = invoke("implicit", ellipsoids, "--out", run, "--profile", "tiny")
    assert res.exit_code == 0 and "already done" in res.output
    # resumed with nothing left to train: the same model, the same id (the stages made
    # from it stay current: Run.stale)
    done = json.loads((st / "done.json").read_text())
    res = invoke("-q", "implicit", ellipsoids, "--out", run, "--profile", "tiny", "--resume")
    assert res.exit_code == 0, res.output
    assert json.loads((st / "done.json").read_text())["id"] == done["id"]
    # interpolation writes meshes and one strip
    res = invoke("-q", "interpolate", run, "e0", "e1", "--steps", "3", "--out", tmp_path / "i")
    assert res.exit_code == 0, res.output
    assert (tmp_path / "i" / "strip.png").read_bytes()[:4] == b"\x89PNG"
    assert len(list((tmp_path / "i").glob("interp_*.ply"))) >= 1


def test_resume_gives_the_uninterrupted_result(ellipsoids, tmp_path, monkeypatch):
    """A run killed after its epoch-2 checkpoint, resumed, ends with the same weights."""
    import shutil

    import torch

    from gencorres import stage1

    saved = []
    real_save = stage1.save_checkpoint

    def save_and_keep(path, state, *rngs):  # keep a copy of the epoch-2 checkpoint
        real_save(path, state, *rngs)
        if state["epoch"] == 2:
            shutil.copy(path, tmp_path / "epoch2.pt")
            saved.append(2)

    monkeypatch.setattr(stage1, "save_checkpoint", save_and_keep)
    full = tmp_path / "full"
    assert invoke("-q", "implicit", ellipsoids, "--out", full, "--profile", "tiny",
                  "--epochs", "4").exit_code == 0
    assert saved
    cut = tmp_path / "cut"
    shutil.copytree(full, cut)
    for f in ("done.json", "report.json", "latents.npz"):
        (cut / "stage1" / f).unlink()
    shutil.copy(tmp_path / "epoch2.pt", cut / "stage1" / "checkpoint.pt")
    res = CliRunner().invoke(cli, ["-q", "implicit", str(ellipsoids), "--out", str(cut),
                                   "--profile", "tiny", "--epochs", "4"])
    assert res.exit_code == 1 and "--resume" in str(res.exception)  # never overwritten
    res = invoke("-q", "implicit", ellipsoids, "--out", cut, "--profile", "tiny",
                 "--epochs", "4", "--resume")
    assert res.exit_code == 0, res.output
    a = torch.load(full / "stage1" / "checkpoint.pt", weights_only=False)["model"]
    b = torch.load(cut / "stage1" / "checkpoint.pt", weights_only=False)["model"]
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert (full / "stage1" / "loss.csv").read_text().splitlines()[1:] and [
        r.split(",")[:6] for r in (full / "stage1" / "loss.csv").read_text().splitlines()] == [
        r.split(",")[:6] for r in (cut / "stage1" / "loss.csv").read_text().splitlines()]


def test_a_latent_without_surface_does_not_crash(ellipsoids, tmp_path, monkeypatch):
    import gencorres.models.meshing

    monkeypatch.setattr(gencorres.models.meshing, "extract_surface", lambda *a, **k: None)
    res = invoke("-q", "implicit", ellipsoids, "--out", tmp_path / "run", "--profile", "tiny",
                 "--epochs", "3")
    assert res.exit_code == 0, res.output
    rows = list(csv.DictReader(open(tmp_path / "run" / "stage1" / "loss.csv")))
    assert sum(int(r["reg_skipped"]) for r in rows) > 0
    assert not any(r["r_geo"] for r in rows)


def test_bad_inputs_stop_before_training(tmp_path, ellipsoids):
    bad = tmp_path / "bad"
    bad.mkdir()
    for p in ellipsoids.iterdir():
        (bad / p.name).write_bytes(p.read_bytes())
    (bad / "broken.off").write_text("OFF\n10 10 0\n1 2 3\n")
    res = CliRunner().invoke(cli, ["implicit", str(bad), "--out", str(tmp_path / "run"),
                                   "--profile", "tiny"])
    assert res.exit_code == 1
    assert "broken.off" in str(res.exception)
    assert not (tmp_path / "run" / "stage1").exists()


def test_learning_rate_holds_then_decays_to_its_final_fraction():
    from gencorres.stage1 import learning_rate

    c = {"lr": 1e-3, "epochs": 100, "lr_decay_start": 0.6, "lr_final": 0.1}
    lrs = np.array([learning_rate(c, e) for e in range(100)])
    assert (lrs[:60] == 1e-3).all()
    assert np.isclose(lrs[-1], 1e-4) and (np.diff(lrs[60:]) < 0).all()
    assert learning_rate({**c, "lr_final": 1.0}, 99) == 1e-3


def test_a_scan_with_holes_trains_on_the_surface_through_its_holes():
    """stage1.sald_target: a sphere with a cap cut off gives SALD distances to a closed
    surface (``[stage1] holes = "close"``): a query at the hole's centre lies on it, where
    the open scan ("keep") puts it 0.5 from the rim. A mesh without holes and a point cloud
    without Poisson are taken as they are."""
    from gencorres.geometry.mesh import rim
    from gencorres.models.sampling import mesh_distance
    from gencorres.stage1 import sald_target

    V, F = sphere(1.0, 40)
    F_open = F[V[F].mean(1)[:, 2] < 0.85]  # a cap of radius ~0.5 cut off at the top
    q = np.array([[0.0, 0.0, 0.98]])  # near the missing cap's centre
    from gencorres import config

    assert config.resolve("quick")["stage1"]["holes"] == "close"  # the default
    W, G, N = sald_target(V, F_open, None)
    assert N is None and not rim(len(W), G).any()
    assert mesh_distance(W, G, q)[0][0] < 0.05
    W, G, _ = sald_target(V, F_open, None, close_holes=False)
    assert G is F_open and mesh_distance(W, G, q)[0][0] > 0.4
    W, G, _ = sald_target(V, F, None)
    assert W is V and G is F  # nothing to close
    P = V + 0.0
    assert sald_target(P, None, V, on_poisson=False)[0] is P


def test_a_bad_holes_value_is_refused_before_any_work(ellipsoids, tmp_path):
    """A value outside a key's words (config.CHOICES) is refused when the configuration is
    read, naming the file: before the alignment and stage I, not after them."""
    bad = tmp_path / "bad.toml"
    bad.write_text('[stage1]\nholes = "fill"\n')
    res = CliRunner().invoke(cli, ["implicit", str(ellipsoids), "--out", str(tmp_path / "r"),
                                   "--profile", "tiny", "--config", str(bad)])
    msg = str(res.exception)  # the file, the key, the words it takes
    assert res.exit_code != 0
    assert "bad.toml: [stage1] holes = 'fill': choose 'close' or 'keep'" in msg
    assert not (tmp_path / "r" / "inputs.json").exists()  # refused before the alignment
