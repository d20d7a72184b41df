"""The `gencorres` command line: option parsing and printing over the Python API
(gencorres/api.py), which does the work.

Exit codes: 0 success, 1 a failed run or unusable input (one-line reason; the traceback
with --debug), 2 a usage error (a bad option, a missing path), 130 interrupted (what was
done is saved; the line printed says how to continue).
"""

from __future__ import annotations

import logging
import os
import shlex
import statistics
import sys
import traceback
from pathlib import Path

import click

from gencorres import __version__, progress
from gencorres.errors import GencorresError

log = logging.getLogger("gencorres")

CONTEXT = {"help_option_names": ["-h", "--help"], "max_content_width": 100}
RESUMABLE = ("fit", "implicit", "refine", "register")


class _Ordered(click.Group):
    """Commands listed in the order of a session (inspect, fit, match, ...), not A-Z."""

    ORDER = ("inspect", "fit", "match", "eval", "show", "synth", "implicit", "register",
             "refine", "interpolate")

    def list_commands(self, ctx):
        return sorted(self.commands, key=lambda n: (self.ORDER + (n,)).index(n))


@click.group(cls=_Ordered, context_settings=CONTEXT)
@click.version_option(__version__, "--version", prog_name="gencorres")
@click.option("-v", "--verbose", count=True, help="More log output (-vv for debug level).")
@click.option("-q", "--quiet", is_flag=True,
              help="Only errors: no progress bars, no summaries.")
@click.option("--debug", is_flag=True, help="Show the Python traceback of a failure.")
@click.option("--threads", type=click.IntRange(1), default=None, envvar="GENCORRES_THREADS",
              help="CPU cores this command uses: torch's threads, numpy's and scipy's BLAS "
                   "threads and stage II's parallel fits together [default: all; env "
                   "GENCORRES_THREADS]. Two jobs on one machine: give each its share "
                   "(--threads 1 each on 2 cores), or their thread pools spin against "
                   "each other.")
def cli(verbose: int, quiet: bool, debug: bool, threads: int | None):
    """Dense, consistent correspondences across a collection of deformable shapes
    (GenCorres, ICLR 2024).

    \b
    Typical session:
      gencorres inspect scans/                  check every file before any work
      gencorres fit scans/ --out run/           stages I-III, the check; run/shapes, maps
      gencorres match a b a2b.txt --model run/  the map between two shapes (or new files)
      gencorres show run/ --out show.png        the correspondences as colours
    \b
    With ground truth:
      gencorres synth data/ --n 20 --seed 0     make a ground-truth set of humans
      gencorres eval run/ --gt data/            template-to-all and all-pairs errors
      gencorres eval faust data/ --maps maps/   score map files Y__X.txt
    \b
    One stage at a time (what `fit` runs in order):
      gencorres implicit, gencorres register, gencorres refine, gencorres check

    Run `gencorres COMMAND --help` for the options of each command. A fit stopped by
    Ctrl-C saves a checkpoint; the same command with --resume continues it.
    """
    level = logging.ERROR if quiet else [logging.WARNING, logging.INFO, logging.DEBUG][
        min(verbose, 2)]
    logging.basicConfig(level=level, format="%(levelname)s: %(message)s", stream=sys.stderr)
    progress.QUIET = quiet
    if threads:
        from gencorres.training import limit_threads

        os.environ["GENCORRES_THREADS"] = str(threads)  # stage II's workers read it
        limit_threads(threads)


def echo(msg: str = ""):
    """A result line on stdout (not under --quiet)."""
    if not progress.QUIET:
        click.echo(msg)


def plural(n: int, word: str, many: str | None = None) -> str:
    """'1 shape', '2 shapes' ('1 vertex', '2 vertices' with ``many``)."""
    return f"{n} {word if n == 1 else (many or word + 's')}"


def device_option(f):
    return click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto",
                        show_default=True,
                        help="Where the networks run (auto: CUDA if there is one).")(f)


def run_argument(f):
    return click.argument("run_dir", metavar="RUN", type=click.Path(
        exists=True, file_okay=False, path_type=Path))(f)


def _refine_option(f):
    return click.option(
        "--refine", type=click.Choice(["zoomout", "none"]), default=None,
        help="Refine each map by ZoomOut started from the generator's map, keeping it where "
             "an orientation and distortion check passes; over many pairs (eval), then "
             "replace each by the consensus of the paths through the other shapes ('none': "
             "the generator's map as it is) [default: the run's [maps] refine, zoomout].")(f)


def _geodesics_option(f):
    return click.option("--geodesics", type=click.Choice(["heat", "exact", "dijkstra"]),
                        default="heat", show_default=True,
                        help="Geodesic distances: heat method (near-exact, fast), exact MMP "
                             "(slow), edge-graph Dijkstra (the floor).")(f)


def _ablation_options(f):
    f = click.option("--arap-only", is_flag=True,
                     help="Ablation: L_bar = L_arap (no ACAP term).")(f)
    f = click.option("--no-cycle", is_flag=True, help="Ablation: stage I without r_cyc.")(f)
    f = click.option("--no-geo", is_flag=True, help="Ablation: stage I without r_geo.")(f)
    return f


