"""The `gencorres` command line.

Exit codes: 0 success, 1 a failed run (one-line reason; the traceback with --debug),
2 a usage error, 130 interrupted.
"""

from __future__ import annotations

import json
import logging
import sys
import time
import traceback
from pathlib import Path

import click
import numpy as np

from gencorres_cli import __version__, progress
from gencorres_cli.errors import GencorresError

log = logging.getLogger("gencorres")

CONTEXT = {"help_option_names": ["-h", "--help"], "max_content_width": 100}


@click.group(context_settings=CONTEXT)
@click.version_option(__version__, "--version", prog_name="gencorres")
@click.option("-v", "--verbose", count=True, help="More log output (-vv for debug level).")
@click.option("-q", "--quiet", is_flag=True, help="Only errors; no progress bars.")
@click.option("--debug", is_flag=True, help="Show the Python traceback of a failure.")
def cli(verbose: int, quiet: bool, debug: bool):
    """Dense, consistent correspondences across a collection of deformable shapes
    (GenCorres, ICLR 2024).

    \b
    Typical session:
      gencorres inspect scans/                  check every file before any work
      gencorres fit scans/ --out run/           stages I, II, III; run/shapes, run/maps
      gencorres match a b a2b.txt --model run/  the map between two shapes (or new files)
      gencorres show run/ --out show.png        the correspondences as colours
    \b
    With ground truth:
      gencorres synth data/ --n 20 --seed 0     make a ground-truth set of humans
      gencorres eval run/ --gt data/            template-to-all and all-pairs errors
      gencorres eval faust data/ --maps maps/   score map files Y__X.txt

    Run `gencorres COMMAND --help` for the options of each command.
    """
    level = logging.ERROR if quiet else [logging.WARNING, logging.INFO, logging.DEBUG][
        min(verbose, 2)]
    logging.basicConfig(level=level, format="%(levelname)s: %(message)s", stream=sys.stderr)
    progress.QUIET = quiet


def echo(msg: str = ""):
    click.echo(msg)


# ----------------------------------------------------------------------------- inspect

@cli.command()
@click.argument("scans", nargs=-1, required=True, type=click.Path(path_type=Path))
def inspect(scans):
    """Check shape files: one line per file with its kind, counts, size and problems.

    SCANS are folders or files (.ply .obj .off .stl meshes; .ply .pcd .xyz .pts .npy point
    clouds). Exits with 1 if any file is unusable, naming each and the reason."""
    from gencorres_cli.io import file_size_str, scan_folder

    bad = 0
    for target in scans:
        report = scan_folder(target)
        width = max([len(p.name) for p, _ in report.entries] + [8])
        for path, shape in report.entries:
            if shape is None:
                reasons = "; ".join(report.problems[str(path)])
                echo(f"{path.name:<{width}}  {'-':<6}  {'':>8}  {'':>8}  "
                     f"{file_size_str(path):>9}  UNUSABLE: {reasons}")
                bad += 1
            else:
                faces = f"{len(shape.F)} f" if shape.F is not None else "-"
                echo(f"{path.name:<{width}}  {shape.kind:<6}  {len(shape.V):>6} v  "
                     f"{faces:>8}  {file_size_str(path):>9}  ok")
        for path in report.ignored:
            echo(f"{path.name:<{width}}  ignored: not a shape format")
        for where, reasons in report.problems.items():
            if where == str(target) and not report.entries:
                echo(f"{target}: UNUSABLE: {'; '.join(reasons)}")
                bad += 1
    if bad:
        raise GencorresError(f"{bad} unusable file(s)")


# ----------------------------------------------------------------------------- synth

@cli.command()
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--n", "n", type=click.IntRange(1), default=20, show_default=True,
              help="Number of shapes.")
@click.option("--seed", type=int, default=0, show_default=True,
              help="Random seed: the same seed gives the same files.")
@click.option("--points", is_flag=True,
              help="Also write noisy point clouds (points/NAME.ply) as the inputs to fit.")
@click.option("--noise", type=click.FloatRange(0), default=None,
              help="Gaussian noise in metres [default: 0.003 with --points, else 0].")
@click.option("--vertices", type=click.IntRange(500), default=5000, show_default=True,
              help="Approximate vertex count of each re-meshed body.")
@click.option("--force", is_flag=True, help="Replace an earlier synthetic set in OUT.")
def synth(out, n, seed, points, noise, vertices, force):
    """Make a deformable-human collection with ground truth, offline, from `anny`.

    Writes the FAUST_r layout: OUT/off/NAME.off, OUT/corres/NAME.vts (1-based vertex per
    template sample), OUT/corres/NAME.sym.vts (for the mirrored template), OUT/meta.json.
    Bodies vary in gender, age (adults), weight, muscle, height and proportions; poses in
    limbs, spine and neck, with some arms-up, squat and step poses. The first run builds
    anny's model cache (about a minute)."""
    from gencorres_cli.synth import synthesize

    _prepare_synth_dir(out, force)
    bars = []

    def step(i, total):  # the bar starts once the body model is loaded
        if not bars:
            bars.append(progress.bar(total, "synth", unit="shape"))
        bars[0].update(1)

    try:
        meta = synthesize(out, n, seed, points=points, noise=noise, target_vertices=vertices,
                          progress=step)
    finally:
        for b in bars:
            b.close()
    t = meta["_timing"]
    echo(f"wrote {n} shapes to {out} ({meta['template_samples']} template samples; "
         f"{t['per_shape_s']:.2f} s per shape, model {t['model_s']:.1f} s)")


