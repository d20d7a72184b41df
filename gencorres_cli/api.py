"""The Python API: every command of the command line as a function (paths or numpy arrays
in; numpy arrays, report dicts and :class:`Run` objects out). The CLI is a thin layer over
it that parses options and prints.

    import gencorres

    run = gencorres.fit("scans/", "run/")                  # stages I, II, III -> Run
    T = gencorres.match(run, "bob_03", "alice_07")         # (n_A,) vertex of B per vertex of A
    T = gencorres.match(run, (V, F), "alice_07")           # a new shape given as arrays
    V_g, F_t = run.generated("bob_03")                     # the fitted mesh, template topology
    scores = gencorres.evaluate(run, "data/")              # geodesic errors vs ground truth

Progress goes to stderr (``gencorres.progress.QUIET = True`` silences it); Ctrl-C or SIGTERM
during a fit saves a checkpoint and raises :class:`Interrupted`.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

from gencorres import augment as augment_mod
from gencorres import config as config_mod
from gencorres import distributed, pipeline, prealign, progress
from gencorres.errors import GencorresError
from gencorres.fsutil import atomic_path, write_json, write_text
from gencorres.run import Run
from gencorres.training import Interrupted, StopOnSignal, pick_device

log = logging.getLogger("gencorres")

__all__ = ["Run", "Interrupted", "fit", "implicit", "register", "refine", "match",
           "evaluate", "evaluate_protocol", "interpolate", "show", "open_run"]


def open_run(run) -> Run:
    """A :class:`Run` for a run folder (a path, or a Run, returned as it is)."""
    return run if isinstance(run, Run) else Run(run)


def _stage1_overrides(geo: bool, cycle: bool, arap_only: bool, epochs) -> dict:
    """The [stage1] values the ablation switches and ``epochs`` set."""
    over = {}
    if not geo:
        over["geo"] = False
    if not cycle:
        over["cycle"] = False
    if arap_only:
        over["arap_only"] = True
    if epochs:
        over["epochs"] = int(epochs)
    return over


# ----------------------------------------------------------------------------- fit

def fit(scans, out, *, profile: str | None = None, config=None, template=None,
        resume: bool = False, force: bool = False, device: str = "auto",
        workers: int | None = None, epochs: int | None = None, geo: bool = True,
        cycle: bool = True, arap_only: bool = False, implicit_only: bool = False,
        augment: int | None = None, augment_from=None) -> Run:
    """Correspond every shape of ``scans`` (a folder or file of meshes / point clouds):
    stages I (implicit generator), II (template fitting along its latent lines) and III
    (mesh generator), skipping what is finished; ``resume`` continues a stage that was cut
    off. ``profile``: quick (this CPU, the default for a new run), paper, tiny; ``config``:
    a TOML file overriding any value. ``geo``/``cycle``/``arap_only``/``implicit_only``:
    the ablations of the paper's Table 2. ``augment``: N synthetic bodies, ``augment_from``:
    a folder of unlabelled shapes, both learnt from in stages I and II without outputs
    (gencorres/augment.py). Returns the run; RUN/shapes, RUN/maps and RUN/report.json hold
    the outputs."""
    from gencorres import stage1, stage2, stage3
    from gencorres.io import require_folder

    pick_device(device)  # --device cuda without CUDA: one line, before any work
    distributed.setup(device)
    out = Path(out)
    over = _stage1_overrides(geo, cycle, arap_only, epochs)
    shapes = require_folder(scans, load_normals=False)
    run = Run(out)
    stored = out / "config.toml"
    if force and run.exists():
        with run.lock():
            if distributed.is_main():
                pipeline.clear(run)
        distributed.barrier()
    if stored.is_file() and profile is None and config is None:
        cfg = config_mod.for_run(run)
        cfg["stage1"].update(over)
    else:
        cfg = config_mod.resolve(profile or "quick", config, {"stage1": over})
    if workers:
        cfg["stage2"]["workers"] = workers
    _set_augment(cfg, augment, augment_from)
    run.initialize(shapes, force=force)
    stages = [(1, "implicit generator", stage1,
               lambda: stage1.train(run, cfg, resume=resume, device=device)),
              (2, "template fitting", stage2,
               lambda: stage2.register(run, cfg["stage2"], template, None, device))]
    if not implicit_only:
        stages.append((3, "mesh generator", stage3,
                       lambda: stage3.refine(run, cfg, resume=resume, device=device)))
    with run.lock(), StopOnSignal(), progress.stages(len(stages) + 1):
        if stored.is_file():
            # how many cores a run uses may change between calls, and how maps between
            # its shapes are refined (used after the fit); nothing else may
            diff = config_mod.differences(config_mod.for_run(run), cfg,
                                          ignore=("workers", "threads", "maps"))
            if diff:
                raise GencorresError(f"{out} was made with another configuration ("
                                     f"{'; '.join(diff[:3])}); use another --out, or --force "
                                     "to start it over")
        distributed.barrier()  # every rank compared with the file before rank 0 writes it
        if distributed.is_main():
            write_text(stored, config_mod.to_toml(cfg))
            augment_mod.ensure(run, cfg)
            prealign.ensure(run, cfg)
        distributed.barrier()
        timings = {}
        for k, name, module, work in stages:
            pipeline.clear_stale(run, k)
            if module.stage_done(run):
                progress.header(k, name, "done before, skipped")
                continue
            progress.header(k, name)
            t = time.perf_counter()
            work()
            timings[f"stage{k}"] = round(time.perf_counter() - t, 1)
        if distributed.is_main():
            pipeline.publish(run, len(stages), timings)
            # the outputs' maps checked against each other: the shapes wrong in silence
            if run.check_report() is not None:
                progress.header(len(stages) + 1, "check of the maps", "done before, skipped")
            elif distributed.world_size() > 1:
                # one process's work (minutes per hundred maps): the other ranks would wait
                # at the barrier past its timeout
                progress.header(len(stages) + 1, "check of the maps",
                                f"not under torchrun; run `gencorres check {run.path}`")
            else:
                progress.header(len(stages) + 1, "check of the maps")
                _check(run)
        distributed.barrier()
    return run


def _set_augment(cfg: dict, augment: int | None, augment_from):
    """--augment N / --augment-from DIR into the [augment] section."""
    if augment is not None:
        cfg["augment"]["n"] = int(augment)
    if augment_from is not None:
        cfg["augment"]["dir"] = str(Path(augment_from).resolve())


def implicit(scans, out, *, profile: str = "quick", config=None, resume: bool = False,
             force: bool = False, device: str = "auto", epochs: int | None = None,
             geo: bool = True, cycle: bool = True, arap_only: bool = False,
             augment: int | None = None, augment_from=None) -> dict:
    """Stage I alone: the implicit generator of ``scans`` with r_geo and r_cyc. Returns the
    stage report (``already_done`` is set when a finished stage was found and kept)."""
    from gencorres import stage1
    from gencorres.io import require_folder

    pick_device(device)  # --device cuda without CUDA: one line, before any work
    distributed.setup(device)
    over = _stage1_overrides(geo, cycle, arap_only, epochs)
    cfg = config_mod.resolve(profile, config, {"stage1": over})
    _set_augment(cfg, augment, augment_from)
    shapes = require_folder(scans, load_normals=False)
    run = Run(out)
    run.initialize(shapes, force=force)
    with run.lock(), StopOnSignal():
        if stage1.stage_done(run) and not resume and not force:
            return {**stage1.stage_done(run), "already_done": True}
        distributed.barrier()
        if distributed.is_main():
            if force and run.stage(1).exists():
                for p in ("checkpoint.pt", "done.json", "report.json", "latents.npz",
                          "loss.csv"):
                    (run.stage(1) / p).unlink(missing_ok=True)
            write_text(run.path / "config.toml", config_mod.to_toml(cfg))
            augment_mod.ensure(run, cfg)
            prealign.ensure(run, cfg)
        distributed.barrier()
        report = stage1.train(run, cfg, resume=resume, device=device)
        why = run.stale(2)
        if why:
            log.warning("%s: `gencorres fit SCANS --out %s` makes stages II and III again "
                        "(they are kept until then)", why, run.path)
        return report


def register(run, *, template=None, workers: int | None = None, steps: int | None = None,
             knn: int | None = None, device: str = "auto") -> dict:
    """Stage II alone (after stage I): the template carried to every input along the latent
    lines, each passed fit refitted from its nearest passed neighbours' fits, and the
    kNN-graph fallback for the fits that fail. Returns the stage report."""
    from gencorres import stage2

    pick_device(device)  # --device cuda without CUDA: one line, before any work
    distributed.setup(device)
    run = open_run(run)
    run.inputs()
    cfg = dict(config_mod.for_run(run)["stage2"])
    if steps is not None:
        cfg["steps"] = steps
    if knn is not None:
        cfg["knn"] = knn
    with run.lock(), StopOnSignal():
        pipeline.clear_stale(run, 2)
        report = stage2.register(run, cfg, template, workers, device)
        why = run.stale(3)
        if why and distributed.is_main() and (run.path / "report.json").is_file():
            # the published outputs were stage III's, made from the fits before these: the
            # run's outputs become these fits until stage III is made again
            pipeline.publish(run, 2, {"stage2": report["seconds"]})
            log.warning("%s; RUN/shapes and RUN/maps are now stage II's, until `gencorres "
                        "refine %s` (or `fit`) makes stage III again", why, run.path)
        distributed.barrier()
        return report


def refine(run, *, resume: bool = False, force: bool = False, device: str = "auto") -> dict:
    """Stage III alone (after stage II): the mesh generator. Returns the stage report
    (``already_done`` set when a finished stage was kept)."""
    from gencorres import stage3

    pick_device(device)  # --device cuda without CUDA: one line, before any work
    distributed.setup(device)
    run = open_run(run)
    run.inputs()
    cfg = config_mod.for_run(run)
    with run.lock(), StopOnSignal():
        pipeline.clear_stale(run, 3)
        if stage3.stage_done(run) and not resume and not force:
            return {**stage3.stage_done(run), "already_done": True}
        distributed.barrier()
        if force and distributed.is_main():
            for p in ("checkpoint.pt", "done.json", "report.json", "generator.pt"):
                (run.stage(3) / p).unlink(missing_ok=True)
        distributed.barrier()
        t = time.perf_counter()
        report = stage3.refine(run, cfg, resume=resume, device=device)
        if distributed.is_main():
            # the run's outputs (RUN/shapes, RUN/maps, RUN/report.json) are this stage III's:
            # `match`, `eval` and `show` read them, and kept from the last one they would
            # answer with a generator that is gone
            pipeline.publish(run, 3, {"stage3": round(time.perf_counter() - t, 1)})
        distributed.barrier()
        return report


def check(run, *, force: bool = False) -> dict:
    """The check after a fit (``pipeline.check``): each shape's maps to a few others voted
    on, and the shapes whose maps disagree with the collection named, without ground
    truth. Writes RUN/check/report.json and refine.csv, and the named shapes into
    RUN/report.json ("disagreeing"); `match` then flags their maps as it flags a failed
    fit's. A check of the outputs the run has now is kept (``already_done`` set in the
    report returned) unless ``force``."""
    run = open_run(run)
    run.require_finished()
    with run.lock(), StopOnSignal():
        done = run.check_report()
        if done is not None and not force:
            return {**done, "already_done": True}
        return _check(run)


def _check(run: Run) -> dict:
    """``check``'s work, in a run already locked."""
    report = pipeline.check(run, config_mod.for_run(run)["maps"])
    infos = report.pop("infos", [])
    if infos:
        write_text(run.path / "check" / "refine.csv", pipeline.refine_csv(infos))
    write_json(run.path / "check" / "report.json", report)
    top = run.report()
    top["disagreeing"] = report.get("disagreeing", {})
    if "seconds" in report:
        top.setdefault("seconds", {})["check"] = report["seconds"]
    write_json(run.path / "report.json", top)
    return report