def _augment_options(f):
    f = click.option("--augment-from", "augment_from", type=click.Path(
        exists=True, file_okay=False, path_type=Path), default=None,
        help="A folder of your own unlabelled shapes of the category (same frame and units "
             "as SCANS) that stages I and II also learn from; they get no outputs.")(f)
    f = click.option("--augment", "augment", type=click.IntRange(0), default=None,
                     help="Add N synthetic human bodies (anny; the synth extra) to stages "
                          "I and II as stepping stones, placed in the inputs' own frame "
                          "(size, up axis, headings): the paper's remedy for few shapes. "
                          "Stage I keeps the steps its epochs would take without them.")(f)
    return f


def _config_option(f):
    return click.option("--config", "config_file", type=click.Path(
        exists=True, dir_okay=False, path_type=Path),
        help="TOML file overriding any value of the profile (RUN/config.toml lists every "
             "key).")(f)


# ----------------------------------------------------------------------------- inspect

@cli.command()
@click.argument("scans", nargs=-1, required=True, type=click.Path(exists=True, path_type=Path))
def inspect(scans):
    """Check shape files: one line per file with its kind, counts, size and problems.

    SCANS are folders or files (.ply .obj .off .stl meshes; .ply .pcd .xyz .pts .npy point
    clouds). Exits with 1 if any file is unusable, naming each and the reason (with -q, only
    those lines are printed). A usable file may carry a note of what the fit will make of
    it: a mesh's handles and holes (merged limbs, scan holes: the fit copes, a template with
    them would carry them into every fit), a point cloud's share of points that the surface
    through them (screened Poisson, the normals estimated where the file has none) leaves
    off (a hand or a limb cut off: stage I learns the body without it)."""
    from gencorres.io import file_size_str, scan_folder

    bad = 0
    for target in scans:
        report = scan_folder(target)
        width = max([len(p.name) for p, _ in report.entries] + [8])
        for path, shape in report.entries:
            if shape is None:
                reasons = "; ".join(report.problems[str(path)])
                click.echo(f"{path.name:<{width}}  {'-':<6}  {'':>8}  {'':>8}  "
                           f"{file_size_str(path):>9}  UNUSABLE: {reasons}")
                bad += 1
            else:
                faces = f"{len(shape.F)} f" if shape.F is not None else "-"
                note = _inspect_note(shape) if not progress.QUIET else ""
                echo(f"{path.name:<{width}}  {shape.kind:<6}  {len(shape.V):>6} v  "
                     f"{faces:>8}  {file_size_str(path):>9}  ok{note}")
        for path in report.ignored:
            echo(f"{path.name:<{width}}  ignored: not a shape format")
        for where, reasons in report.problems.items():
            if where == str(target) and not report.entries:
                click.echo(f"{target}: UNUSABLE: {'; '.join(reasons)}")
                bad += 1
    if bad:
        raise GencorresError(f"{plural(bad, 'unusable file')}")


def _inspect_note(shape) -> str:
    """What `inspect` adds to a usable file's line: a mesh's handles and holes, a cloud's
    share of points its Poisson surface leaves off (above models/meshing.LEFT_OFF_WARN);
    "" where there is nothing to say."""
    from gencorres.geometry.mesh import handles_and_holes
    from gencorres.models.meshing import LEFT_OFF_WARN, cloud_mesh, points_left_off

    if shape.F is not None:
        g, b = handles_and_holes(shape.V, shape.F)
        return f" ({plural(g, 'handle')}, {plural(b, 'hole')})" if g or b else ""
    if len(shape.V) < 100:
        return ""
    mesh = cloud_mesh(shape.V, shape.N)
    left = 1.0 if mesh is None else points_left_off(mesh, shape.V)
    if left <= LEFT_OFF_WARN:
        return ""
    how = "its normals" if shape.N is not None else "normals estimated"
    return (f" (its Poisson surface, {how}, leaves {100 * left:.0f} % of the points off: a "
            "hand or a limb cut off, which stage I then learns the body without; outward "
            "normals in the file, PLY nx ny nz, or denser points avoid this)")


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
@click.option("--poses", type=click.Choice(["mild", "hard"]), default="mild", show_default=True,
              help="mild: standing bodies in everyday poses, facing about the same way. "
                   "hard: kneel, lunge, bend over, sit, lie, kick, arms crossed; builds from "
                   "slim to heavy; any heading (the benchmark that real scans call for).")
@click.option("--samples", type=click.IntRange(10), default=5000, show_default=True,
              help="Template points with ground truth (fewer: a faster `eval`, which "
                   "computes one geodesic row per sampled vertex).")
@click.option("--people", type=click.IntRange(0), default=0, show_default=True,
              help="0: every shape its own body in its own pose. K (dividing N): K people "
                   "who each take the same N/K poses, as in FAUST (shapes 0..N/K-1 are "
                   "person 0), so an unusual pose comes once per person.")