def _prepare_synth_dir(out: Path, force: bool):
    import json
    import shutil

    if not out.exists() or not any(out.iterdir()):
        return
    meta = out / "meta.json"
    ours = False
    if meta.is_file():
        try:
            ours = "synth" in json.loads(meta.read_text()).get("generator", "")
        except ValueError:
            ours = False
    if not ours:
        raise GencorresError(f"{out} is not empty and holds no synthetic set; choose another "
                             "folder")
    if not force:
        raise GencorresError(f"{out} already holds a synthetic set; pass --force to replace it")
    for sub in ("off", "points", "corres"):
        shutil.rmtree(out / sub, ignore_errors=True)
    meta.unlink()


# ----------------------------------------------------------------------------- eval

class _EvalGroup(click.Group):
    """`gencorres eval RUN --gt DIR` and `gencorres eval faust DIR ...`: a first argument
    that is not a subcommand is a run folder."""

    def parse_args(self, ctx, args):
        if args and args[0] not in self.commands and not args[0].startswith("-"):
            args = ["run", *args]
        return super().parse_args(ctx, args)


@cli.group("eval", cls=_EvalGroup)
def eval_group():
    """Score correspondences against ground truth (geodesic errors).

    \b
      gencorres eval RUN --gt DIR                template-to-all and all-pairs errors of a run
      gencorres eval faust DIR --model RUN       the standard protocol on a fitted run
      gencorres eval faust DIR --maps MAPS       the standard protocol on map files Y__X.txt
    DIR is in the FAUST_r layout (DIR/off/NAME.off, DIR/corres/NAME.vts)."""


def _geodesics_option(f):
    return click.option("--geodesics", type=click.Choice(["heat", "exact", "dijkstra"]),
                        default="heat", show_default=True,
                        help="Geodesic distances: heat method (near-exact, fast), exact MMP "
                             "(slow), edge-graph Dijkstra (the floor).")(f)


def _score(data: Path, mapdir: Path, pair_list: list, geodesics: str, out: Path, label: str,
           extra: dict | None = None) -> dict:
    """Score the maps of ``pair_list`` in ``mapdir`` against the ground truth of ``data``;
    writes report.json, pairs.csv and curve.png to ``out`` and prints one line."""
    from eval.protocol import score_pairs, summarize
    from eval.report import curve_png, pairs_csv
    from gencorres_cli.dataset import load_gt, load_maps, read_meta, unit_to_cm
    from gencorres_cli.fsutil import atomic_path, write_json, write_text

    t0 = time.perf_counter()
    needed = sorted({n for p in pair_list for n in p})
    meshes, gt = load_gt(data, needed)
    maps = load_maps(mapdir, pair_list, meshes)
    targets = sorted({X for _, X in pair_list})
    bar = progress.bar(len(targets), "geodesics", unit="shape")
    try:
        errors = score_pairs(meshes, gt, maps, geodesics, progress=lambda _: bar.update(1))
    finally:
        bar.close()
    summary = summarize(errors, pair_list, unit_to_cm(read_meta(data)))
    summary.update(geodesics=geodesics, shapes=needed, data=str(data), maps=str(mapdir),
                   seconds=round(time.perf_counter() - t0, 2), **(extra or {}))
    write_json(out / "report.json", summary)
    write_text(out / "pairs.csv", pairs_csv(errors, pair_list))
    all_err = np.concatenate([errors[p]["err"] for p in pair_list]) * 100
    with atomic_path(out / "curve.png") as tmp:
        tmp.write_bytes(curve_png({label: all_err}, f"{data.name}: {len(pair_list)} pairs"))
    _worst_pairs_png(out / "worst_pairs.png", errors, pair_list, meshes, gt)
    line = (f"mean {summary['mean_x100']:.2f}  median {summary['median_x100']:.2f}  "
            f"share > 10: {100 * summary['share_above_10']:.1f}%")
    if "mean_cm" in summary:
        line += f"  (mean {summary['mean_cm']:.2f} cm)"
    echo(line)
    echo(f"report: {out}/report.json, pairs.csv, curve.png, worst_pairs.png")
    return summary