def interpolate(run, a: str, b: str, steps: int = 8, out=None, grid: int | None = None,
                device: str = "auto") -> list[tuple[float, np.ndarray, np.ndarray]]:
    """Shapes decoded on stage I's latent line from shape ``a`` to ``b`` (input frame):
    [(t, V (n, 3), F (m, 3))], the steps with no surface left out. With ``out``, also
    writes OUT/interp_KK.ply and OUT/strip.png."""
    import torch

    from gencorres import stage1
    from gencorres.io import write_ply
    from gencorres.models.meshing import extract_surface
    from gencorres.models.regularizers import decoder_as_numpy
    from gencorres.render import mesh_strip_png

    run = open_run(run)
    model, names, mu, c, dev = stage1.load_model(run, device)
    for n in (a, b):
        if n not in names:
            raise GencorresError(f"{n!r} is not a shape of {run.path} (shapes: "
                                 f"{', '.join(names[:8])}{' ...' if len(names) > 8 else ''})")
    za, zb = mu[names.index(a)], mu[names.index(b)]
    frame_a, frame_b = run.normalization(a), run.normalization(b)
    meshes = []
    with progress.bar(steps, "interpolate", unit="shape") as bar:
        for k, t in enumerate(np.linspace(0.0, 1.0, steps)):
            z = torch.as_tensor((1 - t) * za + t * zb, device=dev, dtype=torch.float32)
            mesh = extract_surface(decoder_as_numpy(model.decoder, z),
                                   resolution=grid or c["grid"])
            bar.update(1)
            if mesh is None:
                log.warning("t = %.2f: no surface", t)
                continue
            # in A's frame up to the middle, then in B's (aligned runs give each shape its own)
            norm = frame_a if t <= 0.5 else frame_b
            meshes.append((float(t), norm.to_input(mesh[0]), mesh[1]))
            if out is not None:
                write_ply(Path(out) / f"interp_{k:02d}.ply", meshes[-1][1], mesh[1])
    if not meshes:
        raise GencorresError("no surface along the whole line")
    if out is not None:
        with atomic_path(Path(out) / "strip.png") as tmp:
            tmp.write_bytes(mesh_strip_png([(V, F) for _, V, F in meshes],
                                           [f"t={t:.2f}" for t, _, _ in meshes]))
    return meshes


