"""Run the baseline correspondence methods on a FAUST_r-layout collection and score them.

    python benchmarks/run_baselines.py DATA --out OUT [--methods rigid,zoomout,nricp]
        [--shapes SPEC] [--pairs 190] [--geodesics heat] [--jobs 1] [--threads 1]
        [--inputs DIR] [--extra NAME=MAPDIR ...]

``--inputs DIR``: the methods get the shapes of DIR (by name: point clouds, say, such as
``conditions.py``'s ``points/points``) instead of the ground truth's meshes, which still
score the maps; each must have its mesh's vertex count (a vertex-only cloud of it).
``zoomout_poisson`` takes clouds; the other methods need meshes.

For every method and every pair (Y, X) of ``make_pairs`` the map Y -> X is written to
OUT/<method>/Y__X.txt (one 0-based vertex of X per vertex of Y). Pairs whose file exists
are skipped, so a rerun resumes. Each method runs in fresh child processes (``--jobs``, at
most 2), which time every pair and report their own peak resident memory; the timings are
kept in OUT/<method>/timings.json. BLAS/OpenMP are limited to ``--threads`` per child: on
our 2-core machine multithreaded OpenBLAS made ARPACK (the Laplacian spectrum of zoomout)
15-30x slower. ``--jobs 2`` gave no throughput there (two busy processes each ran at half
speed) and doubled every per-pair time, hence the default of 1.

Scoring follows eval.protocol: the geodesic rows of each target shape are computed once
for all methods together. An "oracle" row scores the map that the .vts ground truth itself
implies (``ground_truth_map``): the floor of the protocol. Written: OUT/baselines.md (the
table), OUT/baselines.json (everything, per pair too) and OUT/curves.png (cumulative curves).
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import resource
import sys
import time
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script from a checkout
    sys.path.insert(0, str(ROOT))

from benchmarks.baselines import IMPORTS, METHODS  # noqa: E402
from gencorres.dataset import (  # noqa: E402
    gt_names,
    load_gt,
    load_maps,
    map_path,
    read_meta,
    unit_to_cm,
)
from gencorres.errors import GencorresError  # noqa: E402
from gencorres.eval.protocol import (  # noqa: E402
    ground_truth_map,
    make_pairs,
    score_pairs,
    select_shapes,
    summarize,
)
from gencorres.eval.report import curve_png  # noqa: E402
from gencorres.fsutil import atomic_path, write_json, write_text  # noqa: E402
from gencorres.geometry.geodesic import METHODS as GEODESICS  # noqa: E402
from gencorres.io import write_map  # noqa: E402

THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
THRESHOLD = 10.0  # x100 units: the "% points > 10" column
ORACLE = "oracle"


def pair_key(pair) -> str:
    return f"{pair[0]}__{pair[1]}"


# --------------------------------------------------------------------------- child process

def _rss_mb() -> float:
    """Current resident memory of this process in MB (Linux /proc)."""
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def method_inputs(data, names: list, inputs=None) -> dict:
    """name -> (V, F) as the methods get them: the ground truth's meshes, or the shapes of
    the folder ``inputs`` (F None for a point cloud), each with its mesh's vertex count."""
    meshes, _ = load_gt(data, names)
    if inputs is None:
        return meshes
    from gencorres.io import SHAPE_EXTS, read_shape

    out = {}
    for n in names:
        files = sorted(p for p in Path(inputs).glob(f"{n}.*") if p.suffix.lower() in SHAPE_EXTS)
        if not files:
            raise GencorresError(f"{Path(inputs) / n}.*: missing (--inputs)")
        s = read_shape(files[0])
        if len(s.V) != len(meshes[n][0]):
            raise GencorresError(f"{files[0]}: {len(s.V)} points, its mesh has "
                                 f"{len(meshes[n][0])} vertices (--inputs must index them)")
        out[n] = (s.V, s.F)
    return out