def _worst_pairs_png(path: Path, errors: dict, pair_list: list, meshes: dict, gt: dict,
                     k: int = 4):
    """Heat-maps of the per-sample error on the source shape of the k worst pairs (black:
    right, yellow: 10 x100 or more wrong)."""
    from gencorres_cli.fsutil import atomic_path
    from gencorres_cli.render import error_colors, mesh_strip_png

    worst = sorted(pair_list, key=lambda p: -float(errors[p]["err"].mean()))[:k]
    shown, cols, titles = [], [], []
    for Y, X in worst:
        V, F = meshes[Y]
        shown.append((V, F))
        cols.append(error_colors(V, gt[Y], errors[(Y, X)]["err"] * 100, vmax=10.0))
        titles.append(f"{Y} -> {X}: {100 * errors[(Y, X)]['err'].mean():.1f}")
    with atomic_path(path) as tmp:
        tmp.write_bytes(mesh_strip_png(shown, titles, colors=cols))


def _pairs_from_spec(chosen: list, pairs: str, names: list):
    from eval.protocol import make_pairs

    try:
        pair_list = make_pairs(chosen, pairs)
    except ValueError as exc:
        raise click.BadParameter(str(exc))
    unknown = sorted({n for p in pair_list for n in p} - set(names))
    if unknown:
        raise click.BadParameter(f"pairs name unknown shapes: {', '.join(unknown[:5])}",
                                 param_hint="--pairs")
    return pair_list


def _refine_option(f):
    return click.option(
        "--refine", type=click.Choice(["zoomout", "none"]), default=None,
        help="Refine each map by ZoomOut started from the generator's map, keeping it where "
             "an orientation and distortion check passes; over many pairs (eval), then "
             "replace each by the consensus of the paths through the other shapes ('none': "
             "the generator's map as it is) [default: the run's [maps] refine, zoomout].")(f)


def _refiner(run, refine: str | None):
    from gencorres_cli import config as config_mod
    from gencorres_cli.pipeline import Refiner

    cfg = dict(config_mod.for_run(run)["maps"])
    if refine is not None:
        cfg["refine"] = refine
    return Refiner(cfg)


def _run_maps(run_dir: Path, groups: dict, data: Path, refine: str | None = None) -> dict:
    """Map files of a fitted run: for each folder OUT of ``groups`` (OUT -> pair list),
    OUT/maps and OUT/refine.csv (what the refinement did per pair). The maps of all groups
    are computed together, so that each pair is computed once and the repair by cycle
    consistency sees every pair. The run's shapes must be the ground truth's meshes (same
    names, same vertex counts). Returns OUT -> OUT/maps."""
    from gencorres_cli import pipeline
    from gencorres_cli.fsutil import write_text
    from gencorres_cli.run import Run

    run = Run(run_dir)
    names = run.names()
    every = [p for pairs in groups.values() for p in pairs]
    missing = sorted({n for p in every for n in p} - set(names))
    if missing:
        raise GencorresError(f"{run_dir} has no shape {', '.join(missing[:5])}: fit the "
                             f"ground truth's meshes ({data}/off) to evaluate them")
    refiner = _refiner(run, refine)
    maps, infos = pipeline.pair_maps(run, every, refiner)
    for out, pairs in groups.items():
        pipeline.write_maps(maps, pairs, out / "maps")
        if refiner.on:
            done = [infos[p] for p in pairs]
            write_text(out / "refine.csv", pipeline.refine_csv(done))
            synced = [d for d in done if d.get("via")]
            echo(f"{out.name}: ZoomOut refinement kept for {sum(d['kept'] for d in done)} "
                 f"of {len(done)} pairs"
                 + (f"; consensus of {max(d['via'] for d in synced) + 1} paths per pair, "
                    f"{np.mean([d['changed'] for d in synced]):.0%} of the vertices moved"
                    if synced else "") + f" (per pair: {out}/refine.csv)")
    return {out: out / "maps" for out in groups}


@eval_group.command("faust")
@click.argument("data", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--maps", "mapdir", default=None,
              type=click.Path(exists=True, file_okay=False, path_type=Path),
              help="Folder of map files Y__X.txt (line i: 0-based vertex of X for vertex i "
                   "of Y) or Y__X.npy.")
@click.option("--model", "run_dir", default=None,
              type=click.Path(exists=True, file_okay=False, path_type=Path),
              help="A fitted run (`gencorres fit DATA/off --out RUN`) whose maps to score, "
                   "instead of --maps.")
@click.option("--shapes", default=None,
              help="Shapes to use: 'all', 'A,B,C', or a number range '80..99' on the names' "
                   "trailing numbers [default: 80..99 for FAUST names, else all].")
@click.option("--pairs", default="190", show_default=True,
              help="190 (unordered i<j, map Y=i -> X=j), 380 (ordered), 400 (with i=j), or a "
                   "file of 'Y X' lines.")
@_geodesics_option
@_refine_option
@click.option("--out", "out", type=click.Path(path_type=Path), default=None,
              help="Report folder [default: MAPS/eval, or RUN/eval/faust].")