# ----------------------------------------------------------------------------- match

def _refiner(run: Run, refine: str | None) -> pipeline.Refiner:
    cfg = dict(config_mod.for_run(run)["maps"])
    if refine is not None:
        cfg["refine"] = refine
    return pipeline.Refiner(cfg)


def match(run, a, b, *, refine: str | None = None, device: str = "auto",
          paths: int | None = None, return_info: bool = False):
    """The map from shape ``a`` to shape ``b``: (n_A,) int64, the 0-based vertex of B for
    each vertex of A. ``a`` and ``b`` are names of shapes of the run, paths of new shape
    files, or arrays: V (n, 3) for a point cloud, or (V, F) for a mesh. New shapes are fitted
    to the run first (encoded, the template carried to them, the mesh generator's latent
    fitted). ``refine``: "zoomout" or "none" [the run's ``[maps] refine``]. Where A or B
    is a shape of the run, the refined map is voted on as `eval`'s maps are, through the
    check's refined maps and ``paths`` more shapes of the run [its ``[maps] match_paths``;
    0: the pair's refined map alone] (``pipeline.match_legs``). With ``return_info``,
    returns (map, dict of what the refinement did, its "via": how many paths voted; its
    "failed" holds {"A"/"B": what that shape's fit failed} for a shape whose template fit
    failed, whose map is not to be trusted)."""
    pick_device(device)
    run = open_run(run)
    run.require_finished()
    specs = [pipeline.resolve_spec(run, s, label) for s, label in ((a, "A"), (b, "B"))]
    refiner = _refiner(run, refine)  # the configuration is checked before any work too
    refiner.keep_points = True  # [maps] points
    if paths is None:
        paths = int(config_mod.for_run(run)["maps"].get("match_paths", 0))
    if paths < 0:
        raise GencorresError(f"paths = {paths}: give 0 or more (0: the pair alone)")
    (src, bad_A), (dst, bad_B) = (pipeline.shape_for_match(run, s, device) for s in specs)
    A, B = specs[0].key, specs[1].key
    if (A != B and refiner.on and refiner.sync and paths
            and (specs[0].name is not None or specs[1].name is not None)):
        # voted on with the paths through the run's shapes, as `eval` does (a new file is
        # one more shape of the vote, under its key; both shapes as read above)
        have = {s.key: (shape, s.name is None and bool(bad)) for s, shape, bad in
                ((specs[0], src, bad_A), (specs[1], dst, bad_B))}
        maps, infos, _ = pipeline.pair_maps(run, [(A, B)], refiner,
                                            legs=pipeline.match_legs(run, A, B, paths),
                                            shapes=have)
        T, info = maps[(A, B)], dict(infos[(A, B)])
    else:  # the pair alone (--paths 0, --refine none, two new files)
        from gencorres.geometry.mesh import surface_vertex

        snap = surface_vertex(dst[0], dst[3])  # never onto a loose vertex of B
        raw = snap[pipeline.map_between(src, dst)]
        T, info = refiner(A, src, B, dst, raw, doubt=bool(bad_A or bad_B))
        T, said = refiner.for_points(src, dst, raw, snap[np.asarray(T, dtype=np.int64)])
        info.update(said)
        info["via"] = 0
        if refiner.partial_for(dst):  # -1 where B lacks the part of A ([maps] partial)
            gone = pipeline.no_counterpart(src, dst, share=refiner.partial_share)
            T = np.where(gone, -1, T)
            info["no_counterpart"] = float(gone.mean())
    info["failed"] = {k: v for k, v in (("A", bad_A), ("B", bad_B)) if v}
    for k, v in info["failed"].items():
        log.warning("%s (%s): %s; this map is not to be trusted",
                    k, specs[0 if k == "A" else 1].key, "; ".join(v))
    T = np.asarray(T, dtype=np.int64)
    return (T, info) if return_info else T


