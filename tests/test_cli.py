"""The command line's contract: help, version, exit codes, one-line errors, inspect."""

import subprocess
import sys

import numpy as np
from conftest import sphere

from gencorres_cli.io import write_off


def run(*args):
    return subprocess.run([sys.executable, "-m", "gencorres_cli", *args], capture_output=True,
                          text=True, timeout=300)


def test_help_version_and_usage_errors():
    r = run("--help")
    assert r.returncode == 0 and "inspect" in r.stdout and "synth" in r.stdout
    r = run("--version")
    assert r.returncode == 0 and "gencorres, version" in r.stdout
    r = run("no-such-command")
    assert r.returncode == 2 and "No such command" in r.stderr
    r = run("eval", "faust")
    assert r.returncode == 2


def test_inspect_names_each_bad_file_and_exits_1(tmp_path):
    V, F = sphere()
    write_off(tmp_path / "good.off", V, F)
    (tmp_path / "empty.off").write_bytes(b"")
    data = (tmp_path / "good.off").read_bytes()
    (tmp_path / "cut.off").write_bytes(data[: len(data) // 3])
    np.save(tmp_path / "nan.npy", np.full((500, 3), np.nan))
    r = run("inspect", str(tmp_path))
    assert r.returncode == 1
    lines = {ln.split()[0]: ln for ln in r.stdout.splitlines()}
    assert "ok" in lines["good.off"] and "mesh" in lines["good.off"]
    assert "empty" in lines["empty.off"]
    assert "truncated" in lines["cut.off"]
    assert "NaN" in lines["nan.npy"]
    assert "Traceback" not in r.stderr
    assert r.stderr.strip().startswith("gencorres: error: 3 unusable")


def test_inspect_good_folder_exits_0(tmp_path):
    V, F = sphere()
    write_off(tmp_path / "a.off", V, F)
    np.save(tmp_path / "b.npy", V)
    r = run("inspect", str(tmp_path))
    assert r.returncode == 0, r.stdout + r.stderr
    assert "points" in r.stdout and "mesh" in r.stdout


def test_failures_are_one_line_unless_debug(tmp_path):
    r = run("inspect", str(tmp_path / "missing"))
    assert r.returncode == 1
    assert "Traceback" not in r.stderr and "missing" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    r = run("--debug", "inspect", str(tmp_path / "missing"))
    assert r.returncode == 1 and "Traceback" in r.stderr