def eval_faust(data, mapdir, run_dir, shapes, pairs, geodesics, refine, out):
    """The standard protocol: geodesic error / sqrt(area) x100 over template samples.

    DATA is in the FAUST_r layout (DATA/off/NAME.off, DATA/corres/NAME.vts). Scores map files
    (--maps) or a fitted run (--model). Writes report.json, pairs.csv and curve.png (the
    cumulative error curve) to --out."""
    from eval.protocol import select_shapes
    from gencorres_cli.dataset import gt_names

    if (mapdir is None) == (run_dir is None):
        raise click.UsageError("give exactly one of --maps and --model")
    if mapdir is not None and refine is not None:
        raise click.UsageError("--refine applies to --model; map files are scored as they are")
    names = gt_names(data)
    if not names:
        raise GencorresError(f"{data}: no shape has both a mesh and a corres/NAME.vts file")
    try:
        chosen = select_shapes(shapes, names)
    except ValueError as exc:
        raise click.BadParameter(str(exc))
    pair_list = _pairs_from_spec(chosen, pairs, names)
    kind = {"190": "unordered", "380": "ordered", "400": "ordered, with self-pairs"}.get(
        pairs, f"from {pairs}")
    echo(f"pairs: {len(pair_list)} ({kind}) over {len(chosen)} shapes "
         f"({chosen[0]} .. {chosen[-1]}); geodesics: {geodesics}")
    if run_dir is not None:
        out = out or (run_dir / "eval" / "faust")
        mapdir = _run_maps(run_dir, {out: pair_list}, data, refine)[out]
    out = out or (mapdir / "eval")
    _score(data, mapdir, pair_list, geodesics, out, (run_dir or mapdir).name,
           {"pairs_spec": pairs})


@eval_group.command("run", hidden=True)
@click.argument("run_dir", metavar="RUN", type=click.Path(exists=True, file_okay=False,
                                                          path_type=Path))
@click.option("--gt", "data", required=True,
              type=click.Path(exists=True, file_okay=False, path_type=Path),
              help="Ground truth in the FAUST_r layout for the run's shapes (same names).")
@_geodesics_option
@_refine_option
@click.option("--out", "out", type=click.Path(path_type=Path), default=None,
              help="Report folder [default: RUN/eval].")
def eval_run(run_dir, data, geodesics, refine, out):
    """Template-to-all and all-pairs errors of a fitted RUN against the ground truth DIR.

    Template-to-all: every shape mapped to the template input (the paper's DFAUST protocol);
    all pairs: the unordered pairs i < j of the shapes with ground truth (map i -> j)."""
    from eval.protocol import make_pairs
    from gencorres_cli.dataset import gt_names
    from gencorres_cli.run import Run

    run = Run(run_dir)
    have = set(gt_names(data))
    names = [n for n in run.names() if n in have]
    if len(names) < 2:
        raise GencorresError(f"{data}: ground truth for {len(names)} of the run's shapes; "
                             "need at least 2 (names must match)")
    out = out or (run_dir / "eval")
    template = json.loads((run.stage(2) / "template.json").read_text())["source"]
    pairs = make_pairs(sorted(names), "190")
    groups = {out / "all_pairs": pairs}
    if template in names:
        t2a = [(n, template) for n in names if n != template]
        groups = {out / "template_to_all": t2a, **groups}
        echo(f"template-to-all: {len(t2a)} pairs to {template}; geodesics: {geodesics}")
    else:
        echo(f"template-to-all: skipped (the template {template} has no ground truth)")
    echo(f"all pairs: {len(pairs)} (unordered) over {len(names)} shapes; geodesics: {geodesics}")
    mapdirs = _run_maps(run_dir, groups, data, refine)
    results = {}
    for group, pair_list in groups.items():
        results[group.name] = _score(data, mapdirs[group], pair_list, geodesics, group,
                                     run_dir.name)
    from gencorres_cli.fsutil import write_json

    write_json(out / "report.json", {k: {m: v[m] for m in ("mean_x100", "median_x100",
                                                             "share_above_10")}
                                     for k, v in results.items()})


# ----------------------------------------------------------------------------- stage I

def _profile_options(f):
    f = click.option("--profile", type=click.Choice(["quick", "paper", "tiny"]), default="quick",
                     show_default=True, help="Sizes: quick (this CPU), paper (GPUs), tiny "
                                             "(tests).")(f)
    f = click.option("--config", "config_file", type=click.Path(exists=True, dir_okay=False,
                                                                 path_type=Path),
                     help="TOML file overriding any value of the profile (see "
                          "RUN/config.toml for every key).")(f)
    f = click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto",
                     show_default=True, help="Where the networks run.")(f)
    return f


def _stage1_overrides(no_geo: bool, no_cycle: bool, arap_only: bool, epochs) -> dict:
    """The [stage1] values the ablation flags and --epochs set."""
    over = {}
    if no_geo:
        over["geo"] = False
    if no_cycle:
        over["cycle"] = False
    if arap_only:
        over["arap_only"] = True
    if epochs:
        over["epochs"] = epochs
    return over


@cli.command()
@click.argument("scans", type=click.Path(exists=True, path_type=Path))
@click.option("--out", "out", required=True, type=click.Path(path_type=Path),
              help="The run folder.")