# ----------------------------------------------------------------------------- evaluation

def score(data, mapdir, pair_list: list, geodesics: str = "heat", out=None,
          label: str = "maps", extra: dict | None = None, failed=()) -> dict:
    """Geodesic errors of the map files ``mapdir/Y__X.txt`` for ``pair_list`` against the
    ground truth in ``data`` (FAUST_r layout). With ``out``, writes report.json, pairs.csv,
    curve.png and worst_pairs.png there. Returns the summary (mean_x100, median_x100, ...);
    where ``failed`` names shapes of the pairs (fits that failed), also the same numbers
    over the pairs without them (summary["without_failed"])."""
    return score_sets(data, [(mapdir, out, label, extra)], pair_list, geodesics, failed)[0]


def score_sets(data, sets: list, pair_list: list, geodesics: str = "heat",
               failed=()) -> list[dict]:
    """``score`` for several folders of maps of the same pairs at once: sets [(mapdir,
    out, label, extra)], each scored and written as ``score`` does, with every target's
    geodesic rows computed once for all of them (they are most of the time of an eval;
    the final maps and the generator's share them). -> [summary] in the order of sets."""
    from gencorres.dataset import load_gt, load_maps, read_meta, unit_to_cm
    from gencorres.eval.protocol import score_pairs, summarize
    from gencorres.eval.report import curve_png, pairs_csv

    data = Path(data)
    t0 = time.perf_counter()
    needed = sorted({n for p in pair_list for n in p})
    meshes, gt = load_gt(data, needed)
    every = {}  # (Y, X, set index) -> (n_Y,) map
    for i, (mapdir, *_rest) in enumerate(sets):
        every.update({(*p, i): T for p, T in load_maps(Path(mapdir), pair_list, meshes).items()})
    targets = sorted({X for _, X in pair_list})
    with progress.bar(len(targets), "geodesics", unit="shape") as bar:
        errors_all = score_pairs(meshes, gt, every, geodesics,
                                 progress=lambda _: bar.update(1))
    seconds = round(time.perf_counter() - t0, 2)
    to_cm = unit_to_cm(read_meta(data))
    bad = sorted(set(failed) & set(needed))
    summaries = []
    for i, (mapdir, out, label, extra) in enumerate(sets):
        errors = {p: errors_all[(*p, i)] for p in pair_list}
        summary = summarize(errors, pair_list, to_cm)
        if bad:
            rest = [p for p in pair_list if not set(p) & set(bad)]
            summary["failed_shapes"] = bad
            summary["without_failed"] = (summarize(errors, rest, to_cm) if rest
                                         else {"pairs": 0})
        summary.update(geodesics=geodesics, shapes=needed, data=str(data), maps=str(mapdir),
                       seconds=seconds, **(extra or {}))
        if out is not None:
            out = Path(out)
            summary["out"] = str(out)
            write_json(out / "report.json", summary)
            write_text(out / "pairs.csv", pairs_csv(errors, pair_list))
            all_err = np.concatenate([errors[p]["err"] for p in pair_list]) * 100
            with atomic_path(out / "curve.png") as tmp:
                tmp.write_bytes(curve_png({label: all_err},
                                          f"{data.name}: {len(pair_list)} pairs"))
            _worst_pairs_png(out / "worst_pairs.png", errors, pair_list, meshes, gt)
        summaries.append(summary)
    return summaries