def run_shard(method: str, data: str, pairs: list, outdir: str, inputs=None) -> dict:
    """Child process: compute, time and write the map of every pair of a shard.

    Returns dict(seconds={"Y__X": s}, failed={"Y__X": message}, peak_mb=peak RSS of this
    process, base_mb=RSS after loading the meshes and importing the method's modules)."""
    for mod in IMPORTS[method]:  # keep import time out of the first pair's timing
        importlib.import_module(mod)
    fn = METHODS[method]
    names = sorted({n for p in pairs for n in p})
    meshes = method_inputs(data, names, inputs)
    base_mb = _rss_mb()
    seconds, failed = {}, {}
    for (Y, X) in pairs:
        (VY, FY), (VX, FX) = meshes[Y], meshes[X]
        try:
            t0 = time.perf_counter()
            pred = fn(VY, FY, VX, FX)  # (n_Y,) int64
            dt = time.perf_counter() - t0
            if pred.shape != (len(VY),) or pred.min() < 0 or pred.max() >= len(VX):
                raise ValueError(f"bad map: shape {pred.shape}, range {pred.min()}..{pred.max()}"
                                 f" for {len(VY)} -> {len(VX)} vertices")
        except Exception as exc:  # noqa: BLE001 - one failed pair must not lose the others
            failed[pair_key((Y, X))] = f"{type(exc).__name__}: {exc}"
            traceback.print_exc()
            continue
        write_map(Path(outdir) / f"{pair_key((Y, X))}.txt", pred)
        seconds[pair_key((Y, X))] = dt
        print(f"  {method} {Y} -> {X}: {dt:.2f} s", file=sys.stderr, flush=True)
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KB on Linux
    return {"seconds": seconds, "failed": failed, "peak_mb": peak_mb, "base_mb": base_mb}


# --------------------------------------------------------------------------- parent

def run_method(method: str, data, pairs: list, outdir: Path, jobs: int, threads: int,
               inputs=None) -> dict:
    """Compute the missing maps of one method in ``jobs`` fresh child processes and merge
    the timings into outdir/timings.json. Returns its content: dict(seconds={"Y__X": s},
    peak_mb, base_mb, failed={"Y__X": message}, settings=[{jobs, threads}, ...] of the runs
    that computed maps)."""
    outdir.mkdir(parents=True, exist_ok=True)
    tpath = outdir / "timings.json"
    record = json.loads(tpath.read_text()) if tpath.is_file() else {}
    record.setdefault("seconds", {})
    record["failed"] = {}
    todo = [p for p in pairs if map_path(outdir, *p) is None]
    print(f"{method}: {len(pairs) - len(todo)} of {len(pairs)} maps present, computing "
          f"{len(todo)}", file=sys.stderr, flush=True)
    if not todo:
        return record
    settings = {"jobs": jobs, "threads": threads}
    record.setdefault("settings", [])
    if settings not in record["settings"]:
        if record["settings"]:
            print(f"{method}: warning: earlier pairs were timed with {record['settings']}, "
                  f"these with {settings}", file=sys.stderr)
        record["settings"].append(settings)
    shards = [todo[i::jobs] for i in range(min(jobs, len(todo)))]
    peaks, bases = [], []
    with ProcessPoolExecutor(max_workers=len(shards), mp_context=get_context("spawn")) as ex:
        futures = [ex.submit(run_shard, method, str(data), s, str(outdir),
                             None if inputs is None else str(inputs)) for s in shards]
        for fut in as_completed(futures):
            res = fut.result()
            record["seconds"].update(res["seconds"])
            record["failed"].update(res["failed"])
            peaks.append(res["peak_mb"])
            bases.append(res["base_mb"])
    # a resumed run keeps the larger of the old and the new peaks
    record["peak_mb"] = max(peaks + [record.get("peak_mb", 0.0)])
    record["base_mb"] = max(bases + [record.get("base_mb", 0.0)])
    write_json(tpath, record)
    return record