@_profile_options
@click.option("--resume", is_flag=True, help="Continue from the last checkpoint.")
@click.option("--force", is_flag=True, help="Start stage I over (or reuse a non-run folder).")
@click.option("--no-geo", is_flag=True, help="Ablation: without r_geo.")
@click.option("--no-cycle", is_flag=True, help="Ablation: without r_cyc.")
@click.option("--arap-only", is_flag=True, help="Ablation: L_bar = L_arap (no ACAP term).")
@click.option("--epochs", type=click.IntRange(1), default=None, help="Override the epochs.")
def implicit(scans, out, profile, config_file, device, resume, force, no_geo, no_cycle,
             arap_only, epochs):
    """Stage I: learn the implicit shape generator of SCANS (a folder of meshes or point
    clouds) with the induced-correspondence regularizers r_geo and r_cyc.

    Every file is validated first. Writes RUN/stage1/: cached samples, checkpoint.pt,
    loss.csv (the losses per epoch), latents.npz and report.json (reconstruction Chamfer
    per shape, in % of its height). A finished stage is not redone unless --force."""
    from gencorres_cli import config as config_mod
    from gencorres_cli import stage1
    from gencorres_cli.io import require_folder
    from gencorres_cli.run import Run

    over = _stage1_overrides(no_geo, no_cycle, arap_only, epochs)
    cfg = config_mod.resolve(profile, config_file, {"stage1": over})
    shapes = require_folder(scans, load_normals=False)
    run = Run(out)
    run.initialize(shapes, force=force)
    with run.lock():
        if force and run.stage(1).exists():
            for p in ("checkpoint.pt", "done.json", "report.json", "latents.npz", "loss.csv"):
                (run.stage(1) / p).unlink(missing_ok=True)
        elif stage1.stage_done(run) and not resume:
            rep = stage1.stage_done(run)
            echo(f"stage I already done in {out} (mean Chamfer "
                 f"{rep['mean_chamfer_pct_height']:.2f}% of height); --force to redo")
            return
        from gencorres_cli.fsutil import write_text

        write_text(run.path / "config.toml", config_mod.to_toml(cfg))
        report = stage1.train(run, cfg, resume=resume, device=device)
    mc = report["mean_chamfer_pct_height"]
    echo(f"stage I done in {report['train_seconds']:.0f} s: {report['shapes']} shapes, mean "
         f"Chamfer {mc:.2f}% of height" if mc is not None else "stage I done: no surfaces")
    if report["no_surface"]:
        echo(f"warning: no surface decoded for {', '.join(report['no_surface'])}")


@cli.command()
@click.argument("run_dir", metavar="RUN", type=click.Path(exists=True, file_okay=False,
                                                          path_type=Path))
@click.argument("a")
@click.argument("b")
@click.option("--steps", type=click.IntRange(2), default=8, show_default=True,
              help="Shapes along the latent line, A and B included.")
@click.option("--out", "out", required=True, type=click.Path(path_type=Path),
              help="Folder for the meshes (interp_KK.ply) and strip.png.")
@click.option("--grid", type=click.IntRange(8), default=None,
              help="Marching-cubes grid [default: the run's].")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto",
              show_default=True)
def interpolate(run_dir, a, b, steps, out, grid, device):
    """Decode shapes on the latent line from A to B (names of shapes in RUN), in the inputs'
    frame, plus one PNG strip of them."""
    import numpy as np
    import torch

    from gencorres_cli import stage1
    from gencorres_cli.fsutil import atomic_path
    from gencorres_cli.io import write_ply
    from gencorres_cli.render import mesh_strip_png
    from gencorres_cli.run import Run
    from models.meshing import extract_surface
    from models.regularizers import decoder_as_numpy

    run = Run(run_dir)
    model, names, mu, c, dev = stage1.load_model(run, device)
    for n in (a, b):
        if n not in names:
            raise click.BadParameter(f"{n!r} is not a shape of {run_dir} (shapes: "
                                     f"{', '.join(names[:8])}{' ...' if len(names) > 8 else ''})")
    za, zb = mu[names.index(a)], mu[names.index(b)]
    norm = run.normalization()
    meshes, titles = [], []
    bar = progress.bar(steps, "interpolate", unit="shape")
    for k, t in enumerate(np.linspace(0.0, 1.0, steps)):
        z = torch.as_tensor((1 - t) * za + t * zb, device=dev, dtype=torch.float32)
        mesh = extract_surface(decoder_as_numpy(model.decoder, z), resolution=grid or c["grid"])
        bar.update(1)
        if mesh is None:
            log.warning("t = %.2f: no surface", t)
            continue
        V = norm.to_input(mesh[0])
        write_ply(out / f"interp_{k:02d}.ply", V, mesh[1])
        meshes.append((V, mesh[1]))
        titles.append(f"t={t:.2f}")
    bar.close()
    if not meshes:
        raise GencorresError("no surface along the whole line")
    with atomic_path(out / "strip.png") as tmp:
        tmp.write_bytes(mesh_strip_png(meshes, titles))
    echo(f"wrote {len(meshes)} meshes and strip.png to {out}")