def _worst_pairs_png(path: Path, errors: dict, pair_list: list, meshes: dict, gt: dict,
                     k: int = 4):
    """Heat-maps of the per-sample error on the source shape of the k worst pairs (black:
    right, yellow: 10 x100 or more wrong), front and back."""
    from gencorres.render import error_colors, mesh_strip_png

    mean = {p: float(np.nanmean(errors[p]["err"])) for p in pair_list}
    worst = sorted(pair_list, key=lambda p: -np.nan_to_num(mean[p]))[:k]
    shown, cols, titles = [], [], []
    for Y, X in worst:
        V, F = meshes[Y]
        shown.append((V, F))
        err = errors[(Y, X)]["err"]  # a sample with no counterpart shows as wrong
        cols.append(error_colors(V, gt[Y], np.nan_to_num(err * 100, nan=10.0), vmax=10.0))
        titles.append(f"{Y} -> {X}: {100 * mean[(Y, X)]:.1f}")
    with atomic_path(path) as tmp:
        tmp.write_bytes(mesh_strip_png(shown, titles, colors=cols))


def run_maps(run, groups: dict, refine: str | None = None) -> dict:
    """Map files of a fitted run: for each folder OUT of ``groups`` (OUT -> [(Y, X)]),
    OUT/maps/Y__X.txt (the final maps), OUT/generator/maps/Y__X.txt (the generator's own
    maps, before refinement; only when there is a refinement), OUT/stage2/maps/Y__X.txt
    (the maps of stage II's own fits, where stage III learnt from the fits made again
    from the maps: ``pipeline.fit_maps``) and OUT/refine.csv (what the refinement and the
    consensus did per pair). All groups are computed together, so that each pair is
    computed once and the consensus sees every pair. Returns {OUT: (OUT/maps,
    [refinement info per pair], OUT/generator/maps or None, OUT/stage2/maps or None)}."""
    run = open_run(run)
    run.require_finished()
    names = set(run.names())
    every = [p for pairs in groups.values() for p in pairs]
    missing = sorted({n for p in every for n in p} - names)
    if missing:
        raise GencorresError(f"{run.path} has no shape {', '.join(missing[:5])}: fit the "
                             "ground truth's meshes to evaluate them")
    refiner = _refiner(run, refine)
    maps, infos, raw = pipeline.pair_maps(run, every, refiner)
    fits = None  # stage II's own fits' maps, where stage III did not learn from them
    if (run.stage(2) / "mapped").is_dir() and run.report().get("outputs_from") == "stage3":
        fits = pipeline.fit_maps(run, every, run.stage(2) / "shapes", refiner.cfg)
        fits = {p: np.where(raw[p] < 0, -1, T) for p, T in fits.items()}  # the same rows
    result = {}
    for out, pairs in groups.items():
        out = Path(out)
        pipeline.write_maps(maps, pairs, out / "maps")
        done = [infos[p] for p in pairs]
        raw_dir = None
        if refiner.on:
            write_text(out / "refine.csv", pipeline.refine_csv(done))
            raw_dir = out / "generator" / "maps"
            pipeline.write_maps(raw, pairs, raw_dir)
        fit_dir = None
        if fits is not None:
            fit_dir = out / "stage2" / "maps"
            pipeline.write_maps(fits, pairs, fit_dir)
        result[out] = (out / "maps", done if refiner.on else [], raw_dir, fit_dir)
    return result