@click.option("--force", is_flag=True, help="Replace an earlier, different synthetic set.")
def synth(out, n, seed, points, noise, vertices, samples, poses, people, force):
    """Make a deformable-human collection with ground truth, offline, from `anny`.

    Writes the FAUST_r layout: OUT/off/NAME.off, OUT/corres/NAME.vts (1-based vertex per
    template sample), OUT/corres/NAME.sym.vts (for the mirrored template), OUT/meta.json.
    Bodies vary in gender, age (adults), weight, muscle, height and proportions; poses in
    limbs, spine and neck, with some arms-up, squat and step poses. A set already made with
    the same options is kept (so a command line that makes one can be run again). The
    first run builds anny's model cache (about a minute)."""
    from gencorres.synth import prepare_dir, synthesize

    resolved = {"n": n, "seed": seed, "points": points, "target_vertices": vertices,
                "poses": poses, "template_samples": samples, "people": people,
                "noise_m": noise if noise is not None else (0.003 if points else 0.0)}
    if prepare_dir(out, force, resolved) == "same":
        echo(f"{out} already holds this synthetic set ({plural(n, 'shape')}, seed {seed}); "
             "kept")
        return
    bars = []

    def step(i, total):  # the bar starts once the body model is loaded
        if not bars:
            bars.append(progress.bar(total, "synth", unit="shape"))
        bars[0].update(1)

    try:
        meta = synthesize(out, n, seed, points=points, noise=noise, target_vertices=vertices,
                          progress=step, poses=poses, samples=samples, people=people)
    finally:
        for b in bars:
            b.close()
    t = meta["_timing"]
    echo(f"wrote {plural(n, 'shape')} to {out} ({meta['template_samples']} template samples; "
         f"{t['per_shape_s']:.2f} s per shape, model {t['model_s']:.1f} s)")


# ----------------------------------------------------------------------------- eval

class _EvalGroup(click.Group):
    """`gencorres eval RUN --gt DIR` and `gencorres eval faust DIR ...`: anything but the
    `faust` subcommand (or a run folder that happens to be called faust) is a run."""

    RUN_COMMAND = "__run__"

    def parse_args(self, ctx, args):
        if args and args[0] not in CONTEXT["help_option_names"]:
            first = args[0]
            if first != "faust" or (Path(first) / "inputs.json").is_file():
                args = [self.RUN_COMMAND, *args]
        return super().parse_args(ctx, args)

    def format_help(self, ctx, formatter):
        super().format_help(ctx, formatter)
        run_cmd = self.commands[self.RUN_COMMAND]
        with click.Context(run_cmd, info_name="eval", parent=ctx.parent) as sub:
            rows = [r for r in (p.get_help_record(sub) for p in run_cmd.get_params(sub)
                                if isinstance(p, click.Option) and p.name != "help") if r]
        with formatter.section("Options of `gencorres eval RUN`"):
            formatter.write_dl(rows)


@cli.group("eval", cls=_EvalGroup, context_settings=CONTEXT)
def eval_group():
    """Score correspondences against ground truth (geodesic errors, x100 of sqrt(area)).

    \b
      gencorres eval RUN --gt DIR                template-to-all and all-pairs errors of a run
      gencorres eval faust DIR --model RUN       the standard protocol on a fitted run
      gencorres eval faust DIR --maps MAPS       the standard protocol on map files Y__X.txt
    DIR is in the FAUST_r layout (DIR/off/NAME.off, DIR/corres/NAME.vts). Every report
    folder holds report.json, pairs.csv, curve.png and worst_pairs.png."""


def _score_line(s: dict) -> str:
    line = (f"mean {s['mean_x100']:.2f}  median {s['median_x100']:.2f}  "
            f"share > 10: {100 * s['share_above_10']:.1f}%")
    line += f"  (mean {s['mean_cm']:.2f} cm)" if "mean_cm" in s else ""
    cover = s.get("coverage", 1.0)  # < 1 where maps mark points with no counterpart
    return line + (f"  coverage {100 * cover:.1f}%" if cover < 1.0 else "")