# ----------------------------------------------------------------------------- stage II

@cli.command()
@click.argument("run_dir", metavar="RUN", type=click.Path(exists=True, file_okay=False,
                                                          path_type=Path))
@click.option("--template", "template_file", type=click.Path(exists=True, dir_okay=False,
                                                              path_type=Path),
              help="Template mesh [default: the input nearest the medoid of the latents].")
@click.option("--workers", type=click.IntRange(1), default=None,
              help="Parallel shape fits [default: the number of cores].")
@click.option("--steps", type=click.IntRange(0), default=None,
              help="Intermediate shapes on each latent line (the paper: 10).")
@click.option("--knn", type=click.IntRange(1), default=None,
              help="Neighbours in the fallback graph (the paper: 25).")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto",
              show_default=True)
def register(run_dir, template_file, workers, steps, knn, device):
    """Stage II: carry a template to every input of RUN along the implicit generator's
    latent lines (after `gencorres implicit`), with the kNN-graph fallback for the shapes
    whose direct path fails the quality test (residual, coverage, distortion).

    Each shape's fit is written as soon as it is done; a killed run resumes where it
    stopped. Writes RUN/stage2/: shapes/NAME.ply (template topology), maps/NAME.txt (each
    input vertex -> template vertex), report.json."""
    from gencorres_cli import config as config_mod
    from gencorres_cli import stage2
    from gencorres_cli.run import Run

    run = Run(run_dir)
    run.inputs()
    cfg = dict(config_mod.for_run(run)["stage2"])
    if steps is not None:
        cfg["steps"] = steps
    if knn is not None:
        cfg["knn"] = knn
    with run.lock():
        report = stage2.register(run, cfg, template_file, workers, device)
    echo(f"stage II done in {report['seconds']:.0f} s: {report['passed']} of {report['total']}"
         f" shapes pass the quality test; fallback tried for {report['fallback_tried']}, "
         f"used for {report['fallback_used']}; template {report['template']}")


# ----------------------------------------------------------------------------- stage III

@cli.command()
@click.argument("run_dir", metavar="RUN", type=click.Path(exists=True, file_okay=False,
                                                          path_type=Path))
@click.option("--resume", is_flag=True, help="Continue from the last checkpoint.")
@click.option("--force", is_flag=True, help="Start stage III over.")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto",
              show_default=True)
def refine(run_dir, resume, force, device):
    """Stage III: learn the mesh generator on the template (after `gencorres register`):
    regressed onto the stage II fits, then refined by Chamfer to the inputs plus the ACAP
    regularizer r_d on its latent Jacobian.

    Writes RUN/stage3/: hierarchy.npz, checkpoint.pt, loss.csv, generator.pt,
    shapes/NAME.ply, maps/NAME.txt and report.json (Chamfer to the inputs, stage II vs III)."""
    from gencorres_cli import config as config_mod
    from gencorres_cli import stage3
    from gencorres_cli.run import Run

    run = Run(run_dir)
    run.inputs()
    cfg = config_mod.for_run(run)
    with run.lock():
        if force:
            for p in ("checkpoint.pt", "done.json", "report.json", "generator.pt"):
                (run.stage(3) / p).unlink(missing_ok=True)
        elif stage3.stage_done(run) and not resume:
            echo(f"stage III already done in {run_dir}; --force to redo")
            return
        report = stage3.refine(run, cfg, resume=resume, device=device)
    echo(f"stage III done in {report['train_seconds']:.0f} s: Chamfer to the inputs "
         f"{report['mean_chamfer_pct_height_stage2']:.3f}% of height after stage II, "
         f"{report['mean_chamfer_pct_height']:.3f}% after stage III")


# ----------------------------------------------------------------------------- fit

@cli.command()
@click.argument("scans", type=click.Path(exists=True, path_type=Path))
@click.option("--out", "out", required=True, type=click.Path(path_type=Path),
              help="The run folder (created; an existing run is continued).")
@click.option("--profile", type=click.Choice(["quick", "paper", "tiny"]), default=None,
              help="Sizes: quick (this CPU) [default for a new run], paper (GPUs), tiny "
                   "(tests). An existing run keeps the configuration it was made with.")
@click.option("--config", "config_file", type=click.Path(exists=True, dir_okay=False,
                                                         path_type=Path),
              help="TOML file overriding any value of the profile (see RUN/config.toml).")
@click.option("--template", "template_file", type=click.Path(exists=True, dir_okay=False,
                                                             path_type=Path),
              help="Template mesh [default: the input nearest the medoid of the latents].")
@click.option("--resume", is_flag=True, help="Continue a stage that was cut off from its last "
                                             "checkpoint.")
@click.option("--force", is_flag=True, help="Start the run over (deletes only what gencorres "
                                            "wrote in --out).")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto",
              show_default=True, help="Where the networks run.")
@click.option("--workers", type=click.IntRange(1), default=None,
              help="Parallel stage II fits [default: the number of cores].")