def _score_run_maps(run: Run, gt, made: tuple, pair_list: list, geodesics: str, out: Path,
                    extra: dict) -> dict:
    """Score a group of ``run_maps``: the final maps in ``out``, the generator's own maps
    beside them (summary["generator"], files in out/generator) and stage II's fits' where
    they were scored (summary["stage2"], out/stage2), each also without the pairs that
    touch a shape whose fit failed (summary["without_failed"])."""
    mapdir, done, raw_dir, fit_dir = made
    failed = set(run.failed())
    extra = {"refinement": refinement_summary(done), **extra}
    sets = [(mapdir, out, run.path.name, extra)]
    side = [(k, d) for k, d in (("generator", raw_dir), ("stage2", fit_dir)) if d is not None]
    for k, d in side:
        sets.append((d, out / k, f"{run.path.name} ({k})", None))
    found = score_sets(gt, sets, pair_list, geodesics, failed=failed)
    if side:  # their summaries inside the final one's report
        for i, (k, _) in enumerate(side):
            found[0][k] = found[1 + i]
        write_json(out / "report.json", found[0])
    return found[0]


def evaluate(run, gt, *, geodesics: str = "heat", refine: str | None = None,
             out=None, pairs="all", seed: int = 0) -> dict:
    """Template-to-all and all-pairs geodesic errors of a fitted run against the ground
    truth ``gt`` (FAUST_r layout, the run's shape names). ``pairs``: "all" (template-to-all
    and every unordered pair), "template" (template-to-all only), or a number N
    (template-to-all and N of the unordered pairs drawn with ``seed``: a large collection
    need not mean S^2 / 2 maps). Writes RUN/eval/ (or ``out``): template_to_all/ and
    all_pairs/ (or random_pairs/) with maps, report.json, pairs.csv, curve.png,
    worst_pairs.png, refine.csv. Returns {group: summary} (template_to_all is left out when
    the template has no ground truth)."""
    from gencorres.dataset import gt_names
    from gencorres.eval.protocol import make_pairs

    run = open_run(run)
    run.require_finished()
    gt = Path(gt)
    have = set(gt_names(gt))
    names = [n for n in run.names() if n in have]
    if len(names) < 2:
        raise GencorresError(f"{gt}: ground truth for {len(names)} of the run's shapes; "
                             "need at least 2 (names must match)")
    out = Path(out) if out is not None else run.path / "eval"
    template = run.template_name()
    groups = {}
    if template in names:
        groups[out / "template_to_all"] = [(n, template) for n in names if n != template]
    else:
        progress.message(f"template-to-all: skipped (the template {template} has no "
                         "ground truth)")
    every = make_pairs(sorted(names), "190")
    if str(pairs) == "all":
        groups[out / "all_pairs"] = every
    elif str(pairs) != "template":
        try:
            n = int(pairs)
        except ValueError:
            raise ValueError(f"pairs = {pairs!r}: 'all', 'template' or a number of pairs")
        if n < 1:
            raise ValueError(f"pairs = {pairs!r}: at least 1 pair")
        if n >= len(every):
            groups[out / "all_pairs"] = every
        else:
            pick = np.sort(np.random.default_rng(seed).choice(len(every), n, replace=False))
            groups[out / "random_pairs"] = [every[i] for i in pick]
    if not groups:
        raise GencorresError(f"the template {template} has no ground truth in {gt}: "
                             "nothing to score with pairs = 'template'")
    for group, pairs in groups.items():
        progress.message(f"{group.name}: {len(pairs)} pairs over {len(names)} shapes; "
                         f"geodesics: {geodesics}")
    made = run_maps(run, groups, refine)
    results = {group.name: _score_run_maps(run, gt, made[group], pair_list, geodesics, group,
                                           {})
               for group, pair_list in groups.items()}
    write_json(out / "report.json", {k: _headline(v) for k, v in results.items()})
    return results


