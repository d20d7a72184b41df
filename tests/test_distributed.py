"""Several processes (torchrun, gloo on this CPU) compute what one process computes: stage I
and stage III take the same steps as one process with the whole batch (and, for stage I,
the same number of regularizer latents), stage II writes the same fits; a relaunch with
another number of processes is refused in one line."""

import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch

pytestmark = pytest.mark.skipif(not torch.distributed.is_available(),
                                reason="torch.distributed is not available")
ENV = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")


def gencorres(*args, ranks: int = 1, check: bool = True):
    launcher = [sys.executable, "-m", "gencorres"] if ranks == 1 else [
        sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node",
        str(ranks), "-m", "gencorres"]
    r = subprocess.run([*launcher, "-q", *map(str, args)], env=ENV, capture_output=True,
                       text=True, timeout=600)
    if check:
        assert r.returncode == 0, r.stdout + r.stderr
    return r


def _weights(path, key):
    return torch.load(path, weights_only=False)[key]


def _assert_close(a: dict, b: dict, what: str):
    assert a.keys() == b.keys()
    worst = max(float((a[k] - b[k]).abs().max()) for k in a)
    assert worst < 1e-4, f"{what}: largest weight difference {worst:.2e}"


@pytest.fixture(scope="module")
def scans(ellipsoid_scans):
    return ellipsoid_scans


def test_two_ranks_compute_what_one_process_computes(scans, tmp_path):
    # stage I: 2 ranks x 1 regularizer latent against 1 process x 2 latents, the cap on
    # outlying regularizer values at work (a window of 2: half of them are capped)
    cap = "[stage1]\nreg_cap = 1.0\nreg_window = 2\n"
    (tmp_path / "two_latents.toml").write_text(cap + "reg_latents = 2\n")
    (tmp_path / "cap.toml").write_text(cap)
    one, two = tmp_path / "one", tmp_path / "two"
    gencorres("implicit", scans, "--out", one, "--profile", "tiny", "--config",
              tmp_path / "two_latents.toml")
    gencorres("implicit", scans, "--out", two, "--profile", "tiny", "--config",
              tmp_path / "cap.toml", ranks=2)
    import csv

    capped = [int(r["reg_capped"]) for r in csv.DictReader(open(two / "stage1" / "loss.csv"))]
    assert sum(capped) > 0, capped
    _assert_close(_weights(one / "stage1" / "checkpoint.pt", "model"),
                  _weights(two / "stage1" / "checkpoint.pt", "model"), "stage I")
    assert _weights(two / "stage1" / "checkpoint.pt", "world_size") == 2
    # stage II: the same stage I, fitted by 1 and by 2 processes: the same fits
    a, b = tmp_path / "a", tmp_path / "b"
    shutil.copytree(one, a)
    shutil.copytree(one, b)
    gencorres("register", a, "--workers", "1")
    gencorres("register", b, "--workers", "1", ranks=2)
    for k in range(4):
        with np.load(a / "stage2" / "fits" / f"e{k}.npz") as fa, \
                np.load(b / "stage2" / "fits" / f"e{k}.npz") as fb:
            assert np.array_equal(fa["X"], fb["X"]), k
    assert (a / "stage2" / "report.json").read_text() != ""
    # stage III: the same stage II, 1 and 2 processes: the same steps (a few of each
    # phase: r_d's finite differences amplify float rounding over many epochs)
    for run in (a, b):
        cfg = (run / "config.toml").read_text()
        cfg = cfg.replace("regress_epochs = 40", "regress_epochs = 6").replace(
            "refine_epochs = 20", "refine_epochs = 4")
        (run / "config.toml").write_text(cfg)
    gencorres("refine", a)
    gencorres("refine", b, ranks=2)
    from gencorres.io import read_shape

    la = list(csv.DictReader(open(a / "stage3" / "loss.csv")))
    lb = list(csv.DictReader(open(b / "stage3" / "loss.csv")))
    assert len(la) == len(lb) == 10
    for ra, rb in zip(la, lb, strict=True):  # every epoch's losses, to float rounding,
        # which r_d's finite differences amplify: on the aligned ellipsoids the fit terms
        # agree to 1e-4 and r_d (so the total) to 2e-3 by the last refine epoch
        for k, rel in (("fit", 1e-3), ("loss", 1e-2), ("r_d", 1e-2)):
            assert float(rb[k]) == pytest.approx(float(ra[k]), rel=rel, abs=1e-9), (ra, rb)
    for k in range(4):  # and the generated shapes (Adam turns rounding on near-zero
        ya = read_shape(a / "stage3" / "shapes" / f"e{k}.ply").V  # gradients into steps
        yb = read_shape(b / "stage3" / "shapes" / f"e{k}.ply").V  # of lr in some weights)
        # (1.2e-3 of the size apart on the aligned ellipsoids, under 1e-3 before them)
        assert np.abs(ya - yb).max() < 3e-3 * np.ptp(ya, axis=0).max(), k
    # a checkpoint of 2 processes is not continued by 1
    (two / "stage1" / "done.json").unlink()
    r = gencorres("implicit", scans, "--out", two, "--profile", "tiny", "--resume",
                  check=False)
    assert r.returncode == 1, r.stderr
    assert "written by 2 process(es)" in r.stderr and "Traceback" not in r.stderr


def test_a_stopped_two_rank_run_resumes_to_the_uninterrupted_weights(scans, tmp_path):
    import signal
    import time

    args = ["implicit", scans, "--profile", "tiny", "--epochs", "120"]
    ref = tmp_path / "ref"
    gencorres(*args, "--out", ref, ranks=2)
    run = tmp_path / "run"
    launcher = [sys.executable, "-m", "torch.distributed.run", "--standalone",
                "--nproc-per-node", "2", "-m", "gencorres", "-q"]
    p = subprocess.Popen([*launcher, *map(str, args), "--out", str(run)], env=ENV,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    samples = run / "stage1" / "samples"
    t0 = time.time()
    while p.poll() is None and time.time() - t0 < 300 and not (
            samples.is_dir() and len(list(samples.glob("*.npz"))) == 4):
        time.sleep(0.05)
    time.sleep(2.0)  # into the training loop
    assert p.poll() is None, "the run ended before it could be stopped"
    p.send_signal(signal.SIGTERM)  # torchrun passes it on to both ranks
    _, err = p.communicate(timeout=120)
    assert p.returncode != 0
    assert "stage I stopped after epoch" in err, err[-2000:]
    state = torch.load(run / "stage1" / "checkpoint.pt", weights_only=False)
    assert 0 < state["epoch"] < 120 and state["world_size"] == 2
    gencorres(*args, "--out", run, "--resume", ranks=2)
    a = _weights(ref / "stage1" / "checkpoint.pt", "model")
    b = _weights(run / "stage1" / "checkpoint.pt", "model")
    assert all(torch.equal(a[k], b[k]) for k in a), "the resumed 2-rank run is another run"