def _print_score(summary: dict, warn: bool = True):
    gen = summary.get("generator")
    echo(("  final maps:       " if gen else "") + _score_line(summary))
    if gen:
        echo("  generator's maps: " + _score_line(gen) + f"  ({summary['out']}/generator)")
    fits = summary.get("stage2")
    if fits:  # stage III learnt from the fits made again from the maps: stage II's own
        echo("  stage II's fits:  " + _score_line(fits) + f"  ({summary['out']}/stage2)")
    if summary.get("failed_shapes"):
        bad = summary["failed_shapes"]
        rest = summary["without_failed"]
        head = (f"  without the {plural(len(bad), 'shape')} whose fit failed "
                f"({', '.join(bad[:6])}{' ...' if len(bad) > 6 else ''}): ")
        if not rest.get("pairs"):
            echo(head + "no pair left")
        else:
            gen_rest = (gen or {}).get("without_failed", {})
            echo(head + f"{rest['pairs']} pairs, final mean {rest['mean_x100']:.2f}"
                 + (f", generator's {gen_rest['mean_x100']:.2f}" if gen_rest.get("pairs")
                    else ""))
    ref = summary.get("refinement") or {}
    if ref:
        echo(f"  ZoomOut refinement kept for {ref['zoomout_kept']} of {ref['pairs']} pairs"
             + (f"; the generator's own maps for the {ref['generator_kept']} with a point "
                "cloud ([maps] points)" if ref.get("generator_kept") else "")
             + (f"; consensus of {ref['consensus_paths']} paths per pair, "
                f"{ref['consensus_moved']:.0%} of the vertices moved"
                if "consensus_paths" in ref else "") + f" (per pair: {summary['out']}/refine.csv)")
    if warn:  # every group of one eval names the same shapes (measured over all its maps)
        _warn_disagreeing(ref.get("disagreeing", []), ref.get("disagreement", {}),
                          "no path of the consensus; [maps] disagree")
    echo(f"  report: {summary['out']}/report.json, pairs.csv, curve.png, worst_pairs.png")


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
    (--maps) or a fitted run (--model)."""
    from gencorres import api

    if (mapdir is None) == (run_dir is None):
        raise click.UsageError("give exactly one of --maps and --model")
    if mapdir is not None and refine is not None:
        raise click.UsageError("--refine applies to --model; map files are scored as they are")
    try:
        summary = api.evaluate_protocol(data, maps=mapdir, model=run_dir, shapes=shapes,
                                        pairs=pairs, geodesics=geodesics, refine=refine,
                                        out=out)
    except ValueError as exc:
        raise click.BadParameter(str(exc))
    kind = {"190": "unordered", "380": "ordered", "400": "ordered, with self-pairs"}.get(
        pairs, f"from {pairs}")
    shown = summary["shapes"]
    echo(f"pairs: {summary['pairs']} ({kind}) over {len(shown)} shapes ({shown[0]} .. "
         f"{shown[-1]}); geodesics: {geodesics}")
    _print_score(summary)


@eval_group.command(_EvalGroup.RUN_COMMAND, hidden=True)
@run_argument
@click.option("--gt", "data", required=True,
              type=click.Path(exists=True, file_okay=False, path_type=Path),
              help="Ground truth in the FAUST_r layout for the run's shapes (same names).")
@_geodesics_option
@_refine_option
@click.option("--pairs", default="all", show_default=True,
              help="all (template-to-all and every unordered pair), template (template-to-all "
                   "only), or a number N: template-to-all and N random pairs (--seed).")
@click.option("--seed", type=int, default=0, show_default=True,
              help="The draw of --pairs N.")
@click.option("--out", "out", type=click.Path(path_type=Path), default=None,
              help="Report folder [default: RUN/eval].")
def eval_run(run_dir, data, geodesics, refine, pairs, seed, out):
    """Template-to-all and all-pairs errors of a fitted RUN against the ground truth DIR.

    Template-to-all: every shape mapped to the template input (the paper's DFAUST protocol);
    all pairs: the unordered pairs i < j of the shapes with ground truth (map i -> j).

    Every refined map is replaced by the consensus of the paths through the other shapes;
    a shape whose maps disagree with those paths ([maps] disagree: the median over its
    pairs, in bounding-box diagonals) is named on stderr and left out of the paths, as a
    shape whose fit failed is (report.json: refinement.disagreement per shape)."""
    from gencorres import api

    try:
        results = api.evaluate(run_dir, data, geodesics=geodesics, refine=refine, out=out,
                               pairs=pairs, seed=seed)
    except ValueError as exc:
        raise click.BadParameter(str(exc), param_hint="--pairs")
    for k, (group, summary) in enumerate(results.items()):
        echo(f"{group} ({summary['pairs']} pairs):")
        _print_score(summary, warn=k == len(results) - 1)


# ----------------------------------------------------------------------------- stages

def _print_stage1(report: dict, out: Path):
    mc = report["mean_chamfer_pct_height"]
    if report.get("already_done"):
        echo(f"stage I already done in {out} (mean Chamfer {mc:.2f}% of height); --force to "
             "redo")
        return
    echo(f"stage I done in {report['train_seconds']:.0f} s: {plural(report['shapes'], 'shape')}"
         f", mean Chamfer {mc:.2f}% of height" if mc is not None else "stage I done: no surfaces")
    if report["no_surface"]:
        log.warning("no surface decoded for %s", ", ".join(report["no_surface"]))


@cli.command()
@click.argument("scans", type=click.Path(exists=True, path_type=Path))
@click.option("--out", "out", required=True, type=click.Path(path_type=Path),
              help="The run folder.")
@click.option("--profile", type=click.Choice(["quick", "paper", "tiny"]), default="quick",
              show_default=True, help="Sizes: quick (this CPU), paper (GPUs), tiny (tests).")
@_config_option
@device_option
@click.option("--resume", is_flag=True, help="Continue from the last checkpoint.")
@click.option("--force", is_flag=True, help="Start stage I over (or reuse a non-run folder).")
@_ablation_options
@_augment_options
@click.option("--epochs", type=click.IntRange(1), default=None, help="Override the epochs.")
def implicit(scans, out, profile, config_file, device, resume, force, no_geo, no_cycle,
             arap_only, augment, augment_from, epochs):
    """Stage I: learn the implicit shape generator of SCANS (a folder of meshes or point
    clouds) with the induced-correspondence regularizers r_geo and r_cyc.

    Every file is validated first. Writes RUN/stage1/: cached samples, checkpoint.pt,
    loss.csv (the losses per epoch), latents.npz and report.json (reconstruction Chamfer
    per shape, in % of its height). A finished stage is not redone unless --force."""
    from gencorres import api

    report = api.implicit(scans, out, profile=profile, config=config_file, resume=resume,
                          force=force, device=device, epochs=epochs, geo=not no_geo,
                          cycle=not no_cycle, arap_only=arap_only, augment=augment,
                          augment_from=augment_from)
    _print_stage1(report, out)


@cli.command()
@run_argument
@click.argument("a")
@click.argument("b")
@click.option("--steps", type=click.IntRange(2), default=8, show_default=True,
              help="Shapes along the latent line, A and B included.")
@click.option("--out", "out", required=True, type=click.Path(path_type=Path),
              help="Folder for the meshes (interp_KK.ply) and strip.png.")
@click.option("--grid", type=click.IntRange(8), default=None,
              help="Marching-cubes grid [default: the run's].")
@device_option
def interpolate(run_dir, a, b, steps, out, grid, device):
    """Decode shapes on stage I's latent line from A to B (names of shapes in RUN), in the
    inputs' frame, plus one PNG strip of them."""
    from gencorres import api

    meshes = api.interpolate(run_dir, a, b, steps=steps, out=out, grid=grid, device=device)
    echo(f"wrote {plural(len(meshes), 'mesh', 'meshes')} and strip.png to {out}")


@cli.command()
@run_argument
@click.option("--template", "template_file", type=click.Path(exists=True, dir_okay=False,
                                                              path_type=Path),
              help="Template mesh, in any orientation and size (placed on the inputs' "
                   "reference like an input) [default: the cleanest input near the "
                   "medoid of the latents].")
@click.option("--workers", type=click.IntRange(1), default=None,
              help="Parallel shape fits [default: the number of cores].")
@click.option("--steps", type=click.IntRange(0), default=None,
              help="Intermediate shapes on each latent line (the paper: 10).")
@click.option("--knn", type=click.IntRange(1), default=None,
              help="Neighbours in the fallback graph (the paper: 25).")
@device_option
def register(run_dir, template_file, workers, steps, knn, device):
    """Stage II: carry a template to every input of RUN along the implicit generator's
    latent lines (after stage I), each fit that passes the quality test (residual,
    coverage, distortion, geodesic distortion, rival starts) refitted from its nearest
    passed neighbours' fits ([stage2] neighbour_refits: a refit that passes and scores
    lower replaces it), and the kNN-graph fallback for the shapes whose fit fails. Last
    ([stage2] from_maps, on in the quick and paper profiles), every fit made again from
    the collection's maps: each shape's map to the template's input refined by ZoomOut and
    voted on through the other shapes, as `eval`'s maps are, and the template deformed as
    rigidly as possible onto where it puts the template's vertices; stage III learns
    from these.

    Each shape's fit is written as soon as it is done; a stopped run resumes where it
    stopped. Writes RUN/stage2/: shapes/NAME.ply (template topology, stage II's own fits),
    maps/NAME.txt (each input vertex -> template vertex), mapped/NAME.npz (the fits made
    again from the maps), report.json."""
    from gencorres import api

    report = api.register(run_dir, template=template_file, workers=workers, steps=steps,
                          knn=knn, device=device)
    echo(f"stage II done in {report['seconds']:.0f} s: {report['passed']} of {report['total']}"
         f" shapes pass the quality test; fallback tried for {report['fallback_tried']}, "
         f"used for {report['fallback_used']}; refits from neighbours kept for "
         f"{report.get('neighbour_refits_kept', 0)}; template {report['template']}")
    made = report.get("from_maps") or {}
    if "skipped" in made:
        echo(f"fits made again from the maps: skipped ({made['skipped']})")
    elif made:
        echo(f"fits made again from {made['pairs']} maps in {made['seconds']:.0f} s")


@cli.command()
@run_argument
@click.option("--resume", is_flag=True, help="Continue from the last checkpoint.")
@click.option("--force", is_flag=True, help="Start stage III over.")
@device_option
def refine(run_dir, resume, force, device):
    """Stage III: learn the mesh generator on the template (after stage II): regressed onto
    the stage II fits, then refined by Chamfer to the inputs plus the ACAP regularizer r_d
    on its latent Jacobian.

    Writes RUN/stage3/: hierarchy.npz, checkpoint.pt, loss.csv, generator.pt,
    shapes/NAME.ply, maps/NAME.txt and report.json (Chamfer to the inputs, stage II vs III),
    then makes them the run's outputs (RUN/shapes, RUN/maps, RUN/report.json), which
    `match`, `eval` and `show` read: after `refine --force` with an edited
    RUN/config.toml they answer with the new generator."""
    from gencorres import api

    report = api.refine(run_dir, resume=resume, force=force, device=device)
    if report.get("already_done"):
        echo(f"stage III already done in {run_dir}; --force to redo")
        return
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
@_config_option
@click.option("--template", "template_file", type=click.Path(exists=True, dir_okay=False,
                                                             path_type=Path),
              help="Template mesh, in any orientation and size (placed on the inputs' "
                   "reference like an input) [default: the cleanest input near the "
                   "medoid of the latents].")
@click.option("--resume", is_flag=True, help="Continue a stage that was cut off from its last "
                                             "checkpoint (harmless on a new run).")
@click.option("--force", is_flag=True, help="Start the run over (deletes only what gencorres "
                                            "wrote in --out).")
@device_option
@click.option("--workers", type=click.IntRange(1), default=None,
              help="Parallel stage II fits [default: the number of cores].")
@_ablation_options
@click.option("--implicit-only", is_flag=True,
              help="Ablation: stop after stage II (the paper's GenCorres-Imp).")
@_augment_options
@click.option("--epochs", type=click.IntRange(1), default=None,
              help="Override the stage I epochs of the profile (a shorter demo run).")
def fit(scans, out, profile, config_file, template_file, resume, force, device, workers,
        no_geo, no_cycle, arap_only, implicit_only, augment, augment_from, epochs):
    """Correspond every shape of SCANS: stages I (implicit generator), II (template fitting
    along its latent lines) and III (mesh generator), then the check of the maps (`gencorres
    check`: the shapes whose maps disagree with the collection, named on stderr), skipping
    what is finished.

    \b
    Writes, besides the stage folders:
      RUN/shapes/NAME.ply   the generated mesh of each input, in template topology
      RUN/maps/NAME.txt     for each input vertex, its template vertex (0-based)
      RUN/report.json       the stage the outputs come from, the time of each stage, the
                            shapes whose fit failed and those the check named
      RUN/check/            the check's report.json and refine.csv
    Every file of SCANS is validated before any work. Ctrl-C (or SIGTERM) saves a
    checkpoint and stops; the same command with --resume continues, and ends with the
    maps an uninterrupted fit would have made."""
    from gencorres import api

    run = api.fit(scans, out, profile=profile, config=config_file, template=template_file,
                  resume=resume, force=force, device=device, workers=workers, epochs=epochs,
                  geo=not no_geo, cycle=not no_cycle, arap_only=arap_only,
                  implicit_only=implicit_only, augment=augment, augment_from=augment_from)
    _fit_summary(out, run.report())


def _fit_summary(out: Path, report: dict):
    from gencorres.run import Run

    aug = report.get("augmentation_shapes")
    echo(f"gencorres fit: {plural(report['shapes'], 'shape')} in {out} (outputs from "
         f"{report['outputs_from']}; template {report['template']}"
         + (f"; learnt with {plural(aug, 'augmentation shape')}" if aug else "") + ")")
    # the alignment's time, as it recorded it (publish copies it into "alignment"), first
    align_s = report.get("alignment", {}).get("seconds")
    secs = {**({} if align_s is None else {"alignment": align_s}), **report["seconds"]}
    if secs:
        echo("  time: " + ", ".join(f"{k} {v / 60:.1f} min" for k, v in secs.items())
             + f"; total {sum(secs.values()) / 60:.1f} min")
    made = report.get("stage2_from_maps")
    for key, label in (("stage1_chamfer_pct_height", "stage I reconstruction"),
                       ("stage2_chamfer_pct_height",
                        "the fits stage III's last round learnt from"
                        if report.get("stage3_rounds") else
                        "stage II fit" + (" (made again from the maps)" if made else "")),
                       ("stage3_chamfer_pct_height", "stage III fit")):
        if key in report:
            echo(f"  {label}: Chamfer {report[key]:.3f}% of height")
    al = report.get("alignment") or {}
    if al.get("reference"):
        echo(f"  alignment: every shape turned onto {al['reference']} ("
             + ", ".join(f"{k} {v}" for k, v in al.get("chosen", {}).items())
             + (f"; placed again from another shape: {', '.join(al['second_opinions'])}"
                if al.get("second_opinions") else "")
             + (f"; turned upright: {', '.join(al['upright'])}" if al.get("upright") else "")
             + (f"; tipped against the others' up axis: {', '.join(al['tipped'])}"
                if al.get("tipped") else "")
             + (f"; turned round: {', '.join(al['turned_round'])}"
                if al.get("turned_round") else "")
             + (f"; facing either way: {', '.join(al['facing_unsure'])}"
                if al.get("facing_unsure") else "")
             + f"; {out}/inputs.json)")
    hyp = report.get("stage2_hypotheses")
    if hyp:
        echo("  stage II fits kept: " + ", ".join(f"{k} {v}" for k, v in sorted(
            hyp.items(), key=lambda kv: -kv[1])) + f" (per shape: {out}/stage2/report.json)")
    if made:
        echo(f"  stage II fits made again from {made['pairs']} maps; moved most: "
             + ", ".join(f"{n} {d:.3f}" for n, d in made["moved_most"])
             + f" of sqrt(area) (stage II's own: {out}/stage2/shapes)")
    for r in report.get("stage3_rounds") or []:
        echo(f"  stage III round {r['round']} learnt from the fits made again from "
             f"{r['pairs']} maps of round {r['round'] - 1}; moved most: "
             + ", ".join(f"{n} {d:.3f}" for n, d in r["moved_most"]) + " of sqrt(area)")
    echo(f"  shapes: {out}/shapes/NAME.ply   maps: {out}/maps/NAME.txt")
    _warn_failed(report.get("failed") or {}, out)
    chk = Run(out).check_report()
    if chk is not None and not chk.get("skipped"):
        echo(f"  check: {chk['pairs']} maps voted on ({out}/check/report.json)")
        _report_check(chk, out)
    echo(f"  next: gencorres match A B a2b.txt --model {out}")


def _warn_failed(failed: dict, out: Path):
    """Name every shape whose fit failed, with why, on stderr."""
    if not failed:
        return
    click.secho(f"warning: the template fit of {plural(len(failed), 'shape')} failed; their "
                "maps are published but not to be trusted (details: "
                f"{out}/stage2/report.json):", fg="yellow", err=True)
    for name, why in failed.items():
        click.secho(f"  {name}: {'; '.join(why)}", fg="yellow", err=True)


def _warn_disagreeing(named, median: dict, where: str):
    """Name every shape whose maps disagree with the paths through the other shapes, with
    its median and the collection's, on stderr."""
    if not named:
        return
    typical = statistics.median(median.values()) if median else float("nan")
    click.secho(f"warning: the maps of {plural(len(named), 'shape')} disagree with the paths "
                f"through the other shapes: a fit wrong in silence? ({where})", fg="yellow",
                err=True)
    for n in named:
        click.secho(f"  {n}: {median.get(n, float('nan')):.3f} of the diagonal (the "
                    f"collection's median {typical:.3f})", fg="yellow", err=True)


# ----------------------------------------------------------------------------- check

@cli.command()
@run_argument
@click.option("--force", is_flag=True, help="Check again though the outputs were checked.")
def check(run_dir, force):
    """Check a fitted run's maps against each other, without ground truth (`fit` runs it
    last): each shape is mapped to a few others, every map refined as `eval`'s are and
    voted on by the paths through the other shapes; a shape whose maps land far from those
    paths in most of its pairs ([maps] disagree, in bounding-box diagonals) is named, a
    fit wrong in silence. `match` then warns about its maps as about a failed fit's.

    \b
    Which pairs: every pair among [maps] check_hubs shapes spread over the collection
    (stage I's codes), and each other shape with its check_links nearest of them (12
    shapes: 44 maps; a few seconds each). Writes RUN/check/report.json (every shape's
    median, the named ones, the shapes too few pairs could judge) and refine.csv, and the
    named shapes into RUN/report.json. Exit status 0 whatever it finds; the names go to
    stderr."""
    from gencorres import api

    report = api.check(run_dir, force=force)
    if report.get("skipped"):
        echo(f"check skipped: {report['skipped']}")
        return
    if report.get("already_done"):
        echo(f"check already done for these outputs of {run_dir}; --force to redo")
    else:
        echo(f"check done in {report['seconds']:.0f} s: {report['pairs']} pairs over "
             f"{plural(len(report['disagreement']), 'shape')} ({run_dir}/check/report.json)")
    _report_check(report, run_dir)


def _report_check(report: dict, out: Path):
    """The check's findings: the named shapes (stderr), the shapes it could not judge."""
    named = report.get("disagreeing") or {}
    failed = set(report.get("failed", []))
    rest = [m for n, m in report.get("disagreement", {}).items() if n not in failed]
    if not named and rest:
        echo(f"  maps consistent: no shape above {report['threshold']:g} of the diagonal "
             f"(highest {max(rest):.3f}" + (", not counting the failed fits named above)"
                                            if failed else ")"))
    if report.get("unchecked"):
        echo(f"  not judged (too few maps voted on): {', '.join(report['unchecked'])}")
    _warn_disagreeing(sorted(named), report.get("disagreement", {}),
                      f"`gencorres check`; {out}/check/report.json")


# ----------------------------------------------------------------------------- match

@cli.command()
@click.argument("a")
@click.argument("b")
@click.argument("out", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--model", "run_dir", required=True,
              type=click.Path(exists=True, file_okay=False, path_type=Path),
              help="A finished run (`gencorres fit`).")
@device_option
@_refine_option
@click.option("--paths", type=click.IntRange(0), default=None,
              help="How many other shapes' paths A -> C -> B vote on the map beside the "
                   "check's maps, where A or B is a shape of the run (0: the pair's refined "
                   "map alone). [default: the run's [maps] match_paths, 4]")
def match(a, b, out, run_dir, device, refine, paths):
    """The map from shape A to shape B: line i of OUT is the 0-based vertex of B matching
    vertex i of A (an int array if OUT ends in .npy).

    A and B are names of shapes in the run, or files of new shapes of the same category.
    Both are checked before any work. A new shape is encoded, the template is carried to it
    and the mesh generator's latent is fitted to it (about four minutes each on a 2-core
    CPU, quick profile; progress is shown).

    The map goes through the generated meshes of A and B, then ZoomOut refines it (a few
    seconds; --refine none skips it) and the refined map is kept unless it is mirrored or
    more than twice as distorted as the generator's; the line printed says which. Where A
    or B is a shape of the run, the map is then voted on as `eval`'s maps are, with the
    paths through other shapes of the run (the check's refined maps, and the legs to
    --paths more shapes, refined then: about half a minute on 5k-vertex scans)."""
    from gencorres import api

    if out.parent != Path("") and not out.parent.is_dir():
        raise click.BadParameter(f"{out.parent} is not a folder", param_hint="OUT")
    idx, info = api.match(run_dir, a, b, refine=refine, device=device, paths=paths,
                          return_info=True)
    if "distortion_after" in info:
        echo(f"ZoomOut refinement {'kept' if info['kept'] else 'rejected'}: geodesic "
             f"distortion {info['distortion_before']:.4f} -> {info['distortion_after']:.4f}, "
             f"moved {info['moved']:.3f}")
    if info.get("via"):
        echo(f"voted on with {plural(info['via'], 'path')} through other shapes: "
             f"{100 * info.get('changed', 0):.1f} % of the vertices moved"
             + ("; the generator's own map voted too" if info.get("generator_voted") else ""))
    if "generator_kept" in info:  # a pair with a point cloud ([maps] points)
        moved = (f": the refinement moved it by {info['points_moved']:.2f} (x100 sqrt(area); "
                 "[maps] points_moved)" if "points_moved" in info else "")
        echo(("the generator's own map kept" if info["generator_kept"]
              else "the refined map kept") + moved)
    if out.suffix.lower() == ".npy":
        import numpy as np

        from gencorres.fsutil import atomic_path

        with atomic_path(out) as tmp:
            np.save(tmp, idx)
    else:
        from gencorres.io import write_map

        write_map(out, idx)
    echo(f"wrote {out}: {plural(len(idx), 'vertex', 'vertices')} of {a} -> vertices of {b}")


# ----------------------------------------------------------------------------- show

@cli.command()
@run_argument
@click.argument("names", nargs=-1)
@click.option("--out", "out", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="The PNG file to write.")
@click.option("--max", "max_shapes", type=click.IntRange(1), default=6, show_default=True,
              help="Shapes shown when no NAMES are given (spread over the run).")
@click.option("--up", type=click.Choice(["auto", "x", "y", "z"]), default="auto",
              show_default=True,
              help="The vertical axis of the data (auto: the collection's longest extent; "
                   "FAUST is y-up, `synth` z-up).")
def show(run_dir, names, out, max_shapes, up):
    """Picture of a fitted run: the template and the input shapes NAMES side by side, front
    (top row) and back (bottom row), the template's smooth colours carried onto each input
    through its map (RUN/maps/NAME.txt). A good correspondence shows the same colours on
    the same body parts in every pose; an error shows as a seam or a foreign patch.
    Headless (matplotlib)."""
    from gencorres import api

    api.show(run_dir, names, out=out, max_shapes=max_shapes, up=up)
    shown = len(names) if names else "up to " + str(max_shapes)
    echo(f"wrote {out}: the template and {shown} shapes, front and back")


# ----------------------------------------------------------------------------- entry point

def _continue_hint(args: list[str]) -> str:
    """The command that continues an interrupted one: the same, with --resume."""
    cmd = next((a for a in args if not a.startswith("-")), "")
    if cmd not in RESUMABLE:
        return ""
    again = list(args) + (["--resume"] if cmd != "register" and "--resume" not in args else [])
    return "gencorres " + shlex.join(again)


def _exit(code: int):
    """End the process with ``code``. A rank of a torchrun group leaves the group and ends
    at once (``os._exit``, output flushed first): left to the interpreter's teardown, a
    rank's C++ threads (gloo's) were destroyed still running now and then, the rank aborted
    after its work was done ("terminate called without an active exception", SIGABRT) and
    torchrun failed a finished run."""
    from gencorres import distributed

    if distributed.world_size() > 1:
        distributed.teardown()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    sys.exit(code)


def main(argv=None):
    from gencorres.training import Interrupted

    args = sys.argv[1:] if argv is None else list(argv)
    debug = "--debug" in args
    try:
        rc = cli.main(args=args, prog_name="gencorres", standalone_mode=False)
    except click.exceptions.Exit as exc:
        _exit(exc.exit_code)
    except click.ClickException as exc:  # usage errors: exit 2
        exc.show()
        _exit(exc.exit_code)
    except (Interrupted, click.Abort, KeyboardInterrupt) as exc:
        what = str(exc) if isinstance(exc, Interrupted) else "interrupted"
        click.echo(f"gencorres: {what}", err=True)
        hint = _continue_hint(args)
        if hint:
            click.echo(f"gencorres: to continue: {hint}", err=True)
        _exit(130)
    except GencorresError as exc:
        if debug:
            traceback.print_exc()
        click.echo(f"gencorres: error: {exc}", err=True)
        _exit(1)
    except Exception as exc:  # noqa: BLE001 - the one place that turns bugs into a message
        if debug:
            traceback.print_exc()
        click.echo(f"gencorres: error: {type(exc).__name__}: {exc} "
                   "(run with --debug for the traceback)", err=True)
        _exit(1)
    _exit(rc if isinstance(rc, int) else 0)