def _headline(summary: dict, top: bool = True) -> dict:
    """The numbers of a group's summary that RUN/eval/report.json keeps: mean, median and
    share above 10 of the final maps, of the generator's, and both without failed fits."""
    keys = ("pairs", "mean_x100", "median_x100", "share_above_10")
    out = {m: summary[m] for m in keys if m in summary}
    for part in ("generator", "without_failed"):
        if part in summary:
            out[part] = _headline(summary[part], top=False)
    if top and "failed_shapes" in summary:
        out["failed_shapes"] = summary["failed_shapes"]
    return out


def evaluate_protocol(data, *, maps=None, model=None, shapes: str | None = None,
                      pairs: str = "190", geodesics: str = "heat", refine: str | None = None,
                      out=None) -> dict:
    """The standard protocol on a FAUST_r-layout folder ``data``: the map files of ``maps``
    (Y__X.txt), or the maps of the fitted run ``model`` (fitted to data/off), over the
    shapes ``shapes`` ('all', 'A,B', '80..99'; default 80..99 for FAUST names) and the
    ``pairs`` (190, 380, 400 or a file of 'Y X' lines). Returns the summary."""
    from gencorres.dataset import gt_names
    from gencorres.eval.protocol import make_pairs, select_shapes

    if (maps is None) == (model is None):
        raise ValueError("give exactly one of maps and model")
    if maps is not None and refine is not None:
        raise ValueError("refine applies to a model; map files are scored as they are")
    data = Path(data)
    names = gt_names(data)
    if not names:
        raise GencorresError(f"{data}: no shape has both a mesh and a corres/NAME.vts file")
    chosen = select_shapes(shapes, names)
    pair_list = make_pairs(chosen, pairs)
    unknown = sorted({n for p in pair_list for n in p} - set(names))
    if unknown:
        raise ValueError(f"pairs name unknown shapes: {', '.join(unknown[:5])}")
    extra = {"pairs_spec": pairs}
    if model is not None:
        run = open_run(model)
        out = Path(out) if out is not None else run.path / "eval" / "faust"
        made = run_maps(run, {out: pair_list}, refine)[out]
        return _score_run_maps(run, data, made, pair_list, geodesics, out, extra)
    mapdir = Path(maps)
    out = Path(out) if out is not None else mapdir / "eval"
    return score(data, mapdir, pair_list, geodesics, out, mapdir.name, extra)


