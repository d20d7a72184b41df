"""How gencorres scales with the number of shapes and of processes (torchrun, gloo on CPU).

    python benchmarks/bench_scale.py OUT [--sizes 24,100,400] [--procs 1,2] [--vertices 1500]

For each collection size S (synthetic humans, `gencorres synth --n S`, made once in OUT) and
each process count P: stage I with the tiny profile for 2 epochs (seconds per epoch from
loss.csv, the regularizers on at every step: P processes evaluate P latents per step), then,
up to --stage2-upto shapes, stage II on a copy of the one-process stage I run, so that
every P fits the same shapes the same way (seconds per shape, wall clock over all shapes,
torchrun's start included), and the peak resident memory of all processes together. Prints a
Markdown table and a projection to 1000 shapes (stage I time per epoch and stage II time
grow linearly in S; P processes divide both), and writes OUT/scale.json.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import subprocess
import sys
import time
import uuid
from pathlib import Path


def _rss_mb(marker: bytes) -> float:
    """Total resident memory (MB) of the live processes whose environment holds marker."""
    total = 0
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if marker in (d / "environ").read_bytes():
                    total += int((d / "statm").read_text().split()[1]) * os.sysconf(
                        "SC_PAGE_SIZE")
            except (OSError, ValueError, IndexError):
                continue
    return total / 2**20


def run(cmd: list[str], procs: int) -> tuple[float, float]:
    """Run a gencorres command with P processes: (wall seconds, peak total resident memory
    in MB of all its processes, sampled every 0.2 s)."""
    launcher = [sys.executable, "-m", "gencorres"] if procs == 1 else [
        sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node",
        str(procs), "-m", "gencorres"]
    marker = f"GENCORRES_BENCH_{uuid.uuid4().hex}"
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", **{marker: "1"})
    t0 = time.perf_counter()
    p = subprocess.Popen([*launcher, "-q", *cmd], env=env, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    peak = 0.0
    while p.poll() is None:
        peak = max(peak, _rss_mb(marker.encode()))
        time.sleep(0.2)
    wall = time.perf_counter() - t0
    _, err = p.communicate()
    if p.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{err[-3000:]}")
    return wall, peak


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--sizes", default="24,100,400")
    ap.add_argument("--procs", default="1,2")
    ap.add_argument("--vertices", type=int, default=1500)
    ap.add_argument("--stage2-upto", type=int, default=100,
                    help="measure stage II only up to this many shapes (its fits are "
                         "independent, so its time per shape does not depend on S)")
    args = ap.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]
    procs = [int(p) for p in args.procs.split(",")]
    rows = []
    for S in sizes:
        data = args.out / f"data_{S}"
        subprocess.run([sys.executable, "-m", "gencorres", "-q", "synth", str(data), "--n",
                        str(S), "--seed", "0", "--vertices", str(args.vertices)], check=True)
        for P in procs:
            runs = args.out / f"run_{S}_{P}"
            _, peak1 = run(["implicit", str(data / "off"), "--out", str(runs), "--profile",
                            "tiny", "--epochs", "2", "--force"], P)
            log = list(csv.DictReader(open(runs / "stage1" / "loss.csv")))
            per_epoch = float(log[-1]["seconds"]) - float(log[-2]["seconds"])
            wall2, peak2 = float("nan"), 0.0
            if S <= args.stage2_upto:  # the same stage I (one process's) for every P
                reg = args.out / f"register_{S}_{P}"
                shutil.rmtree(reg, ignore_errors=True)
                shutil.copytree(args.out / f"run_{S}_{procs[0]}", reg,
                                ignore=shutil.ignore_patterns("stage2", ".lock"))
                wall2, peak2 = run(["register", str(reg), "--workers", "1"], P)
            rows.append({"shapes": S, "processes": P, "reg_latents_per_step": P,
                         "stage1_s_per_epoch": per_epoch, "stage2_s_per_shape": wall2 / S,
                         "peak_mb": max(peak1, peak2)})
            print(json.dumps(rows[-1]), flush=True)
    (args.out / "scale.json").write_text(json.dumps(rows, indent=1))
    print("\n| shapes | processes | regularizer latents per step | stage I s/epoch | "
          "stage II s/shape | peak MB (all processes) |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['shapes']} | {r['processes']} | {r['reg_latents_per_step']} | "
              f"{r['stage1_s_per_epoch']:.2f} | {r['stage2_s_per_shape']:.2f} | "
              f"{r['peak_mb']:.0f} |")
    big = max(sizes)
    s2 = max(S for S in sizes if S <= args.stage2_upto)
    print(f"\nprojected to 1000 shapes (linear in S: stage I from {big}, stage II from {s2}):")
    for P in procs:
        r1 = next(r for r in rows if r["shapes"] == big and r["processes"] == P)
        r2 = next(r for r in rows if r["shapes"] == s2 and r["processes"] == P)
        print(f"  {P} process(es): stage I {1000 / big * r1['stage1_s_per_epoch']:.0f} "
              f"s/epoch, stage II {1000 * r2['stage2_s_per_shape'] / 60:.0f} min")


if __name__ == "__main__":
    main()
