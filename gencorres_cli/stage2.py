"""Stage II over a run folder: carry a template to every input along the implicit
generator's latent lines, with the kNN-graph fallback, one result file per shape.

    RUN/stage2/template.ply      the template (input frame) and template.json (its source)
    RUN/stage2/fits/NAME.npz     the fitted template of NAME (normalized frame) + statistics
    RUN/stage2/shapes/NAME.ply   the fitted template of NAME, template topology, input frame
    RUN/stage2/maps/NAME.txt     for each vertex of NAME, its template vertex (0-based)
    RUN/stage2/mapped/NAME.npz   the fit made again from the collection's maps (``[stage2]
                                 from_maps``): what stage III learns from
    RUN/stage2/report.json       per-shape quality, the paths used, timings
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from multiprocessing import get_context

import numpy as np

from gencorres import distributed, progress
from gencorres.config import choice
from gencorres.errors import GencorresError
from gencorres.fsutil import write_json, write_npz
from gencorres.geometry.mesh import mean_edge_length, surface_area, vertex_normals
from gencorres.io import estimate_normals, read_shape, write_map, write_ply
from gencorres.models.meshing import LEFT_OFF_WARN, points_left_off
from gencorres.registration.guided import TURN, is_turn
from gencorres.run import Run
from gencorres.training import Interrupted, stop_requested

log = logging.getLogger("gencorres")


# ----------------------------------------------------------------------------- helpers

def decode_mesh(model, z: np.ndarray, grid: int, faces: int, dev):
    """The surface f(x, z) = 0 as a mesh (V (p,3), F (m,3)) in the normalized frame, or
    None when the latent has no surface."""
    import torch

    from gencorres.models.meshing import extract_surface
    from gencorres.models.regularizers import decoder_as_numpy

    zt = torch.as_tensor(z, dtype=torch.float32, device=dev)
    return extract_surface(decoder_as_numpy(model.decoder, zt), resolution=grid,
                           target_faces=faces)


def decode_points(model, z: np.ndarray, grid: int, faces: int, dev):
    """The surface f(x, z) = 0 as (points (p,3), normals (p,3)) in the normalized frame, or
    None when the latent has no surface."""
    mesh = decode_mesh(model, z, grid, faces, dev)
    if mesh is None:
        return None
    V, F = mesh
    return V, vertex_normals(V, F)


def target_of(shape, norm):
    """An input as registration target: (points, normals) in the normalized frame. A point
    cloud's outliers (geometry/points.inliers) are left out: within reach of the body a
    stray point pulls the template off it (ARAP ICP's target -> source term), and in the
    kNN graph of the points it joins parts that are apart, which the hypotheses' geodesic
    scores read as distortion. -> ((p, 3), (p, 3)); p < n where points were left out."""
    from gencorres.geometry.points import inliers

    P = norm.to_unit(shape.V)
    if shape.F is not None:
        return P, vertex_normals(P, shape.F)
    N = norm.normals_to_unit(shape.N if shape.N is not None else estimate_normals(shape.V))
    keep = inliers(P)
    return P[keep], N[keep]


def normals_estimated(shape) -> bool:
    """Whether ``target_of`` estimates the shape's normals (a point cloud without normals of
    its own): their sign may flip from patch to patch, so fits to it use ``arap_icp``'s
    unoriented gate."""
    return shape.F is None and shape.N is None


def carry(model, dev, V, F, start, z0, z1, target, cfg: dict, target_faces=None,
          waypoints=None, unoriented: bool | None = None, parent_surface=None):
    """Carry the template (rest V (n,3), F), now at ``start`` (n,3) on the shape of latent z0,
    onto ``target`` (points, normals; its faces ``target_faces``, None for a point cloud),
    trying several hypotheses and keeping the one with the lowest ``hypothesis_score``:

        path      the cfg["steps"] shapes decoded on the latent line z0 -> z1, one after
                  the other (the paper's interpolation-guided fit)
        direct    straight from the start (cfg["direct"])
        graph     where ``waypoints`` (w, d) are given (the codes of other training
                  shapes, augmentation's included, that a path z0 -> z1 through the shape
                  space passes: registration/guided.latent_waypoints): the shapes decoded
                  along that polyline instead of the straight line
        turn1..   where the better of those is in doubt (its geodesic distortion above
                  cfg["doubt"]; cfg["hypotheses"] = "always" tries them for every shape,
                  "off" never): the template turned about its centre and moved onto the
                  target rigidly (registration/guided.rigid_starts), then fitted
        spectral  in doubt too: each template vertex placed where a map from scratch
                  sends it (registration/spectral.from_scratch: intrinsic, so it knows
                  which limb is which whatever the pose) on the target mesh, or, for a
                  point cloud, on a Poisson mesh of its points (``points_template``; with
                  cfg["spectral_points"] = "least_distorted", on its points by the least
                  distorted of four maps: ``cloud_spectral_start``), then fitted to the
                  target (skipped where that map reverses orientation)

    ``parent_surface``: (Q (m, 3), QF) the input surface that ``start`` was fitted to (a
    fallback refit from a passed mesh), in the target's frame: the spectral start then
    goes through it (:func:`spectral_start_via`) instead of the template's own map.

    ``unoriented``: the target's normals were estimated and may flip from patch to patch
    (``arap_icp``'s unoriented gate); default: wherever the target is a point cloud.

    Returns (ArapResult, number of undecodable path shapes, info: the hypothesis kept, the
    score and geodesic distortion of each one tried, and the fits themselves under
    "fits")."""
    from gencorres.geometry.mesh import rim as rim_of
    from gencorres.registration.arap import arap_icp
    from gencorres.registration.guided import FINAL_SCHEDULE, guided_fit, rigid_starts

    T = cfg["steps"]
    free = target_faces is None if unoriented is None else unoriented
    # a partial scan (holes, a missing hand): nothing is pulled onto its rim
    rim = None
    if target_faces is not None and cfg.get("partial", True):
        rim = rim_of(len(target[0]), target_faces)
        rim = rim if rim.any() else None

    def decoded(Z):  # the shapes at latents Z (k, d), None where one has no surface
        return [decode_points(model, z, cfg["grid"], cfg["path_faces"], dev) for z in Z]

    path = decoded([z0 + (j / (T + 1)) * (z1 - z0) for j in range(1, T + 1)])
    res, missing = guided_fit(V, F, start, path, target, unoriented=free, rim=rim)
    fits = {"path": res}
    if cfg.get("direct", True):
        fits["direct"] = arap_icp(V, F, *target, init=start, schedule=FINAL_SCHEDULE,
                                  unoriented=free, rim=rim)
    if waypoints is not None and len(waypoints):
        from gencorres.registration.guided import polyline_points

        line = polyline_points(np.vstack([z0[None], waypoints, z1[None]]), T + len(waypoints))
        fits["graph"], _ = guided_fit(V, F, start, decoded(line), target, unoriented=free,
                                      rim=rim)
    # a point cloud's geodesics, and a partial scan's, are scaled by the area of the
    # path-guided fit, for all
    area = None if target_faces is not None and rim is None else surface_area(res.V, F)
    scores, geo = hypothesis_scores(V, F, fits, target, target_faces, cfg, area, rim)
    best = min(scores, key=scores.get)
    mode = choice("stage2", "hypotheses", cfg.get("hypotheses", "doubt"))
    via = None  # the spectral start: a point cloud's map (cloud_spectral_start), or "parent"
    if mode == "always" or (mode == "doubt" and geo[best] > cfg.get("doubt", 0.05)):
        more = {f"{TURN}{k}": arap_icp(V, F, *target, init=X0, schedule=FINAL_SCHEDULE,
                                     rigid=False, unoriented=free, rim=rim)
                for k, X0 in enumerate(rigid_starts(fits[best].V, target), 1)}
        if cfg.get("spectral", True):
            if target_faces is not None and parent_surface is not None:
                X0 = spectral_start_via(*parent_surface, start, target[0], target_faces)
                via = "parent" if X0 is not None else None
            elif target_faces is not None:
                X0 = spectral_start(V, F, target[0], target_faces)
            else:  # a point cloud: through a Poisson mesh of it, or the least distorted map
                decoded = decode_mesh(model, z1, cfg["grid"], cfg["path_faces"], dev)
                if spectral_points(cfg) == "least_distorted":
                    X0, via = cloud_spectral_start(V, F, *target, decoded, area, explain=True)
                elif decoded is not None:
                    X0 = spectral_start(V, F, *points_template(*target, *decoded))
            if X0 is not None:
                more["spectral"] = arap_icp(V, F, *target, init=X0, schedule=FINAL_SCHEDULE,
                                            rigid=False, unoriented=free, rim=rim)
        s_more, g_more = hypothesis_scores(V, F, more, target, target_faces, cfg, area, rim)
        fits, scores, geo = {**fits, **more}, {**scores, **s_more}, {**geo, **g_more}
        best = pick(scores, cfg.get("turn_margin", 0.0))
    info = {"hypothesis": best, "geodesic": round(float(geo[best]), 5),
            "scores": {k: round(float(v), 5) for k, v in scores.items()},
            "geodesics": {k: round(float(v), 5) for k, v in geo.items()}, "fits": fits,
            "rivals": rivals(fits, scores, best, np.sqrt(surface_area(V, F)),
                             cfg.get("turn_margin", 0.0)), "spectral_via": via}
    if best != "path":  # the undecodable path shapes did not matter
        missing = 0
        log.info("hypothesis %s beats the path-guided fit (%.3f < %.3f)", best, scores[best],
                 scores["path"])
    return fits[best], missing, info


def counted(scores: dict, turn_margin: float = 0.0) -> dict:
    """The scores as the choice between hypotheses counts them: a rigid restart ("turn1",
    "turn2") must be ``turn_margin`` (a share) below the others to win, so its score is
    divided by 1 - ``turn_margin``; the inputs are turned onto one reference before stage
    I, so a large turn is the unlikely answer."""
    keep = max(1.0 - turn_margin, 1e-12)
    return {k: v / keep if is_turn(k) else v for k, v in scores.items()}


def rivals(fits: dict, scores: dict, best: str, size: float, turn_margin: float = 0.0) -> list:
    """The hypotheses other than ``best``, each with how much worse it scored (a share of the
    best score, as ``counted``) and how far its fit lies from the kept one (mean vertex
    distance / ``size``), the closest score first: what ``Quality.failures`` reads as
    ambiguity."""
    out = []
    c = counted(scores, turn_margin)
    b = max(c[best], 1e-12)
    for k, fit in fits.items():
        if k == best:
            continue
        out.append({"hypothesis": k, "margin": round(float((c[k] - b) / b), 4),
                    "apart": round(float(np.linalg.norm(fit.V - fits[best].V, axis=1).mean()
                                         / size), 4)})
    return sorted(out, key=lambda r: r["margin"])


def pick(scores: dict, turn_margin: float = 0.0) -> str:
    """The hypothesis with the lowest score as ``counted`` (a rigid restart must win by
    ``turn_margin``; on a tie it wins)."""
    c = counted(scores, turn_margin)
    return min(c, key=lambda k: (c[k], not is_turn(k)))


_BASES: dict = {}  # the template's Laplacian basis, computed once per process


def spectral_points(cfg: dict) -> str:
    """cfg["spectral_points"], checked: "poisson" or "least_distorted"."""
    return choice("stage2", "spectral_points", cfg.get("spectral_points", "poisson"))


def _template_basis(V, F, k: int):
    """The template's Laplacian basis, computed once per process."""
    from gencorres.registration import spectral

    key = (V.shape, float(V.sum()), float(V[:, 0] @ V[:, 1]))
    if key not in _BASES:
        _BASES.clear()
        _BASES[key] = spectral.basis(V, F, k)
    return _BASES[key]


def scratch_map(V, F, P, PF, k: int = 100, template: bool = True):
    """A map from scratch (registration/spectral.from_scratch) from the template (V (n, 3),
    F), or with ``template`` false from another input, onto the mesh (P, PF); None where
    the eigensolver or that map fails, or the map reverses orientation
    (spectral.orientation below 0.2). The template's basis is kept for the process's next
    call. -> (n,) int64 or None."""
    from gencorres.registration import spectral

    try:
        A = _template_basis(V, F, k) if template else spectral.basis(V, F, k)
        B = spectral.basis(P, PF, k)
        T = spectral.from_scratch(V, F, A, P, PF, B, spectral.schedule(20, 20, k, 5))
    except spectral.SpectralError as exc:
        log.info("no spectral start (%s)", exc)
        return None
    return T if spectral.orientation(F, P, PF, T) >= 0.2 else None


def spectral_start(V, F, P, PF, k: int = 100):
    """The template's vertices V (n, 3) placed on the mesh (P, PF) where a map from
    scratch sends them (:func:`scratch_map`), or None where there is none. -> (n, 3)."""
    T = scratch_map(V, F, P, PF, k)
    return None if T is None else P[T]


def spectral_start_via(Q, QF, X, P, PF, k: int = 100):
    """The template carried onto the mesh (P, PF) through another input (Q (m, 3), QF),
    its fit X (n, 3) on it and a map from scratch Q -> P: each template vertex placed where
    that map sends Q's vertex nearest it; None where the map fails or reverses orientation
    (:func:`scratch_map`). A fallback refit's spectral start, so that it does
    not start again from the template's own map from scratch, which the first pass tried
    already: on the merged-limb scans that map swapped the legs of a body in a twist
    (0.142 sqrt(area) from the truth, and every other start of the first pass as wrong),
    where through a passed input's fit and that input's map from scratch the fit lands
    0.061 from the truth and scores lowest of all (docs/benchmarks.md, "Stage II's
    fallback: the spectral start through the parent"). -> (n, 3) or None."""
    from gencorres.geometry.nearest import Nearest

    T = scratch_map(Q, QF, P, PF, k, template=False)  # (m,) Q's vertices onto P's
    return None if T is None else P[T[Nearest(Q)(X)[0]]]


def cloud_spectral_start(V, F, P, N, decoded, area: float, k: int = 100,
                         n_sources: int = 24, explain: bool = False):
    """Stage II's spectral start on a point cloud P (p, 3) (normals N, estimated or given;
    ``decoded``: the generator's surface (VD, FD) at the cloud's latent, or None): the
    template's vertices V (n, 3) placed on the points where the least distorted of these
    maps sends them:

        onto each of two meshes of the cloud, its Poisson mesh (:func:`points_template`)
        and the generator's surface, a map from scratch (:func:`scratch_map`), read at the
        nearest points, and the same map refined by ZoomOut in the cloud's own Laplacian
        basis (spectral.zoomout from 10 eigenfunctions, the cloud solved on its inliers)

    distortion: geodesic.isometry_distortion on the cloud's kNN graph, scaled by ``area``
    (the path-guided fit's). No one of them is right every time: on hard12's clouds with
    their true normals the Poisson map's true error was 0.055-0.34 sqrt(area) (mean 0.140),
    the generator's surface's 0.095-0.34, ZoomOut moved either 0.07 better to 0.07 worse,
    and the least distorted of the four averaged 0.111 (docs/benchmarks.md, "Point clouds:
    the spectral start chosen among four maps"). -> (n, 3) or None where no map keeps
    orientation; with ``explain``, (that, {"kept": the map's label, "distortion": {label:
    its distortion}})."""
    from gencorres.geometry.geodesic import isometry_distortion
    from gencorres.geometry.nearest import Nearest
    from gencorres.registration import spectral

    if decoded is None:
        return (None, None) if explain else None
    near = Nearest(P)
    meshes = [("poisson", points_template(P, N, *decoded)), ("generator", decoded)]
    if meshes[0][1][0] is decoded[0]:  # Poisson gave nothing: the generator's surface once
        meshes = meshes[1:]
    found = []  # (label, (n,) the map onto the cloud's points)
    for label, (W, WF) in meshes:
        T = scratch_map(V, F, W, WF, k)
        if T is not None:
            found.append((label, near(W[T])[0]))
    if not found:
        return (None, {"kept": None}) if explain else None
    try:
        B_P = spectral.basis(P, None, k)
    except spectral.SpectralError:
        B_P = None  # no refinement: the maps from scratch as they are
    maps, labels = [], []
    for label, Pi in found:
        maps.append(Pi)
        labels.append(label)
        if B_P is not None:
            maps.append(spectral.zoomout(_template_basis(V, F, k), B_P, Pi,
                                         spectral.schedule(10, 20, k, 5)))
            labels.append(f"{label}+zoomout")
    dist = (isometry_distortion(V, F, P, None, maps, n_sources, area_B=area)[0]
            if len(maps) > 1 else np.zeros(1))  # (c,)
    best = int(np.argmin(dist))
    info = {"kept": labels[best],
            "distortion": {lab: round(float(d), 4) for lab, d in zip(labels, dist, strict=True)}}
    return (P[maps[best]], info) if explain else P[maps[best]]


def hypothesis_scores(V, F, fits: dict, target, target_faces, cfg: dict,
                      area: float | None = None, rim: np.ndarray | None = None):
    """Lower is better, no ground truth: registration/guided.fit_scores of each fit (how
    closely it lies on the target, how much it stretched, plus cfg["geodesic_weight"] times
    the geodesic distortion of the map template -> target that it gives). ``area``: the
    target's, where it is a point cloud or partial; ``rim``: a partial target's rim (pairs
    mapped onto it are not counted). -> ({label: score}, {label: geodesic distortion})."""
    from gencorres.registration.guided import fit_scores

    labels = list(fits)
    scores, geo = fit_scores(V, F, [fits[k] for k in labels], target[0], target_faces,
                             cfg.get("geodesic_weight", 5.0), area, rim)
    return (dict(zip(labels, scores.tolist(), strict=True)),
            dict(zip(labels, geo.tolist(), strict=True)))


# ----------------------------------------------------------------------------- workers

_W: dict = {}


def _die_with_parent(parent: int):
    """On Linux, have the kernel SIGKILL this worker when the fit that started it dies, so a
    killed fit leaves no orphans computing on (PR_SET_PDEATHSIG); elsewhere a no-op."""
    import ctypes
    import signal

    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # 1 = PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if os.getppid() != parent:  # the parent died before prctl took effect
        os._exit(1)


def _init_worker(run_path: str, device: str, threads: int | None, parent: int | None = None):
    """A stage II worker: the run's model and template loaded once, at most ``threads``
    CPU threads (None: as they are), and, in a pool (``parent``), it dies with its parent."""
    if parent is not None:
        import signal

        _die_with_parent(parent)
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides when to stop

    from gencorres.stage1 import load_model
    from gencorres.training import limit_threads

    limit_threads(threads)
    run = Run(run_path)
    model, names, mu, c, dev = load_model(run, device)
    with np.load(run.stage(2) / "template.npz") as t:
        tmpl = {k: t[k] for k in t.files}
    _W.update(run=run, model=model, names=names, mu=mu, dev=dev, tmpl=tmpl,
              norms=run.normalizations(), shapes={}, augmented=len(names) > len(run.names()))


def _fit_job(name: str, parent: str | None, cfg: dict) -> dict:
    """Fit the template to ``name`` along the latent line from ``parent`` (None: the
    template). Returns the fitted vertices and statistics."""
    t0 = time.perf_counter()
    W = _W
    names, mu, tmpl = W["names"], W["mu"], W["tmpl"]
    V, F = tmpl["V"], tmpl["F"]
    parent_surface = None
    if parent is None:
        z0, start = tmpl["z"], V
    else:
        with np.load(W["run"].stage(2) / "fits" / f"{parent}.npz") as f:
            start = f["X"]
        z0 = mu[names.index(parent)]
        p_shape = W["run"].input_shape(parent)
        if p_shape.F is not None and len(p_shape.F):  # a mesh: its own map from scratch
            parent_surface = (W["norms"][parent].to_unit(p_shape.V), p_shape.F)
    z1 = mu[names.index(name)]
    waypoints = None
    if W["augmented"]:  # a path through the shape space's other codes, too
        from gencorres.registration.guided import latent_waypoints

        others = (np.linalg.norm(mu - z0, axis=1) > 1e-9) & (np.linalg.norm(mu - z1, axis=1)
                                                            > 1e-9)
        waypoints = latent_waypoints(mu[others], z0, z1, cfg["knn"])
    shape = W["run"].input_shape(name)
    res, missing, info = carry(W["model"], W["dev"], V, F, start, z0, z1,
                               target_of(shape, W["norms"][name]), cfg, shape.F, waypoints,
                               unoriented=normals_estimated(shape),
                               parent_surface=parent_surface)
    return {"name": name, "parent": parent, "X": res.V, "residual": res.residual,
            "waypoints": 0 if waypoints is None else len(waypoints),
            "coverage": res.coverage, "distortion": res.distortion, "missing": missing,
            "hypothesis": info["hypothesis"], "geodesic": info["geodesic"],
            "points": shape.F is None,
            "scores": info["scores"], "rivals": info["rivals"],
            "spectral_via": info["spectral_via"], "seconds": time.perf_counter() - t0}


# ----------------------------------------------------------------------------- the stage

def choose_template(run: Run, cfg: dict, template_file=None, device: str = "auto") -> dict:
    """The template mesh (normalized frame) and its latent: the given file, or else the
    cleanest surface near the medoid of the inputs' latent codes. Candidates are the
    ``template_candidates`` inputs nearest the medoid (their meshes; a point cloud's is a
    Poisson mesh of its points, see :func:`points_template`); the one with the fewest
    handles and holes wins (:func:`handles_and_holes`), the nearest on a tie. A scan whose
    arm merged with its torso would carry that merge into every fit. A cloud's Poisson
    mesh may leave part of its points off (a hand or a limb cut off where normals were
    signed the wrong way: 10 of hard12's 12 vertex clouds, all of their 2k-point
    subsamples), and a template without a hand gives every map a stump there: each cloud
    candidate's share is recorded, and a warning names a template that leaves more than
    meshing.LEFT_OFF_WARN off. With ``template_whole`` (the default; see config.py for
    the measurements) such a cloud ranks after every whole candidate
    (:func:`template_rank`), and where all of the first candidates are cut the search goes
    on through the next nearest inputs (up to ``CLOUD_SEARCH`` x ``template_candidates``
    in all) for a whole one; where none is whole, the choice is the one without
    ``template_whole`` (a less cut cloud far from the medoid measured worse). Where no
    candidate is a clean closed surface (or the medoid is a point cloud) and the run has
    augmentation meshes, the clean one nearest the medoid is the template instead.
    Written to stage2/template.npz, template.ply and template.json (its source, and
    the candidates' handles and holes and, for clouds, the share left off)."""
    from gencorres.geometry.mesh import largest_component
    from gencorres.models.meshing import simplify
    from gencorres.stage1 import encode_points, load_model

    model, names, mu, c, dev = load_model(run, device)
    norm, norms = run.normalization(), run.normalizations()  # the run's frame; each shape's
    tried = []
    if template_file is not None:
        V, F, norm = template_from_file(run, template_file)
        z = encode_points(model, V, c["enc_points"], dev, F=F)
        source = str(template_file)
    else:
        from gencorres.geometry.nearest import medoid

        info = run.inputs()
        n_in = len(info["shapes"])
        k = medoid(mu[:n_in])  # among the inputs (augmentation shapes follow)
        dist = np.linalg.norm(mu - mu[k], axis=1)  # (S,)
        first = max(1, cfg["template_candidates"])
        whole = bool(cfg.get("template_whole", True))
        order = np.argsort(dist[:n_in], kind="stable")
        best, best_rank = None, None
        nearest_clean = None  # the choice without template_whole: fewest defects, nearest
        for rank_i, i in enumerate(order[:CLOUD_SEARCH * first if whole else first]):
            entry = info["shapes"][i]
            if rank_i >= first and not (best is not None and best[3] > LEFT_OFF_WARN):
                break  # past the first candidates only while the best is a cut cloud
            mesh, defects, left = _candidate(entry, model, mu[i], c, cfg, norms[names[i]],
                                             dev)
            tried.append({"name": entry["name"], "handles_and_holes": defects,
                          "latent_distance": float(dist[i])}
                         | ({} if entry.get("faces") else {"left_off": round(left, 4)}))
            rank = template_rank(defects, left) if whole else (sum(defects),)
            if mesh is not None and (best is None or rank < best_rank):
                best, best_rank = (i, mesh, defects, left), rank
            if mesh is not None and rank_i < first and (
                    nearest_clean is None or sum(defects) < sum(nearest_clean[2])):
                nearest_clean = (i, mesh, defects, left)
            if mesh is not None and sum(defects) == 0 and (left <= LEFT_OFF_WARN
                                                           or not whole):
                break  # clean and closed (and whole): no farther candidate can beat it
        if best is None:
            raise GencorresError("no template: none of the inputs nearest the medoid has a "
                                 "surface (see stage1/report.json)")
        if whole and best[3] > LEFT_OFF_WARN and nearest_clean is not None:
            # no whole cloud in reach: a less cut one farther from the medoid is no better
            # (hard12's 2k clouds, all cut: 5.77 -> 12.47 all pairs x100), so the choice
            # without template_whole stands
            best = nearest_clean
        extra = info.get("augment", [])
        if extra and (sum(best[2]) > 0 or not info["shapes"][best[0]].get("faces")):
            for j in n_in + np.argsort(dist[n_in:], kind="stable")[:first]:
                entry = extra[j - n_in]
                if not entry.get("faces"):
                    continue
                mesh, defects, left = _candidate(entry, model, mu[j], c, cfg,
                                                 norms[names[j]], dev)
                tried.append({"name": entry["name"], "handles_and_holes": defects,
                              "latent_distance": float(dist[j]), "augment": True})
                if mesh is not None and sum(defects) == 0:
                    best = (j, mesh, defects, left)
                    break
        i, (V, F), defects, left = best
        if i < n_in and not info["shapes"][i].get("faces") and \
                len(F) < cfg["template_faces"] // 2:
            # a Poisson mesh at the depth sparse points support is coarser than the points
            # (3k vertices for 5k points): every map through the template would be quantized
            # to it. One Loop subdivision (smooth, so that simplification back to
            # template_faces keeps the new vertices spread out)
            import open3d as o3d

            m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(V),
                                          o3d.utility.Vector3iVector(F))
            m = m.subdivide_loop(number_of_iterations=1)
            V, F = np.asarray(m.vertices), np.asarray(m.triangles).astype(np.int64)
        z = mu[i]
        source = names[i]
        if i != k:
            log.info("template: %s (handles, holes) = %s, in place of the medoid %s", source,
                     defects, names[k])
        if sum(defects):
            log.warning("template %s has %d handle(s) and %d hole(s): the nearest inputs "
                        "to the medoid are no clean closed surface (merged limbs?); fits "
                        "inherit them", source, *defects)
        if left > LEFT_OFF_WARN:
            log.warning("template %s: the Poisson surface of its points leaves %.0f %% of "
                        "them off (a hand or a limb cut off); every map lacks that part "
                        "(stage2/template.json: each candidate's share). A template mesh "
                        "(--template) or outward normals in the files (PLY nx ny nz) "
                        "avoid this", source, 100 * left)
    # a scan's loose vertices (holes, debris) and small pieces have no place in a template:
    # an unconnected vertex makes the ARAP system singular
    n_v = len(V)
    V, F, _ = largest_component(V, F)
    if len(V) < n_v:
        log.info("template: kept its largest connected piece (%d of %d vertices)", len(V), n_v)
    if len(F) > cfg["template_faces"]:
        V, F = simplify(V, F, cfg["template_faces"])
        V, F, _ = largest_component(V, F)  # simplification can pinch off small pieces
    st = run.stage(2)
    write_npz(st / "template.npz", V=V, F=F, z=z)
    write_ply(st / "template.ply", norms.get(source, norm).to_input(V), F)
    write_json(st / "template.json", {"source": source, "vertices": int(len(V)),
                                      "faces": int(len(F)), "candidates": tried})
    return {"V": V, "F": F, "z": z, "source": source}


def template_from_file(run: Run, path):
    """A template file (``fit --template``) in the generators' frame, found as an input's
    would be (``prealign.frame_for``): centred, scaled like the inputs and, where the run
    turned its inputs onto one reference, turned onto it too, so that the file may come in
    any orientation and size. -> (V (n, 3) normalized frame, F (m, 3), its Normalization)."""
    from gencorres import config as config_mod
    from gencorres import prealign

    shape = read_shape(path)
    if shape.F is None:
        raise GencorresError(f"{path}: the template must be a mesh (this file has no faces)")
    norm = prealign.frame_for(run, shape, config_mod.for_run(run))
    return norm.to_unit(shape.V), shape.F, norm


CLOUD_SEARCH = 3  # see choose_template: how far past the first candidates a cut cloud sends it


def template_rank(defects: tuple, left_off: float) -> tuple:
    """The order of template candidates, lowest first: whole before cut (a cloud's Poisson
    mesh leaving more than meshing.LEFT_OFF_WARN of its points off), then the fewest
    handles and holes, then the smallest share left off."""
    return (left_off > LEFT_OFF_WARN, sum(defects), round(float(left_off), 3))


def _candidate(entry: dict, model, z: np.ndarray, c: dict, cfg: dict, norm, dev):
    """A template candidate's mesh (normalized frame), its (handles, holes) and the share
    of its points it leaves off (models/meshing.points_left_off; 0 for a mesh): a mesh's
    own (a scan with holes: the watertight surface through it, meshing.closed_surface,
    unless ``template_holes = "keep"``), a point cloud's Poisson mesh
    (``template_from_points = "poisson"``) or the generator's surface at z on a fine grid.
    -> ((V, F) or None, (g, b), left_off)."""
    import torch

    from gencorres.geometry.mesh import handles_and_holes
    from gencorres.models.meshing import closed_surface, extract_surface
    from gencorres.models.regularizers import decoder_as_numpy

    shape = read_shape(entry["source"], entry["name"])
    if shape.F is not None:
        V, F = norm.to_unit(shape.V), shape.F
        if choice("stage2", "template_holes", cfg.get("template_holes", "close")) == "close":
            closed = closed_surface(V, F)  # a template with holes gives every fit its holes
            if closed is not None:
                V, F = closed
        return (V, F), handles_and_holes(V, F), 0.0
    how = choice("stage2", "template_from_points", cfg.get("template_from_points", "poisson"))
    mesh = extract_surface(decoder_as_numpy(model.decoder, torch.as_tensor(
        z, dtype=torch.float32, device=dev)), resolution=2 * c["grid"])
    if mesh is None:
        return None, (0, 0), 1.0
    P = norm.to_unit(shape.V)
    if how == "poisson":
        N = None if shape.N is None else norm.normals_to_unit(shape.N)
        mesh = points_template(P, N, *mesh)
    return mesh, handles_and_holes(*mesh), points_left_off(mesh, P)


def points_template(P: np.ndarray, N: np.ndarray | None, VD: np.ndarray, FD: np.ndarray):
    """A template mesh for a point cloud P (p, 3) (normalized frame): Poisson
    reconstruction of its own points (finer than the generator's surface, whose Chamfer to
    the inputs is a few % of the height; models/meshing.cloud_mesh: outliers left out),
    with its normals (given, or estimated and signed from outside), or those turned to
    agree with the generator's surface (VD, FD) at the nearest point, whichever Poisson
    mesh stays on the points. The generator's surface itself where Poisson gives nothing.
    -> (V, F)."""
    from gencorres.models.meshing import cloud_mesh

    mesh = cloud_mesh(P, N, toward=(VD, FD))
    if mesh is None:
        log.warning("template: Poisson reconstruction of the point cloud gave no surface; "
                    "using the generator's")
        return VD, FD
    return mesh


def for_this_run(run: Run, cfg: dict) -> dict:
    """The [stage2] section ``cfg`` as it applies to ``run``: the margin a rigid restart
    must win by (``turn_margin``) rests on the shapes having been turned onto one
    reference before stage I; in a run that did not turn them it is 0."""
    info = run.inputs()
    if "frames" in info and info.get("align", {}).get("rotate", False):
        return cfg
    return dict(cfg, turn_margin=0.0)


def register(run: Run, cfg: dict, template_file=None, workers: int | None = None,
             device: str = "auto") -> dict:
    """Stage II with the [stage2] section ``cfg`` of the configuration. Each shape's fit is
    written as soon as it is done, so a killed run resumes where it stopped."""
    from gencorres.registration.guided import Quality, knn_graph, path_to, shortest_path_parents
    from gencorres.stage1 import load_model

    st = run.stage(2)
    cfg = for_this_run(run, cfg)
    spectral_points(cfg)  # a bad value is refused before any work
    if distributed.is_main():
        run.record_upstream(2)  # the stage I it is made from (Run.stale)
    if not (st / "template.json").is_file() and distributed.is_main():  # written last
        choose_template(run, cfg, template_file, device)
    distributed.barrier()
    with np.load(st / "template.npz") as t:
        V, F, z_t = t["V"], t["F"], t["z"]
    tmpl_name = run.template_name()
    _, every, mu_all, _, _ = load_model(run, device)
    names = run.names()  # the inputs only: augmentation shapes get no fit
    mu = mu_all[[every.index(n) for n in names]]
    quality = Quality.from_config(cfg)
    edge = mean_edge_length(V, F)
    fits = st / "fits"
    t0 = time.perf_counter()

    def done(name):
        return (fits / f"{name}.npz").is_file()

    def failures(r: dict) -> list[str]:
        return fit_failures(quality, _as_result(r), edge, r["geodesic"], r.get("rivals"),
                            r["missing"], r.get("points", False))

    def save(r: dict, route: str):
        r["failures"] = failures(r)
        r["passed"] = not r["failures"]
        _write_fit(fits / f"{r['name']}.npz", r | {"route": route})

    def stopped(bar, left):
        bar.close()
        return Interrupted(f"stage II stopped with {left} shape(s) left to fit; every "
                           f"finished fit is saved in {fits}")

    def run_jobs(jobs, desc):
        if not jobs:  # this rank's share can be empty
            return
        cores = max(1, (os.cpu_count() or 1) // int(os.environ.get("LOCAL_WORLD_SIZE", "1")))
        cores = min(cores, int(os.environ.get("GENCORRES_THREADS") or cores))  # --threads
        workers_n = max(1, min(workers or cfg.get("workers") or cores, len(jobs)))
        bar = progress.bar(len(jobs), progress.stage_label(2, desc), unit="shape")
        if workers_n == 1:
            _init_worker(str(run.path), device, None)
            for k, (name, parent) in enumerate(jobs):
                if stop_requested():
                    raise stopped(bar, len(jobs) - k)
                yield _fit_job(name, parent, cfg)
                bar.update(1)
        else:
            ctx = get_context("spawn")
            # the cores shared out: each worker's torch and BLAS pools get its share
            share = max(1, cores // workers_n)
            pool = ProcessPoolExecutor(workers_n, mp_context=ctx, initializer=_init_worker,
                                       initargs=(str(run.path), device, share, os.getpid()))
            try:
                todo = {pool.submit(_fit_job, n, p, cfg) for n, p in jobs}
                while todo:
                    finished, todo = wait(todo, timeout=0.5, return_when=FIRST_COMPLETED)
                    for fut in finished:
                        yield fut.result()
                        bar.update(1)
                    if stop_requested() and todo:
                        raise stopped(bar, len(todo))
            finally:  # on a stop or an error, the workers go too
                for proc in list((pool._processes or {}).values()):
                    proc.terminate()
                pool.shutdown(wait=True, cancel_futures=True)
        bar.close()

    # the template fits itself
    if tmpl_name in names and not done(tmpl_name) and distributed.is_main():
        save({"name": tmpl_name, "parent": None, "X": V, "residual": 0.0, "coverage": 1.0,
              "distortion": 0.0, "missing": 0, "hypothesis": "template", "geodesic": 0.0,
              "scores": {}, "seconds": 0.0}, "template")
    distributed.barrier()
    # direct, interpolation-guided paths (several processes: each fits its share)
    jobs = distributed.shard([(n, None) for n in names if not done(n)])
    for r in run_jobs(jobs, "template fitting"):
        save(r, "from template")
    distributed.barrier()
    stats = {n: _stats(fits / f"{n}.npz") for n in names}
    # Every later step is decided by the first pass (kept in first_pass.json) and the refits
    # kept so far, so a resumed run takes the same steps.
    first = st / "first_pass.json"
    if not first.is_file() and distributed.is_main():  # (a run whose fallback ran before
        write_json(first, {n: bool(stats[n]["passed"]) for n in names})  # it: as it is)
    distributed.barrier()
    passed_first = json.loads(first.read_text())
    passed_first = {n: bool(passed_first.get(n, stats[n]["passed"])) for n in names}
    # the neighbours' opinion: each passed fit refitted from the first-pass fits of the
    # passed shapes nearest its code; a refit that passes and scores lower replaces it, or
    # one in doubt that scores much lower (see neighbour_parents, outscored_by)
    k_nb = int(cfg.get("neighbour_refits", 0))
    if k_nb > 0:
        asked = st / "neighbours"  # each refit as it ends: a resumed run redoes none
        asked.mkdir(exist_ok=True)
        jobs = [(n, p) for n in names if passed_first[n] and n != tmpl_name
                for p in neighbour_parents(names, mu, passed_first, n, k_nb, tmpl_name)]
        mine = [j for j in distributed.shard(jobs)
                if not (asked / f"{j[0]}__{j[1]}.npz").is_file()]
        for r in run_jobs(mine, "neighbour refits"):
            _write_fit(asked / f"{r['name']}__{r['parent']}.npz", r)
        distributed.barrier()  # every refit ends before any kept fit changes: each started
        if distributed.is_main():  # from a first-pass fit, however the run was resumed
            for n in names:
                route = stats[n]["route"]
                if route.startswith("refit from"):
                    continue  # replaced already (a resumed run)
                best = outscored_by(stats[n], [_read_fit(asked / f"{n}__{p}.npz")
                                               for m, p in jobs if m == n],
                                    failures, quality.ambiguous_margin)
                if best is not None:
                    save(best, f"refit from {best['parent']}")
        distributed.barrier()
        stats = {n: _stats(fits / f"{n}.npz") for n in names}
    # the fallback: through the kNN graph of the latents, for the shapes that failed.
    # Round 1 refits each from passed shapes (the last hop of its shortest path from the
    # template, then its nearest passed codes); each later round from the shapes the round
    # before made pass, so a path can chain through several refitted neighbours. A shape
    # that passed the first pass but whose kept refit fails (named by ``outscored_by``'s
    # second rule) is no parent and no node of a path; it is not refitted again either
    # (its refits from its nearest passed shapes were the fallback's own jobs).
    parent_ok = {n: passed_first[n] and bool(stats[n]["passed"]) for n in names}
    failed = [n for n in names if not passed_first[n]]
    rounds_run = 0
    if failed:
        Z = np.vstack([z_t[None], mu])  # node 0: the template
        W = knn_graph(Z, cfg["knn"]).tolil()
        for n in failed:  # the direct edge is known to fail: go around it
            W[0, 1 + names.index(n)] = 0
            W[1 + names.index(n), 0] = 0
        W = W.tocsr()
        W.eliminate_zeros()
        tried = st / "fallback"  # each refit as it ends: a resumed run redoes none
        tried.mkdir(exist_ok=True)

        def kept(n, p):
            return tried / f"{n}__{p}.npz"

        def refits(jobs):
            mine = distributed.shard(jobs)
            for r in run_jobs([j for j in mine if not kept(*j).is_file()], "fallback paths"):
                _write_fit(kept(r["name"], r["parent"]), r)
            distributed.barrier()
            return [_read_fit(kept(n, p)) for n, p in jobs]  # every rank's, in job order

        def rank(r):  # passes, then fails but trusted (see ``replaces``), then the score
            failed = bool(failures(r))
            return (failed, failed and is_turn(r["hypothesis"]), _score(r))

        results = {}  # name -> the best refit by rank (a tie: the first in job order)
        done_pairs = set()
        newly = {n for n in names if parent_ok[n]}
        for _ in range(max(1, int(cfg.get("fallback_rounds", 1)))):
            passed = {n: parent_ok[n] or (n in results and not failures(results[n]))
                      for n in names}
            allowed = np.array([True] + [passed[n] for n in names])
            pred = shortest_path_parents(W, 0, allowed)
            parents_ok = {n: {"passed": n in newly} for n in names}
            jobs = []
            for n in (m for m in failed if not passed[m]):
                jobs += [(n, p) for p in fallback_parents(
                    names, mu, parents_ok, n, path_to(pred, 1 + names.index(n)),
                    cfg["fallback_parents"], exclude={q for m, q in done_pairs if m == n})]
            if not jobs:
                break
            rounds_run += 1
            done_pairs.update(jobs)
            changed = set()
            for r in refits(jobs):
                best = results.get(r["name"])
                if best is None or rank(r) < rank(best):
                    results[r["name"]] = r
                    changed.add(r["name"])
            newly = {n for n, r in results.items() if not failures(r)} - {
                n for n in names if passed[n]}
            if distributed.is_main():  # before the next round starts from these fits
                for n in sorted(changed):
                    r, old = results[n], stats[n]
                    if old["route"] == f"graph via {r['parent']}":
                        continue  # saved already (a resumed or repeated run)
                    if replaces(r, old, bool(failures(r))):
                        save(r, f"graph via {r['parent']}")
            distributed.barrier()
            stats = {n: _stats(fits / f"{n}.npz") for n in names}
    if distributed.is_main():
        report = write_outputs(run, names, V, F, stats)
        report["from_maps"] = fits_from_maps(run, cfg, names, V, F, report["failed"])
        report.update(seconds=round(time.perf_counter() - t0, 1), template=tmpl_name,
                      fallback_tried=len(failed), fallback_rounds=rounds_run,
                      fallback_used=sum(
                          s["route"].startswith("graph") for s in stats.values()),
                      neighbour_refits_kept=sum(
                          s["route"].startswith("refit from") for s in stats.values()))
        write_json(st / "report.json", report)
    distributed.barrier()
    return run.stage_report(2)


def fits_from_maps(run: Run, cfg: dict, names: list, V: np.ndarray, F: np.ndarray,
                   failed) -> dict:
    """Every fit made again from the collection's maps (``[stage2] from_maps``): each
    shape's map to the template's input, refined and voted on as `eval`'s maps are
    (pipeline.PairMaps from stage II's fits, the run's ``[maps]`` section; the paths run
    through the check's hub pairs, ``[maps] check_hubs``, ``check_links``), says where on
    the shape each template vertex lies (the mean of the shape's vertices mapped to it,
    a cloud's inliers only), and the template is deformed onto those points as rigidly as
    possible (registration/arap.landmark_arap; a vertex nothing maps to, as on a scan
    missing a hand, follows ARAP alone). Where the fits guided by the implicit generator
    take a limb the wrong way and ZoomOut with the consensus puts it right, stage III then
    learns the right one (hard12 raw scans, template-to-all error of the fits: 8.1 -> 2.2
    on the worst body; docs/benchmarks.md, "Stage II's fits made again from the maps").

    Writes RUN/stage2/mapped/NAME.npz (X (n_t, 3), normalized frame) for every input, the
    template's own fit as it is; nothing where it is off or where ``maps_skipped`` says
    why (torchrun, a template file, maps not refined). Returns what it did: {"skipped":
    why} or ``remade_from_maps``'s report. Stage III's later rounds (``[stage3] rounds``)
    make the fits again in the same way from its generator's maps."""
    from gencorres.config import for_run

    out = run.stage(2) / "mapped"
    cfg_maps = for_run(run)["maps"]
    why = ("[stage2] from_maps = false" if not cfg.get("from_maps", True)
           else maps_skipped(run, names, cfg_maps))
    if why:
        shutil.rmtree(out, ignore_errors=True)  # stage III learns from the fits themselves
        return {"skipped": why}
    X_new, report = remade_from_maps(run, names, V, F, failed, run.stage(2) / "shapes",
                                     cfg_maps)
    shutil.rmtree(out, ignore_errors=True)
    for n, X in X_new.items():
        write_npz(out / f"{n}.npz", X=X)
    log.info("stage II's fits made again from %d maps; moved most: %s", report["pairs"],
             ", ".join(f"{n} {d:.3f}" for n, d in moved_most(report["moved"])))
    return report


def moved_most(moved: dict, k: int = 3) -> list:
    """The ``k`` fits moved most by ``remade_from_maps`` ({name: mean displacement /
    sqrt(template area)}, its report's "moved"): [[name, displacement]], the most first."""
    return [[n, d] for n, d in sorted(moved.items(), key=lambda kv: -kv[1])[:k]]


def maps_skipped(run: Run, names: list, cfg_maps: dict) -> str | None:
    """Why the fits cannot be made again from the collection's maps in this run (None:
    they can): under torchrun (one process's minutes of maps: the other ranks would wait
    past the barrier's timeout), where the template is no input (a template file: no map
    reaches it), where the maps are not refined ([maps] refine = "none"), or for one
    shape."""
    T = run.template_name()
    return ("under torchrun" if distributed.world_size() > 1 else
            f"the template ({T}) is no input" if T not in names else
            "[maps] refine = 'none'" if cfg_maps.get("refine", "zoomout") == "none" else
            "one shape" if len(names) < 2 else None)


def remade_from_maps(run: Run, names: list, V: np.ndarray, F: np.ndarray, failed,
                     meshes, cfg_maps: dict) -> tuple[dict, dict]:
    """Stage II's fits made again from the collection's maps (``fits_from_maps`` says how),
    the maps started from the meshes in ``meshes`` (a folder of NAME.ply in template
    topology, input frame: stage II's fits, RUN/stage2/shapes, or a stage III round's
    generated meshes, RUN/stage3/shapes), each landmark fit from the shape's stage II fit.
    Only where ``maps_skipped`` said None. -> ({name: X (n_t, 3), normalized frame; the
    template's own stage II fit as it is}, {"pairs", "seconds", "moved": {name: mean
    displacement from its stage II fit / sqrt(template area)}, "mapped": {name: share of
    the template's vertices that some vertex of the shape maps to}})."""
    from gencorres import pipeline
    from gencorres.geometry.nearest import Nearest
    from gencorres.geometry.points import inliers
    from gencorres.registration.arap import landmark_arap

    T = run.template_name()
    t = time.perf_counter()
    hubs, links = int(cfg_maps.get("check_hubs", 8)), int(cfg_maps.get("check_links", 4))
    pairs = pipeline.hub_pairs_of(run, names, failed, hubs, links)[0] if hubs else []
    pairs = list(dict.fromkeys(pairs + [(n, T) for n in names if n != T]))
    # the voted maps unpolished ([maps] polish): the polish was measured on `eval`'s maps
    # only, not on the fits made again from them
    made = pipeline.PairMaps(run, pipeline.Refiner({**cfg_maps, "polish": False}),
                             stoppable=True, meshes=meshes, failed=failed)
    made.refine(pairs)
    maps = made.vote()[0] if made.refiner.sync else made.maps
    norms, area = run.normalizations(), surface_area(V, F)
    with np.load(run.stage(2) / "fits" / f"{T}.npz") as f:
        near_t = Nearest(f["X"])  # the template on its own input
    # every input is in a pair: its vertices and faces as the maps read them (``generated``)
    P_T = norms[T].to_unit(made.cache[T][0])  # (n_T, 3)
    moved, mapped, X_new = {}, {}, {}
    for n in names:
        with np.load(run.stage(2) / "fits" / f"{n}.npz") as f:
            X = f["X"]  # (n_t, 3)
        if n == T:
            X_new[n] = X
            continue
        V_in, F_in = made.cache[n][0], made.cache[n][3]
        P = norms[n].to_unit(V_in)  # (n_S, 3)
        keep = inliers(P) if F_in is None else np.arange(len(P))
        tau = near_t(P_T[maps[(n, T)][keep]])[0]  # (k,) template vertex of each kept vertex
        cnt = np.bincount(tau, minlength=len(V)).astype(np.float64)  # (n_t,)
        targets = np.stack([np.bincount(tau, weights=P[keep, k], minlength=len(V))
                            for k in range(3)], 1) / np.maximum(cnt, 1)[:, None]  # (n_t, 3)
        X_new[n] = landmark_arap(V, F, targets, (cnt > 0).astype(np.float64), init=X)
        moved[n] = round(float(np.linalg.norm(X_new[n] - X, axis=1).mean() / np.sqrt(area)), 4)
        mapped[n] = round(float((cnt > 0).mean()), 4)
    return X_new, {"pairs": len(pairs), "seconds": round(time.perf_counter() - t, 1),
                   "moved": moved, "mapped": mapped}


def replaces(r: dict, old: dict, r_failed: bool) -> bool:
    """Whether a fallback refit ``r`` (with ``r_failed``: it fails the quality test)
    replaces the kept fit whose stats are ``old``: one that passes always; one that fails
    where the old fit has parts it could not decode, or where its score is lower and its
    hypothesis is no rigid restart ("turn1", "turn2"). The inputs were turned onto one
    reference before stage I, so a turn is the unlikely answer (``counted``), and one that
    fails is no evidence that the alignment was wrong: on hard12 scans with holes a failed
    turn2 refit scored 10 % below the failed first-pass fit of a body in a lunge and
    replaced it, 0.379 sqrt(area) from the truth against 0.112, where the two failed
    refits that were no turn went from 0.093 to 0.068 and from 0.072 to 0.067
    (docs/benchmarks.md, "Stage II's fallback: a failed turn replaces nothing")."""
    if not r_failed or old.get("missing"):
        return True
    return not is_turn(r["hypothesis"]) and _score(r) < _score(old)


def neighbour_parents(names: list, mu: np.ndarray, passed: dict, name: str, k: int,
                    template: str | None = None) -> list:
    """The shapes whose first-pass fits a passed fit of ``name`` is refitted from
    (``[stage2] neighbour_refits``): the ``k`` passed inputs (``passed``: name -> whether
    its first-pass fit passed) nearest its code in ``mu`` (S, d), nearest first, neither
    ``name`` nor the ``template`` (whose fit is the start the first pass took already).

    The first pass starts every fit from the template, along the latent line (or straight
    onto the input, or from a map from scratch); on point clouds of bodies whose arms
    touch the body each of those starts can land a limb on the torso or the head on an arm,
    and the fit passes the quality test, since the cloud's own geodesics take the same short
    cuts (hard12's 5k clouds: three bodies wrong in all their pairs, none named, every
    hypothesis wrong). Started from a nearby body's fit instead, the refit of one of them
    lay at 0.035 sqrt(area) from the truth against 0.072 and scored lower (1.44 against
    1.53); docs/benchmarks.md, "Stage II: passed fits refitted from their neighbours"."""
    return nearest_codes(names, mu, name, lambda n: passed[n] and n != template)[:max(k, 0)]


def outscored_by(kept: dict, refits: list, fails, margin: float) -> dict | None:
    """The neighbour refit (``neighbour_parents``) that replaces the passed first-pass fit
    ``kept``, or None. The lowest-scoring refit that passes and scores lower (``fails``:
    fit -> its failures in words); where none does, the lowest-scoring one whose only
    failure is ambiguity and whose score lies more than ``margin`` (a share) below the kept
    fit's: a first-pass fit that a nearby body's fit outscores by that much is no settled
    fit either, so the better-scored one is kept, and named by its own failure. (hard12's
    5k clouds: a body with both arms on the torso passed at 0.100 sqrt(area) from the
    truth, score 1.696; its refit from a neighbour lay at 0.055, score 1.394, 18 % lower,
    ambiguous against its own direct start 0.05 away. The ambiguous refits that scored
    2.7-6.2 % lower were worse or about as good: 0.055 against 0.034, 0.055 / 0.053,
    0.098 / 0.100, and 0.074 against 0.091 where a passing refit replaced the fit anyway.)"""
    s0 = _score(kept)
    better = [r for r in refits if _score(r) < s0 and not fails(r)]
    if better:
        return min(better, key=_score)
    doubt = [r for r in refits if _score(r) < (1.0 - margin) * s0
             and all(f.startswith("ambiguous") for f in fails(r))]
    return min(doubt, key=_score) if doubt else None


def fallback_parents(names: list, mu: np.ndarray, stats: dict, name: str, path: list,
                     k: int, exclude=()) -> list:
    """The passed shapes a failed fit of ``name`` is refitted from: the last hop of its
    shortest path from the template in the latent kNN graph (``path``: node indices,
    0 the template, i + 1 input i), then the passed inputs nearest its code in ``mu``
    (S, d), up to ``k`` in all, none of ``exclude`` (parents tried in an earlier round).
    The paper weighs each edge of that graph by the distortion of its own registration and
    composes along the best path; here the last hop is registered from each candidate and
    the best score kept, and a later round starts from the shapes the round before made
    pass (``register``)."""
    last = names[path[-2] - 1] if len(path) > 2 else None
    out = [last] if last is not None and stats[last]["passed"] and last not in exclude else []
    out += nearest_codes(names, mu, name,
                         lambda n: stats[n]["passed"] and n not in exclude and n != last)
    return out[:max(k, 0)]


def nearest_codes(names: list, mu: np.ndarray, name: str, keep) -> list:
    """The other inputs for which ``keep(name) -> bool`` holds, nearest ``name``'s code in
    ``mu`` (S, d) first: the parents of stage II's refits (``fallback_parents``,
    ``neighbour_parents``)."""
    i = names.index(name)
    order = np.argsort(np.linalg.norm(mu - mu[i], axis=1))
    return [names[j] for j in order if j != i and keep(names[j])]


def stage_done(run: Run) -> dict | None:
    return run.stage_report(2)


def fit_failures(quality, res, edge: float, geodesic: float, rivals, missing: int,
                 points: bool = False) -> list:
    """What a fit fails of the run's quality test, in words ([] when it passed): the
    ``Quality`` tests of ``res`` (coverage, stretch, residual, geodesic distortion, a rival
    hypothesis too close; ``points``: the target is a point cloud), and a path with
    ``missing`` undecodable shapes. Stage II's fits and ``match``'s new shapes are judged
    by this one function."""
    out = quality.failures(res, edge, geodesic, rivals, points)
    return out + ([f"{missing} path shape(s) undecodable"] if missing else [])


def _score(r: dict) -> float:
    """A fit's score (``hypothesis_scores``: lower is better) under its kept hypothesis;
    inf where it has none (the template's own fit)."""
    return float(r.get("scores", {}).get(r.get("hypothesis"), np.inf))


def _as_result(r: dict):
    from gencorres.registration.arap import ArapResult

    return ArapResult(r["X"], r["residual"], r["coverage"], r["distortion"])


def _write_fit(path, r: dict) -> None:
    """A fit as stage II keeps it: its vertices X and every other entry of ``r`` (JSON)."""
    write_npz(path, X=r["X"], stats=json.dumps({k: v for k, v in r.items() if k != "X"}))


def _stats(path) -> dict:
    """The entries of a kept fit but its vertices."""
    with np.load(path) as f:
        return json.loads(str(f["stats"]))


def _read_fit(path) -> dict:
    """A kept fit whole, as ``_write_fit`` wrote it."""
    with np.load(path) as f:
        return json.loads(str(f["stats"])) | {"X": f["X"]}


def write_outputs(run: Run, names, V, F, stats) -> dict:
    """Shapes in template topology (input frame) and each input's vertex map to the
    template (nearest fitted-template vertex of every input vertex)."""
    from gencorres.geometry.nearest import Nearest

    norms = run.normalizations()
    st = run.stage(2)
    per = {}
    for entry in run.inputs()["shapes"]:
        n = entry["name"]
        with np.load(st / "fits" / f"{n}.npz") as f:
            X = f["X"]
        write_ply(st / "shapes" / f"{n}.ply", norms[n].to_input(X), F)
        shape = read_shape(entry["source"], n)
        idx, _ = Nearest(X)(norms[n].to_unit(shape.V))
        write_map(st / "maps" / f"{n}.txt", idx)
        s = stats[n]
        per[n] = {k: s.get(k) for k in ("residual", "coverage", "distortion", "geodesic",
                                        "missing", "waypoints", "seconds", "route",
                                        "hypothesis", "scores", "rivals", "spectral_via",
                                        "passed", "failures")}
    hyp = [s["hypothesis"] for s in per.values() if s["hypothesis"]]
    return {"shapes": per, "passed": sum(s["passed"] for s in per.values()),
            "total": len(per), "failed": {n: s["failures"] for n, s in per.items()
                                          if not s["passed"]},
            "hypotheses_kept": {h: hyp.count(h) for h in sorted(set(hyp))}}
