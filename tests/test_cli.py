"""The command line's contract: help, version, exit codes, one-line errors, inspect."""

import subprocess
import sys

import numpy as np
from conftest import sphere

from gencorres.io import write_off


def run(*args):
    return subprocess.run([sys.executable, "-m", "gencorres", *args], capture_output=True,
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


def test_inspect_notes_what_the_fit_will_make_of_a_usable_file(tmp_path):
    """A mesh with a hole says so; a cloud of two bodies apart (its Poisson surface keeps
    the larger: the other's points are left off, as a cut-off limb's are) gets the share
    left off; a clean mesh and a whole cloud are plain "ok"."""
    V, F = sphere(1.0, 30)
    write_off(tmp_path / "whole.off", V, F)
    c = V[F].mean(1)
    write_off(tmp_path / "holed.off", V, F[c[:, 2] < 0.9])
    np.save(tmp_path / "cloud.npy", V)
    small = sphere(0.5, 15)[0] + np.array([4.0, 0.0, 0.0])
    np.save(tmp_path / "apart.npy", np.vstack([V, small]))
    r = run("inspect", str(tmp_path))
    assert r.returncode == 0, r.stdout + r.stderr
    lines = {ln.split()[0]: ln for ln in r.stdout.splitlines()}
    assert lines["whole.off"].endswith("ok") and lines["cloud.npy"].endswith("ok")
    assert lines["holed.off"].endswith("ok (0 handles, 1 hole)")
    import re

    share = 100 * len(small) / (len(V) + len(small))  # 19.5 %
    found = re.search(r"leaves (\d+) % of the points off", lines["apart.npy"])
    assert found and abs(int(found.group(1)) - share) <= 2, lines["apart.npy"]
    assert run("-q", "inspect", str(tmp_path)).stdout == ""


def test_failures_are_one_line_unless_debug(tmp_path):
    (tmp_path / "notarun").mkdir()
    r = run("eval", str(tmp_path / "notarun"), "--gt", str(tmp_path))
    assert r.returncode == 1
    assert "Traceback" not in r.stderr and "not a gencorres run" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    r = run("--debug", "eval", str(tmp_path / "notarun"), "--gt", str(tmp_path))
    assert r.returncode == 1 and "Traceback" in r.stderr


def test_a_missing_path_is_a_usage_error_for_every_command(tmp_path):
    missing = str(tmp_path / "missing")
    for args in (["inspect", missing], ["fit", missing, "--out", str(tmp_path / "r")],
                 ["eval", missing, "--gt", str(tmp_path)], ["show", missing, "--out", "x.png"],
                 ["match", "a", "b", "o.txt", "--model", missing]):
        r = run(*args)
        assert r.returncode == 2, (args, r.stderr)
        assert "missing" in r.stderr and "does not exist" in r.stderr, args


def test_eval_takes_a_run_folder_called_run_and_its_help_shows_the_run_options(tmp_path):
    (tmp_path / "run").mkdir()
    r = subprocess.run([sys.executable, "-m", "gencorres", "eval", "run", "--gt", "."],
                       capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert r.returncode == 1 and "run is not a gencorres run" in r.stderr, r.stderr
    r = run("eval", "--help")
    assert r.returncode == 0 and "--gt" in r.stdout and "faust" in r.stdout
    assert "__run__" not in r.stdout


def test_eval_and_show_on_an_unfinished_run_say_how_to_continue(tmp_path):
    from gencorres.io import read_shape
    from gencorres.run import Run

    V, F = sphere()
    write_off(tmp_path / "scans" / "a.off", V, F)
    write_off(tmp_path / "scans" / "b.off", V * 1.1, F)
    Run(tmp_path / "r").initialize([read_shape(tmp_path / "scans" / n) for n in ("a.off",
                                                                                  "b.off")])
    for args in (["eval", str(tmp_path / "r"), "--gt", str(tmp_path)],
                 ["show", str(tmp_path / "r"), "--out", str(tmp_path / "s.png")],
                 ["match", "a", "b", str(tmp_path / "o.txt"), "--model", str(tmp_path / "r")]):
        r = run(*args)
        assert r.returncode == 1, (args, r.stderr)
        assert "not finished" in r.stderr and "--resume" in r.stderr, r.stderr
        assert "Traceback" not in r.stderr


def test_quiet_prints_only_errors(tmp_path):
    V, F = sphere()
    write_off(tmp_path / "a.off", V, F)
    r = run("-q", "inspect", str(tmp_path))
    assert r.returncode == 0 and r.stdout == "" and r.stderr == ""
    (tmp_path / "bad.off").write_bytes(b"")
    r = run("-q", "inspect", str(tmp_path))
    assert r.returncode == 1 and "bad.off" in r.stdout and "a.off" not in r.stdout


def test_eval_names_on_stderr_the_shapes_whose_maps_disagree(capsys):
    from gencorres.cli import _print_score

    summary = {"mean_x100": 7.1, "median_x100": 3.0, "share_above_10": 0.12, "out": "ev",
               "refinement": {"pairs": 66, "zoomout_kept": 45, "consensus_paths": 9,
                              "consensus_moved": 0.41, "disagreeing": ["anny_007"],
                              "disagreement": {"anny_001": 0.040, "anny_007": 0.086,
                                               "anny_009": 0.046}}}
    _print_score(summary)
    out, err = capsys.readouterr()
    assert "consensus of 9 paths" in out and "anny_007" not in out
    assert "maps of 1 shape disagree" in err
    assert "anny_007: 0.086 of the diagonal (the collection's median 0.046)" in err
    del summary["refinement"]["disagreeing"]  # none named: no warning
    _print_score(summary)
    assert capsys.readouterr().err == ""