@click.option("--no-geo", is_flag=True, help="Ablation: stage I without r_geo.")
@click.option("--no-cycle", is_flag=True, help="Ablation: stage I without r_cyc.")
@click.option("--arap-only", is_flag=True, help="Ablation: L_bar = L_arap (no ACAP term).")
@click.option("--implicit-only", is_flag=True,
              help="Ablation: stop after stage II (the paper's GenCorres-Imp).")
@click.option("--epochs", type=click.IntRange(1), default=None,
              help="Override the stage I epochs of the profile (a shorter demo run).")
def fit(scans, out, profile, config_file, template_file, resume, force, device, workers,
        no_geo, no_cycle, arap_only, implicit_only, epochs):
    """Correspond every shape of SCANS: stages I (implicit generator), II (template fitting
    along its latent lines) and III (mesh generator), skipping what is finished.

    \b
    Writes, besides the stage folders:
      RUN/shapes/NAME.ply   the generated mesh of each input, in template topology
      RUN/maps/NAME.txt     for each input vertex, its template vertex (0-based)
      RUN/report.json       the stage the outputs come from and the time of each stage
    Every file of SCANS is validated before any work; a killed fit continues with --resume."""
    from gencorres_cli import config as config_mod
    from gencorres_cli import pipeline, stage1, stage2, stage3
    from gencorres_cli.fsutil import write_text
    from gencorres_cli.io import require_folder
    from gencorres_cli.run import Run

    over = _stage1_overrides(no_geo, no_cycle, arap_only, epochs)
    shapes = require_folder(scans, load_normals=False)
    run = Run(out)
    stored = out / "config.toml"
    if force and run.exists():
        with run.lock():
            pipeline.clear(run)
    if stored.is_file() and profile is None and config_file is None:
        cfg = config_mod.for_run(run)
        cfg["stage1"].update(over)
    else:
        cfg = config_mod.resolve(profile or "quick", config_file, {"stage1": over})
    if workers:
        cfg["stage2"]["workers"] = workers
    run.initialize(shapes, force=force)
    with run.lock():
        if stored.is_file():
            # how many cores a run uses may change between calls, and how maps between
            # its shapes are refined (used after the fit); nothing else may
            diff = config_mod.differences(config_mod.for_run(run), cfg,
                                          ignore=("workers", "threads", "maps"))
            if diff:
                raise GencorresError(f"{out} was made with another configuration ("
                                     f"{'; '.join(diff[:3])}); use another --out, or --force "
                                     "to start it over")
        write_text(stored, config_mod.to_toml(cfg))
        stages = [("stage1", "I", stage1, lambda: stage1.train(run, cfg, resume=resume,
                                                                  device=device)),
                  ("stage2", "II", stage2, lambda: stage2.register(
                      run, cfg["stage2"], template_file, None, device))]
        if not implicit_only:
            stages.append(("stage3", "III", stage3, lambda: stage3.refine(
                run, cfg, resume=resume, device=device)))
        timings = {}
        for key, label, module, work in stages:
            if module.stage_done(run):
                echo(f"stage {label}: done before, skipped")
                continue
            t = time.perf_counter()
            work()
            timings[key] = round(time.perf_counter() - t, 1)
        final = len(stages)
        old = json.loads((out / "report.json").read_text()).get("seconds", {}) if (
            out / "report.json").is_file() else {}
        report = pipeline.publish(run, final, {**old, **timings})
    _fit_summary(out, report)


def _fit_summary(out: Path, report: dict):
    echo(f"gencorres fit: {report['shapes']} shapes in {out} (outputs from "
         f"{report['outputs_from']}; template {report['template']})")
    secs = report["seconds"]
    if secs:
        echo("  time: " + ", ".join(f"{k} {v / 60:.1f} min" for k, v in secs.items()))
    for key, label in (("stage1_chamfer_pct_height", "stage I reconstruction"),
                       ("stage2_chamfer_pct_height", "stage II fit"),
                       ("stage3_chamfer_pct_height", "stage III fit")):
        if key in report:
            echo(f"  {label}: Chamfer {report[key]:.3f}% of height")
    echo(f"  shapes: {out}/shapes/NAME.ply   maps: {out}/maps/NAME.txt")
    echo(f"  next: gencorres match A B a2b.txt --model {out}")


# ----------------------------------------------------------------------------- match

@cli.command()
@click.argument("a")
@click.argument("b")
@click.argument("out", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--model", "run_dir", required=True,
              type=click.Path(exists=True, file_okay=False, path_type=Path),
              help="A finished run (`gencorres fit`).")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto",
              show_default=True)