def score_methods(meshes: dict, gt: dict, maps_by_method: dict, geodesics: str) -> dict:
    """Errors of every method's maps, computing the geodesic rows of each target once.

    maps_by_method: method -> {(Y, X): (n_Y,) pred}. All maps go through one score_pairs
    call, their source keyed (method, Y) so that the methods stay apart; it groups the maps
    by target X and so computes each target's rows once.
    Returns method -> {(Y, X): dict(err=(K,), dist=(K,))}."""
    gt_keyed, merged = dict(gt), {}
    for m, maps in maps_by_method.items():
        for (Y, X), pred in maps.items():
            gt_keyed[(m, Y)] = gt[Y]
            merged[((m, Y), X)] = pred
    done = []

    def progress(X):
        done.append(X)
        print(f"  geodesics of {X} ({len(done)} targets)", file=sys.stderr, flush=True)

    errors = score_pairs(meshes, gt_keyed, merged, method=geodesics, progress=progress)
    out = {m: {} for m in maps_by_method}
    for ((m, Y), X), e in errors.items():
        out[m][(Y, X)] = e
    return out


def fmt(x, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def markdown_table(rows: dict, shapes: list, pairs: list, args, samples: int) -> str:
    """The OUT/baselines.md text: one row per method."""
    thr = f"share_above_{THRESHOLD:g}"
    lines = ["| method | mean x100 | median x100 | % points > 10 | mean cm | s/pair | peak MB |",
             "|---|---|---|---|---|---|---|"]
    notes = []
    for m, r in rows.items():
        s = r["summary"]
        lines.append(f"| {m} | {s['mean_x100']:.2f} | {s['median_x100']:.2f} | "
                     f"{100 * s[thr]:.1f} | {fmt(s.get('mean_cm'), '.2f')} | "
                     f"{fmt(r.get('seconds_per_pair'), '.2f')} | {fmt(r.get('peak_mb'), '.0f')} |")
        if s["pairs"] != len(pairs):
            notes.append(f"- {m}: scored on {s['pairs']} of {len(pairs)} pairs "
                         f"({len(r.get('failed', {}))} failed, see baselines.json)")
    shown = ", ".join(shapes) if len(shapes) <= 12 else f"{shapes[0]} .. {shapes[-1]}"
    head = [
        "# Baselines",
        "",
        (f"Shapes ({len(shapes)}): {shown}; {len(pairs)} pairs (--pairs {args.pairs}), "
         f"{samples} ground-truth samples per pair; geodesics: {args.geodesics}; "
         f"data: {args.data}."),
        "",
        ("Errors are geodesic distances on X over sqrt(area(X)), x100 (FAUST_r protocol); "
         "\"% points > 10\" is the share of samples above 10. s/pair: wall time of one pair "
         f"in a child process limited to {args.threads} BLAS/OpenMP thread(s), {args.jobs} "
         "children at a time; peak MB: the largest peak resident memory of a child (Python, "
         "meshes and imports included). The oracle is the map the .vts files imply."),
        "",
    ]
    return "\n".join(head + lines + ([""] + notes if notes else [])) + "\n"


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("data", type=Path, help="FAUST_r-layout folder (off/, corres/, meta.json)")
    ap.add_argument("--out", type=Path, required=True, help="output folder")
    ap.add_argument("--methods", default=",".join(METHODS),
                    help=f"comma-separated, from {', '.join(METHODS)} (default: all)")
    ap.add_argument("--shapes", default=None, help="None (default set), 'all', 'A,B,C' or 'LO..HI'")
    ap.add_argument("--pairs", default="190", help="190, 380, 400 or a file of pairs")
    ap.add_argument("--geodesics", default="heat", choices=GEODESICS)
    ap.add_argument("--jobs", type=int, default=1, choices=(1, 2),
                    help="child processes at a time (default 1: per-pair times stay clean)")
    ap.add_argument("--threads", type=int, default=1, help="BLAS/OpenMP threads per child")
    ap.add_argument("--inputs", type=Path, default=None,
                    help="the shapes the methods get, by name (e.g. point clouds of the "
                         "ground truth's meshes; default: those meshes)")
    ap.add_argument("--extra", action="append", default=[], metavar="NAME=MAPDIR",
                    help="also score the map files Y__X.txt of MAPDIR as row NAME (e.g. a "
                         "gencorres run), on the same pairs; repeatable")
    args = ap.parse_args(argv)
    try:
        args.extra = [tuple(e.split("=", 1)) for e in args.extra]
        assert all(len(e) == 2 and e[0] and e[1] for e in args.extra)
    except AssertionError:
        ap.error("--extra takes NAME=MAPDIR")
    args.methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    unknown = [m for m in args.methods if m not in METHODS]
    if unknown or not args.methods:
        ap.error(f"--methods: unknown {', '.join(unknown) or '(none given)'}; "
                 f"choose from {', '.join(METHODS)}")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    for var in THREAD_VARS:  # inherited by the spawned children
        os.environ[var] = str(args.threads)
    try:
        names = gt_names(args.data)
        try:
            shapes = select_shapes(args.shapes, names)
            pairs = make_pairs(shapes, args.pairs)
        except ValueError as exc:
            raise GencorresError(str(exc)) from exc
        unknown = sorted({n for p in pairs for n in p} - set(names))
        if unknown:
            raise GencorresError(f"pairs name shapes without mesh and .vts: {', '.join(unknown)}")
        if not pairs:
            raise GencorresError("no pairs to score")
        used = sorted({n for p in pairs for n in p})
        meshes, gt = load_gt(args.data, used)
        to_cm = unit_to_cm(read_meta(args.data))

        rows, maps_by_method = {}, {}
        for m in args.methods:
            rec = run_method(m, args.data, pairs, args.out / m, args.jobs, args.threads,
                             args.inputs)
            have = [p for p in pairs if map_path(args.out / m, *p) is not None]
            maps_by_method[m] = load_maps(args.out / m, have, meshes) if have else {}
            secs = [rec["seconds"][pair_key(p)] for p in have if pair_key(p) in rec["seconds"]]
            rows[m] = {"seconds_per_pair": float(np.mean(secs)) if secs else None,
                       "peak_mb": rec.get("peak_mb"), "base_mb": rec.get("base_mb"),
                       "timing_settings": rec.get("settings", []),
                       "failed": rec.get("failed", {}), "pairs_scored": have,
                       "seconds": {pair_key(p): rec["seconds"].get(pair_key(p)) for p in have}}
        for name, mapdir in args.extra:  # maps made elsewhere: scored, not timed here
            maps_by_method[name] = load_maps(Path(mapdir), pairs, meshes)
            rows[name] = {"pairs_scored": pairs}
        maps_by_method[ORACLE] = {(Y, X): ground_truth_map(gt[Y], gt[X], meshes[Y][0])
                                  for (Y, X) in pairs}
        rows[ORACLE] = {"pairs_scored": pairs}

        print(f"scoring {sum(map(len, maps_by_method.values()))} maps", file=sys.stderr)
        errors = score_methods(meshes, gt, {m: v for m, v in maps_by_method.items() if v},
                               args.geodesics)
        for m in list(rows):
            if not maps_by_method[m]:
                print(f"{m}: no map to score", file=sys.stderr)
                del rows[m]
                continue
            scored = rows[m].pop("pairs_scored")
            rows[m]["summary"] = summarize(errors[m], scored, to_cm, THRESHOLD)
            rows[m]["per_pair_mean_x100"] = {pair_key(p): float(errors[m][p]["err"].mean() * 100)
                                             for p in scored}
        samples = len(next(iter(gt.values())))

        args.out.mkdir(parents=True, exist_ok=True)
        write_text(args.out / "baselines.md", markdown_table(rows, shapes, pairs, args, samples))
        write_json(args.out / "baselines.json", {
            "data": str(args.data), "shapes": shapes, "pairs_spec": args.pairs,
            "pairs": len(pairs), "samples_per_pair": samples, "geodesics": args.geodesics,
            "unit_to_cm": to_cm, "jobs": args.jobs, "threads_per_job": args.threads,
            "methods": rows,
        })
        curves = {m: np.concatenate([errors[m][p]["err"] for p in errors[m]]) * 100.0
                  for m in rows}
        png = curve_png(curves, title=f"{len(shapes)} shapes, {len(pairs)} pairs")
        with atomic_path(args.out / "curves.png") as tmp:
            tmp.write_bytes(png)
    except GencorresError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print((args.out / "baselines.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