def refinement_summary(done: list[dict]) -> dict:
    """How many of the pairs kept their ZoomOut refinement, and what the consensus did."""
    if not done:
        return {}
    # the pairs with a point cloud kept as the generator made them ([maps] points): their
    # consensus was made (the paths of the others run through them) and not kept
    mine = [bool(d.get("generator_kept")) for d in done]
    synced = [d for d, m in zip(done, mine, strict=True) if d.get("via") and not m]
    out = {"pairs": len(done), "zoomout_kept": int(sum(bool(d.get("kept")) for d in done))}
    if any(mine):
        out["generator_kept"] = int(sum(mine))
    if synced:
        out["consensus_paths"] = int(max(d["via"] for d in synced) + 1)
        out["consensus_moved"] = float(np.mean([d["changed"] for d in synced]))
    # per shape, how far its maps land from the paths through the others, and the shapes
    # named for it ([maps] disagree): as the consensus measured them over every pair mapped
    median, named = pipeline.verdicts(done)
    if median:
        out["disagreement"] = median
        if named:
            out["disagreeing"] = named
    return out


# ----------------------------------------------------------------------------- pictures

def show(run, names=(), out=None, max_shapes: int = 6, up: str = "auto") -> bytes:
    """Picture of a fitted run: the template and the input shapes ``names`` (default: up to
    ``max_shapes`` spread over the run) side by side, front and back (seen along the
    template's shortest horizontal extent), the template's smooth
    colours carried onto each input through its map (a point cloud: onto its own points,
    so that a wrong map shows there too). ``up``: the vertical axis, x, y, z
    or auto (the collection's longest extent). Returns the PNG bytes (and writes them to
    ``out``)."""
    from gencorres.io import read_map, read_shape
    from gencorres.render import mesh_strip_png, parse_up, template_colors

    run = open_run(run)
    run.require_finished()
    all_names = run.names()
    unknown = [n for n in names if n not in all_names]
    if unknown:
        raise GencorresError(f"not shapes of {run.path}: {', '.join(unknown)}")
    if not names:
        pick = np.unique(np.linspace(0, len(all_names) - 1, min(max_shapes, len(all_names)))
                         .round().astype(int))
        names = [all_names[i] for i in pick]
    tmpl = read_shape(run.stage(2) / "template.ply")
    colors = template_colors(tmpl.V)
    meshes, cols, titles = [(tmpl.V, tmpl.F)], [colors], ["template"]
    failed = run.failed()  # named on the picture too
    entries = {e["name"]: e for e in run.inputs()["shapes"]}
    for n in names:
        shape = read_shape(entries[n]["source"], n)
        m = read_map(run.path / "maps" / f"{n}.txt", len(shape.V), len(tmpl.V))
        meshes.append((shape.V, shape.F))  # a point cloud: its own points (F None)
        cols.append(colors[m])
        titles.append(f"{n} (fit failed)" if n in failed else n)
    png = mesh_strip_png(meshes, titles, colors=cols, up=parse_up(up), axes_from=0)
    if out is not None:
        with atomic_path(Path(out)) as tmp:
            tmp.write_bytes(png)
    return png