@_refine_option
def match(a, b, out, run_dir, device, refine):
    """The map from shape A to shape B: line i of OUT is the 0-based vertex of B matching
    vertex i of A (an int array if OUT ends in .npy).

    A and B are names of shapes in the run, or files of new shapes of the same category
    (these are encoded, the template is carried to them and the mesh generator's latent is
    fitted to them: about two minutes each on a 2-core CPU, quick profile).

    The map goes through the generated meshes of A and B, then ZoomOut refines it (a few
    seconds; --refine none skips it) and the refined map is kept unless it is mirrored or
    more than twice as distorted as the generator's; the line printed says which. (A
    single pair gets no consensus through other shapes; `eval` maps do.)"""
    from gencorres_cli import pipeline
    from gencorres_cli.run import Run

    run = Run(run_dir)
    run.inputs()
    if not (run.path / "shapes").is_dir():
        raise GencorresError(f"{run_dir}: no RUN/shapes/ yet; finish `gencorres fit` first")
    src = pipeline.shape_for_match(run, a, device)
    dst = pipeline.shape_for_match(run, b, device)
    idx, info = _refiner(run, refine)(a, src, b, dst, pipeline.map_between(src, dst))
    if "distortion_after" in info:
        echo(f"ZoomOut refinement {'kept' if info['kept'] else 'rejected'}: geodesic "
             f"distortion {info['distortion_before']:.4f} -> {info['distortion_after']:.4f}, "
             f"moved {info['moved']:.3f}")
    if out.suffix.lower() == ".npy":
        from gencorres_cli.fsutil import atomic_path

        with atomic_path(out) as tmp:
            np.save(tmp, idx.astype(np.int64))
    else:
        from gencorres_cli.io import write_map

        write_map(out, idx)
    echo(f"wrote {out}: {len(idx)} vertices of {a} -> vertices of {b}")


# ----------------------------------------------------------------------------- show

@cli.command()
@click.argument("run_dir", metavar="RUN", type=click.Path(exists=True, file_okay=False,
                                                          path_type=Path))
@click.argument("names", nargs=-1)
@click.option("--out", "out", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="The PNG file to write.")
@click.option("--max", "max_shapes", type=click.IntRange(1), default=6, show_default=True,
              help="Shapes shown when no NAMES are given (spread over the run).")
def show(run_dir, names, out, max_shapes):
    """Picture of a fitted run: the template and the input shapes NAMES side by side, the
    template's smooth colours carried onto each input through its map (RUN/maps/NAME.txt).
    A good correspondence shows the same colours on the same body parts in every pose; an
    error shows as a seam or a foreign patch. Headless (matplotlib)."""
    from gencorres_cli.fsutil import atomic_path
    from gencorres_cli.io import read_map, read_shape
    from gencorres_cli.render import mesh_strip_png, template_colors
    from gencorres_cli.run import Run

    run = Run(run_dir)
    all_names = run.names()
    if not (run.path / "maps").is_dir():
        raise GencorresError(f"{run_dir}: no RUN/maps/ yet; finish `gencorres fit` first")
    unknown = [n for n in names if n not in all_names]
    if unknown:
        raise click.BadParameter(f"not shapes of {run_dir}: {', '.join(unknown)}")
    if not names:
        pick = np.unique(np.linspace(0, len(all_names) - 1, min(max_shapes, len(all_names)))
                         .round().astype(int))
        names = [all_names[i] for i in pick]
    tmpl = read_shape(run.stage(2) / "template.ply")
    colors = template_colors(tmpl.V)
    meshes, cols, titles = [(tmpl.V, tmpl.F)], [colors], ["template"]
    entries = {e["name"]: e for e in run.inputs()["shapes"]}
    for n in names:
        shape = read_shape(entries[n]["source"], n)
        m = read_map(run.path / "maps" / f"{n}.txt", len(shape.V), len(tmpl.V))
        if shape.F is None:  # a point cloud: show its generated mesh, coloured as the template
            gen = read_shape(run.path / "shapes" / f"{n}.ply")
            meshes.append((gen.V, gen.F))
            cols.append(colors)
        else:
            meshes.append((shape.V, shape.F))
            cols.append(colors[m])
        titles.append(n)
    with atomic_path(out) as tmp:
        tmp.write_bytes(mesh_strip_png(meshes, titles, colors=cols))
    echo(f"wrote {out}: the template and {len(names)} shapes")


# ----------------------------------------------------------------------------- entry point

def main(argv=None):
    args = sys.argv[1:] if argv is None else list(argv)
    debug = "--debug" in args
    try:
        rc = cli.main(args=args, prog_name="gencorres", standalone_mode=False)
    except click.exceptions.Exit as exc:
        sys.exit(exc.exit_code)
    except click.ClickException as exc:  # usage errors: exit 2
        exc.show()
        sys.exit(exc.exit_code)
    except (click.Abort, KeyboardInterrupt):
        click.echo("gencorres: interrupted", err=True)
        sys.exit(130)
    except GencorresError as exc:
        if debug:
            traceback.print_exc()
        click.echo(f"gencorres: error: {exc}", err=True)
        sys.exit(1)
    except Exception as exc:  # noqa: BLE001 - the one place that turns bugs into a message
        if debug:
            traceback.print_exc()
        click.echo(f"gencorres: error: {type(exc).__name__}: {exc} "
                   "(run with --debug for the traceback)", err=True)
        sys.exit(1)
    sys.exit(rc if isinstance(rc, int) else 0)
