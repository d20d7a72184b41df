"""Fault injection: `gencorres fit` killed with SIGKILL at random moments of every stage,
resumed each time, must end with every file whole and the same results as a run that was
never interrupted (same seed, same configuration: exactly, on CPU)."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from gencorres.io import read_map, read_shape


def _fit(scans, run, timeout=None):
    cmd = [sys.executable, "-m", "gencorres", "-q", "fit", str(scans), "--out", str(run),
           "--profile", "tiny", "--workers", "1", "--resume"]
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)


def _check_whole(run):
    """Every file the run holds parses; no temporary file is left that looks final."""
    for p in run.rglob("*"):
        if not p.is_file() or p.name == ".lock":
            continue
        assert ".part" not in p.name or p.name.startswith("."), p
        if p.name.startswith("."):
            continue  # a temporary of a killed write: never read, replaced on resume
        if p.suffix == ".json":
            json.loads(p.read_text())
        elif p.suffix == ".npz":
            with np.load(p) as z:
                [z[k] for k in z.files]
        elif p.suffix == ".ply":
            read_shape(p)
        elif p.suffix == ".pt":
            import torch

            torch.load(p, weights_only=False)


def _stage_of(run):
    """The stage a killed fit was in, from the markers each stage writes when it is done."""
    if not (run / "inputs.json").is_file():
        return "start"
    if not (run / "stage1" / "done.json").is_file():
        return "I"
    if not (run / "stage2" / "report.json").is_file():
        return "II"
    if not (run / "stage3" / "done.json").is_file():
        return "III"
    return "outputs"


@pytest.fixture(scope="module")
def scans(ellipsoid_scans):
    return ellipsoid_scans


STAGES = ["start", "I", "II", "III", "outputs"]
TARGETS = ["I"] * 4 + ["II"] * 3 + ["III"] * 5  # where the kills land: 12 tries


def _newest_write(folder) -> float:
    times = [p.stat().st_mtime for p in folder.rglob("*") if p.is_file()] if folder.is_dir() \
        else []
    return max(times, default=0.0)


def _kill_in(run, p, target, rng) -> bool:
    """SIGKILL the fit ``p`` at a random moment while it is in stage ``target``, once it
    has written something of that stage (so every kill follows progress). False if the fit
    ended first."""
    t0 = time.time()
    folder = run / {"I": "stage1", "II": "stage2", "III": "stage3"}[target]
    while p.poll() is None:
        if _stage_of(run) == target and _newest_write(folder) > t0:
            time.sleep(float(rng.uniform(0.0, 0.2)))
            if _stage_of(run) != target:
                continue
            p.send_signal(signal.SIGKILL)
            p.wait()
            return True
        time.sleep(0.02)
    return False


def test_killed_fits_resume_to_the_uninterrupted_result(scans, tmp_path):
    ref = tmp_path / "ref"
    p = _fit(scans, ref)
    out, _ = p.communicate(timeout=600)
    assert p.returncode == 0, out.decode()
    run = tmp_path / "killed"
    rng = np.random.default_rng(0)
    hit = dict.fromkeys(STAGES, 0)
    for target in TARGETS:
        if STAGES.index(_stage_of(run)) > STAGES.index(target):
            continue  # the run is past that stage already
        p = _fit(scans, run)
        if _kill_in(run, p, target, rng):
            hit[target] += 1
            _check_whole(run)
        else:
            assert p.returncode == 0, p.stdout.read().decode()
    p = _fit(scans, run)
    out, _ = p.communicate(timeout=600)
    assert p.returncode == 0, out.decode()
    _check_whole(run)
    for n in (f"e{k}" for k in range(4)):
        assert np.array_equal(read_map(ref / "maps" / f"{n}.txt"),
                              read_map(run / "maps" / f"{n}.txt")), n
        assert np.array_equal(read_shape(ref / "shapes" / f"{n}.ply").V,
                              read_shape(run / "shapes" / f"{n}.ply").V), n
    assert not (run / ".lock").exists()
    kills = sum(hit.values())
    print(f"fault injection: {kills} kills (by stage: {hit}); resumed to the uninterrupted "
          "run's maps and shapes")
    assert hit["I"] and hit["II"] and hit["III"] and kills >= 10, hit


@pytest.mark.parametrize("err", [(28, "No space left on device"), (13, "Permission denied")])
def test_a_failing_disk_stops_cleanly_and_the_run_resumes(scans, tmp_path, monkeypatch, err,
                                                          capsys):
    import errno

    from click.testing import CliRunner

    from gencorres import fsutil
    from gencorres.cli import cli, main

    run = tmp_path / "run"
    real = fsutil.os.replace
    calls = {"n": 0}

    def failing_replace(src, dst):
        calls["n"] += 1
        if calls["n"] > 12:  # somewhere inside stage I's files
            raise OSError(err[0], err[1])
        return real(src, dst)

    monkeypatch.setattr(fsutil.os, "replace", failing_replace)
    args = ["fit", str(scans), "--out", str(run), "--profile", "tiny", "--workers", "1"]
    with pytest.raises(SystemExit) as exc:
        main(["-q", *args])
    assert exc.value.code == 1
    msg = capsys.readouterr().err
    assert "cannot write" in msg and err[1] in msg and "Traceback" not in msg, msg
    monkeypatch.setattr(fsutil.os, "replace", real)
    assert err[0] in (errno.ENOSPC, errno.EACCES)
    _check_whole(run)
    assert not [p for p in run.rglob(".*.part*")]  # the failed temporary was removed
    if err[0] != errno.ENOSPC:
        return  # the resume is the same for both errors (and a whole fit): once is enough
    res = CliRunner().invoke(cli, ["-q", *args, "--resume"])
    assert res.exit_code == 0, res.output
    assert len(list((run / "maps").glob("*.txt"))) == 4


def _processes_with(marker: str) -> list[int]:
    """Pids of live processes whose environment holds ``marker`` (Linux /proc)."""
    from pathlib import Path

    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if marker.encode() in (d / "environ").read_bytes():
                    stat = (d / "stat").read_text()
                    if stat.split(")")[-1].split()[0] != "Z":  # not a zombie
                        out.append(int(d.name))
            except OSError:
                continue
    return out


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux")
def test_a_killed_fit_leaves_no_stage_II_workers_behind(scans, tmp_path):
    import uuid

    run = tmp_path / "run"
    marker = f"GENCORRES_TEST_{uuid.uuid4().hex}"
    cmd = [sys.executable, "-m", "gencorres", "-q", "fit", str(scans), "--out", str(run),
           "--profile", "tiny", "--workers", "2"]
    env = dict(os.environ, OMP_NUM_THREADS="1", **{marker: "1"})
    p = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t0 = time.time()
    while p.poll() is None and len(_processes_with(marker)) < 3 and time.time() - t0 < 300:
        time.sleep(0.05)  # wait for the fit and its two stage II workers
    assert p.poll() is None, "the fit ended before stage II's workers were seen"
    p.send_signal(signal.SIGKILL)
    p.wait()
    t0 = time.time()
    while _processes_with(marker) and time.time() - t0 < 10:
        time.sleep(0.1)
    assert _processes_with(marker) == []


def _continue_command(stderr: str) -> list[str]:
    """The command an interrupted gencorres printed to continue, ready to run."""
    import shlex

    line = next(ln for ln in stderr.splitlines() if "to continue:" in ln)
    cmd = shlex.split(line.split("to continue:", 1)[1])
    assert cmd[0] == "gencorres" and "--resume" in cmd, line
    return [sys.executable, "-m", "gencorres", *cmd[1:]]


def _wait_for(cond, p, timeout=300):
    t0 = time.time()
    while not cond() and p.poll() is None and time.time() - t0 < timeout:
        time.sleep(0.02)
    assert p.poll() is None, "the command ended before the signal could be sent"


def test_sigterm_in_stage_I_saves_a_checkpoint_and_the_printed_command_continues(scans,
                                                                                 tmp_path):
    import torch

    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    args = ["-q", "implicit", str(scans), "--profile", "tiny", "--epochs", "120"]
    ref = tmp_path / "ref"
    r = subprocess.run([sys.executable, "-m", "gencorres", *args, "--out", str(ref)],
                       env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    run = tmp_path / "run"
    p = subprocess.Popen([sys.executable, "-m", "gencorres", *args, "--out", str(run)],
                         env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    samples = run / "stage1" / "samples"
    _wait_for(lambda: samples.is_dir() and len(list(samples.glob("*.npz"))) == 4, p)
    time.sleep(1.0)  # into the training loop
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 130, err
    assert "stage I stopped after epoch" in err and "Traceback" not in err, err
    state = torch.load(run / "stage1" / "checkpoint.pt", weights_only=False)
    assert 0 < state["epoch"] < 120  # saved where it stopped, not at the last epoch
    assert not (run / ".lock").exists()
    r = subprocess.run(_continue_command(err), env=env, capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr
    a = torch.load(ref / "stage1" / "checkpoint.pt", weights_only=False)["model"]
    b = torch.load(run / "stage1" / "checkpoint.pt", weights_only=False)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a), "the resumed run is not the same run"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_sigterm_in_stage_II_stops_the_workers_and_the_fit_continues(scans, tmp_path):
    import uuid

    run = tmp_path / "run"
    marker = f"GENCORRES_TEST_{uuid.uuid4().hex}"
    env = dict(os.environ, OMP_NUM_THREADS="1", **{marker: "1"})
    cmd = [sys.executable, "-m", "gencorres", "fit", str(scans), "--out", str(run),
           "--profile", "tiny", "--workers", "2"]
    p = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
    _wait_for(lambda: len(_processes_with(marker)) >= 3, p)  # the fit and its two workers
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 130, err
    assert "stage II stopped" in err and "Traceback" not in err, err
    t0 = time.time()
    while _processes_with(marker) and time.time() - t0 < 10:
        time.sleep(0.1)
    assert _processes_with(marker) == []
    assert not (run / ".lock").exists()
    r = subprocess.run(_continue_command(err), env=env, capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr
    assert len(list((run / "maps").glob("*.txt"))) == 4
