"""The whole pipeline over a run folder: the final outputs, maps between any two shapes, new
shapes fitted to a finished run, and a run scored against ground truth.

    RUN/shapes/NAME.ply    the final generated mesh of each input (template topology)
    RUN/maps/NAME.txt      for each input vertex, its template vertex (0-based)
    RUN/report.json        which stage the outputs come from, the time of every stage

A map A -> B goes through the template: each vertex of A is located (face, barycentric
weights) on A's generated mesh, the same point is taken on B's generated mesh, and its
nearest vertex of B is the answer. Then (``[maps] refine = "zoomout"``, the default) that
map starts ZoomOut between A and B (registration/spectral.py), once per first basis size
of ``k_init``, and a geodesic test picks among these candidates and the generator's map.
Over a collection of pairs (``eval``), ``[maps] sync`` then replaces each map by the
consensus of the paths through the other shapes (registration/synchronize.py); the same
votes name a shape whose maps disagree with the collection, which ``check`` looks for after
every fit, with a few maps per shape.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gencorres import progress
from gencorres.config import choice
from gencorres.errors import GencorresError
from gencorres.fsutil import atomic_path, write_json, write_npz
from gencorres.geometry.mesh import closest_barycentric, mean_edge_length
from gencorres.geometry.nearest import Nearest
from gencorres.io import read_shape, write_map
from gencorres.run import Run

log = logging.getLogger("gencorres")

STAGE_DIRS = ("stage1", "stage2", "stage3", "shapes", "maps", "check", "eval", "augment")
STAGE_FILES = ("report.json", "config.toml")


# ----------------------------------------------------------------------------- outputs

def publish(run: Run, stage: int, timings: dict) -> dict:
    """Copy stage ``stage``'s shapes and maps to RUN/shapes and RUN/maps (each file written
    to a temporary name and renamed) and write RUN/report.json, whose seconds per stage
    are the last report's with ``timings`` (the stages run now) over them."""
    old = run.report().get("seconds", {}) if (run.path / "report.json").is_file() else {}
    src = run.stage(stage)
    for sub in ("shapes", "maps"):
        for f in sorted((src / sub).iterdir()):
            if f.name.startswith("."):
                continue
            with atomic_path(run.path / sub / f.name) as tmp:
                shutil.copyfile(f, tmp)
    names = run.names()
    report = {"outputs_from": f"stage{stage}", "shapes": len(names),
              "template": run.template_name(),
              # shapes whose template fit failed: their maps are not to be trusted
              "failed": run.failed(),
              # shapes whose maps disagree with the collection (`gencorres check`)
              "disagreeing": run.disagreeing(),
              "augmentation_shapes": len(run.augment_names()),
              "seconds": {**old, **timings}}
    how = run.inputs().get("align")
    if how:  # the rigid pre-alignment: the reference, and which candidate placed each shape
        report["alignment"] = {k: how[k] for k in ("reference", "chosen", "second_opinions",
                                                   "upright", "tipped", "turned_round",
                                                   "facing_unsure", "seconds")
                               if k in how}
    r2 = run.stage_report(2) or {}
    if r2.get("hypotheses_kept"):  # which stage II hypothesis won, how often
        report["stage2_hypotheses"] = r2["hypotheses_kept"]
    made = r2.get("from_maps") or {}
    if "moved" in made:  # the fits made again from the maps ([stage2] from_maps)
        from gencorres.stage2 import moved_most

        report["stage2_from_maps"] = {"pairs": made["pairs"], "seconds": made["seconds"],
                                      "moved_most": moved_most(made["moved"])}
    s1 = run.stage(1) / "report.json"
    if s1.is_file():
        report["stage1_chamfer_pct_height"] = json.loads(s1.read_text())[
            "mean_chamfer_pct_height"]
    s3 = run.stage(3) / "report.json"
    if stage == 3 and s3.is_file():
        r3 = json.loads(s3.read_text())
        report["stage2_chamfer_pct_height"] = r3["mean_chamfer_pct_height_stage2"]
        report["stage3_chamfer_pct_height"] = r3["mean_chamfer_pct_height"]
        if r3.get("rounds"):  # what stage III's later rounds learnt from ([stage3] rounds)
            report["stage3_rounds"] = r3["rounds"]
    write_json(run.path / "report.json", report)
    return report


def clear_stale(run: Run, k: int) -> str | None:
    """Remove stage k's folder where it was made from an earlier stage k - 1 (``Run.stale``:
    its fits or generator belong to a model that is gone, and a resumed stage would mix
    the two), saying why in a warning; returns why, or None where nothing was removed.
    Rank 0 removes and warns, every rank returns the same answer."""
    from gencorres import distributed

    why = run.stale(k)
    distributed.barrier()  # every rank has looked before rank 0 removes it
    if why and distributed.is_main():
        log.warning("%s; making it again", why)
        shutil.rmtree(run.stage(k))
    distributed.barrier()
    return why


def clear(run: Run):
    """Remove what a gencorres run wrote (only its own files and folders)."""
    for d in STAGE_DIRS:
        shutil.rmtree(run.path / d, ignore_errors=True)
    for f in STAGE_FILES:
        (run.path / f).unlink(missing_ok=True)
    info = run.inputs() if run.exists() else {}
    # the augmentation's files are gone with RUN/augment; the frames are made again
    if any(k in info for k in ("augment", "frames")):
        for k in ("augment", "augment_made", "frames", "align"):
            info.pop(k, None)
        write_json(run.inputs_file, info)


# ----------------------------------------------------------------------------- maps

class Located:
    """The vertices of a shape located on its generated mesh: faces (n,), weights (n, 3)."""

    def __init__(self, V: np.ndarray, Y: np.ndarray, F: np.ndarray):
        self.face, self.W = closest_barycentric(Y, F, V)
        self.F = F

    def on(self, Y_other: np.ndarray) -> np.ndarray:
        """The same surface points on another generated mesh (template topology): (n, 3)."""
        return np.einsum("nc,ncd->nd", self.W, Y_other[self.F[self.face]])


def generated(run: Run, name: str, meshes: Path | None = None):
    """(input vertices, generated vertices, template faces, input faces or None) of a run's
    shape, in the input frame; ``meshes``: a folder of NAME.ply in template topology to
    take instead of the run's outputs (stage II's fits, RUN/stage2/shapes)."""
    if meshes is None:
        Y, F = run.generated(name)
    else:
        mesh = read_shape(meshes / f"{name}.ply")
        Y, F = mesh.V, mesh.F
    source = run.input_shape(name)
    return source.V, Y, F, source.F


def is_cloud(shape: tuple) -> bool:
    """Whether a shape as from ``generated`` is a point cloud (its input has no faces)."""
    return shape[3] is None or not len(shape[3])


def has_rim(shape: tuple) -> bool:
    """Whether a shape as from ``generated`` is a mesh with a rim: a boundary edge or a
    loose vertex (holes, a missing hand). A point cloud has no rim to tell: False."""
    if is_cloud(shape):
        return False
    from gencorres.geometry.mesh import rim

    return bool(rim(len(shape[0]), shape[3]).any())


def has_handles(shape: tuple) -> bool:
    """Whether a shape as from ``generated`` is a closed mesh (no rim: ``has_rim``) with
    more handles than its generated mesh (the template's topology): limbs merged where
    they touched, whose geodesics take short cuts across the merges."""
    if is_cloud(shape) or has_rim(shape):
        return False
    from gencorres.geometry.mesh import handles_and_holes

    V, Y, F, FV = shape
    return handles_and_holes(V, FV)[0] > handles_and_holes(Y, F)[0]


def _bool_or_auto(cfg_maps: dict, key: str):
    """``[maps] key`` where it is true, false or "auto" (the default), else a
    GencorresError (a dict given to ``Refiner`` is not checked by ``config.resolve``)."""
    value = cfg_maps.get(key, "auto")
    if value not in (True, False, "auto"):
        raise GencorresError(f"[maps] {key} = {value!r}: choose true, false or 'auto'")
    return value


class Refiner:
    """ZoomOut refinement of the generator's maps, as the run's ``[maps]`` section says,
    with each shape's Laplacian basis computed once (keyed by name or file)."""

    def __init__(self, cfg_maps: dict):
        from gencorres.registration import spectral

        self.cfg = dict(cfg_maps)  # what a saved refinement is matched against (REFINED)
        mode = choice("maps", "refine", cfg_maps.get("refine", "zoomout"))
        try:
            starts = [int(k) for k in str(cfg_maps["k_init"]).split(",")]
        except ValueError:
            raise GencorresError(f"[maps] k_init = {cfg_maps['k_init']!r}: give basis sizes "
                                 "separated by commas, like \"5,15\"")
        if not starts or min(starts) < 2 or max(starts) > cfg_maps["k_final"]:
            raise GencorresError(f"[maps] k_init = {cfg_maps['k_init']!r}: each must be "
                                 f"between 2 and k_final = {cfg_maps['k_final']}")
        self.on = mode == "zoomout"
        self.schedules = [spectral.schedule(k, cfg_maps["k_fine"], cfg_maps["k_final"],
                                            cfg_maps["step"]) for k in starts]
        self.k_max = int(cfg_maps["k_final"])
        self.check = bool(cfg_maps["check"])
        self.scratch = choice("maps", "scratch", cfg_maps.get("scratch", "doubt"))
        self.scratch_doubt = float(cfg_maps.get("scratch_doubt", 0.05))
        self.scratch_ratio = float(cfg_maps.get("scratch_ratio", 1.0))
        self.scratch_points = bool(cfg_maps.get("scratch_points", False))
        k0 = min(20, self.k_max)  # the map from scratch: fitted at 20, then ZoomOut
        self.scratch_ks = spectral.schedule(k0, k0, self.k_max, cfg_maps["step"])
        self.sync = self.on and bool(cfg_maps.get("sync", True))
        self.disagree = float(cfg_maps.get("disagree", 0.0))  # 0: no shape named by its maps
        self.sync_votes = choice("maps", "sync_votes", cfg_maps.get("sync_votes", "auto"))
        self.sync_rounds = int(cfg_maps.get("sync_rounds", 2))
        # where the generator's own map of a refined pair votes in its consensus too
        self.sync_generator = _bool_or_auto(cfg_maps, "sync_generator")
        # after the consensus, which pairs are refined again from its maps and voted on
        self.sync_again = choice("maps", "sync_again", cfg_maps.get("sync_again", "points"))
        k1 = min(int(cfg_maps.get("again_from", 30)), self.k_max)
        self.again_ks = spectral.schedule(k1, k1, self.k_max, cfg_maps["step"])
        self.again_passes = int(cfg_maps.get("again_passes", 2))
        if self.sync_rounds < 1:
            raise GencorresError(f"[maps] sync_rounds = {self.sync_rounds}: give 1 or more "
                                 "(sync = false turns the consensus off)")
        if self.again_passes < 1:
            raise GencorresError(f"[maps] again_passes = {self.again_passes}: give 1 or more "
                                 "(sync_again = \"off\" refines no pair again)")
        self.partial = _bool_or_auto(cfg_maps, "partial")
        self.partial_share = float(cfg_maps.get("partial_share", 0.04))
        self.max_vertices = int(cfg_maps["max_vertices"])
        # shapes above max_vertices: refined on this many of their vertices (0: they keep T0)
        self.subsample = min(int(cfg_maps.get("subsample", 0)), self.max_vertices)
        self.smooth_w = float(cfg_maps.get("smooth", 0.0))
        self.smooth_steps = int(cfg_maps.get("smooth_steps", 10))
        if self.smooth_w < 0 or self.smooth_steps < 1:
            raise GencorresError(f"[maps] smooth = {self.smooth_w}, smooth_steps = "
                                 f"{self.smooth_steps}: give a weight of 0 or more (0: off) "
                                 "and at least one step")
        self.domain = choice("maps", "domain", cfg_maps.get("domain", "input"))
        self.points = choice("maps", "points", cfg_maps.get("points", "auto"))
        self.points_moved = float(cfg_maps.get("points_moved", 3.0))
        if not self.points_moved >= 0:
            raise GencorresError(f"[maps] points_moved = {cfg_maps.get('points_moved')!r}: "
                                 "give 0 or more (x100 of sqrt(area), as the errors)")
        # whether [maps] points applies (``keeps``, ``for_points``): set by the callers that
        # make the maps a user gets (``pair_maps``, ``match``); the check leaves it off, its
        # refined maps are what names a fit gone wrong
        self.keep_points = False
        # after the vote: one ZoomOut step at polish_k eigenfunctions from each voted map
        # between two meshes with no rim ("auto"; ``polishes``)
        self.polish = _bool_or_auto(cfg_maps, "polish")
        self.polish_k = int(cfg_maps.get("polish_k", 250))
        if self.polish is not False and self.polish_k < self.k_max:
            raise GencorresError(f"[maps] polish_k = {self.polish_k}: give k_final "
                                 f"({self.k_max}) or more (polish = false turns it off)")
        self.bases: dict = {}
        self.views: dict = {}

    def partial_for(self, dst: tuple) -> bool:
        """Whether maps onto B (``dst`` as from ``generated``) mark A's vertices that have
        no counterpart: [maps] partial, where "auto" means B is a mesh with a rim (a
        boundary edge or a loose vertex: holes, a missing hand). A point cloud has no rim
        to tell, so "auto" leaves its maps whole."""
        if self.partial != "auto":
            return bool(self.partial)
        return has_rim(dst)

    def generator_votes(self, key_A, src: tuple, key_B, dst: tuple) -> bool:
        """Whether the generator's own map of a refined pair votes in the pair's consensus
        beside the refined map ([maps] sync_generator; "auto": where either shape is a mesh
        with a rim, whose Laplacian basis its holes bend; each shape's rim found once per
        key). ``src``, ``dst``: as from ``generated``."""
        if self.sync_generator != "auto":
            return bool(self.sync_generator)
        return any(self.once("rim", key, lambda shape=shape: has_rim(shape))
                   for key, shape in ((key_A, src), (key_B, dst)))

    def votes_equally(self, key, shape: tuple) -> bool:
        """Whether the pairs with this shape vote equally in the consensus ([maps]
        sync_votes; "auto": a point cloud, whose distortion is measured on its kNN graph,
        or a closed mesh with handles the template lacks (``has_handles``), whose geodesics
        take short cuts across its merges: either ranks maps poorly), found once per key."""
        if self.sync_votes != "auto":
            return self.sync_votes == "equal"
        return self.once("equal", key, lambda: is_cloud(shape) or has_handles(shape))

    def once(self, what: str, key, make):
        """``make()`` for this shape (``key``), made on the first call and kept in
        ``views`` under (what, key)."""
        if (what, key) not in self.views:
            self.views[(what, key)] = make()
        return self.views[(what, key)]

    def keeps(self, src: tuple, dst: tuple) -> bool:
        """Whether the map from ``src`` to ``dst`` (as from ``generated``) is the
        generator's, not refined at all: ``keep_points``, ``[maps] points = "generator"``
        and A or B a point cloud."""
        return self._points_rule("generator", src, dst)

    def _points_rule(self, mode: str, src: tuple, dst: tuple) -> bool:
        """Whether ``[maps] points = mode`` applies to the pair: ``keep_points`` and A or B
        a point cloud."""
        return self.keep_points and self.points == mode and (is_cloud(src) or is_cloud(dst))

    def for_points(self, src: tuple, dst: tuple, T_raw: np.ndarray,
                   T: np.ndarray) -> tuple[np.ndarray, dict]:
        """``[maps] points = "auto"`` (where ``keep_points``): a pair with a point cloud
        keeps the generator's map ``T_raw`` unless its refinement ``T`` (after the vote)
        moved it by more than ``[maps] points_moved`` (the mean distance on B between the
        two maps' points, x100 of sqrt(area) of B's generated mesh). ZoomOut in a cloud's
        basis moves a right map by a little toward its own fixed point, which lies off the
        truth (small moves are its bias), and a wrong one by much (large moves are
        corrections): docs/benchmarks.md, "Clouds: the generator's map unless the
        refinement moved it far". src, dst: as from ``generated``; T_raw, T: (n_A,) B's
        vertices. -> (the map kept, {"points_moved", "generator_kept"}; {} where the rule
        does not apply)."""
        if not self._points_rule("auto", src, dst):
            return T, {}
        from gencorres.geometry.mesh import surface_area

        VB = dst[0]
        moved = float(100.0 * np.linalg.norm(VB[T] - VB[T_raw], axis=1).mean()
                      / np.sqrt(surface_area(dst[1], dst[2])))
        keep = moved <= self.points_moved
        return (T_raw if keep else T), {"points_moved": round(moved, 4), "generator_kept": keep}

    def basis(self, key, V, F, k: int | None = None, solve: int = 0):
        """(spectral.Basis) a shape's first ``k`` Laplacian eigenpairs (default k_final),
        from one eigensolve per key of max(k, ``solve``) pairs: a shape that may be
        polished (``may_polish``) is solved at polish_k once and cut to k_final for the
        refinement."""
        from gencorres.registration import spectral

        k = k or self.k_max
        want = max(k, solve)
        if key not in self.bases or self.bases[key][1] < want:
            self.bases[key] = (spectral.basis(V, F, k=want), want)
        b = self.bases[key][0]
        return b if b.Phi.shape[1] <= k else spectral.Basis(b.evals[:k], b.Phi[:, :k], b.M)

    def may_polish(self, key, shape: tuple) -> bool:
        """Whether a shape's maps may be polished after the vote ([maps] polish: true, a
        mesh; "auto", a mesh with no rim, found once per key). shape: as from
        ``generated``."""
        if self.polish is False or is_cloud(shape):
            return False
        return self.polish is True or not self.once("rim", key, lambda: has_rim(shape))

    def polishes(self, key_A, src: tuple, key_B, dst: tuple) -> bool:
        """Whether the voted map from A to B is polished (``may_polish`` both)."""
        return self.may_polish(key_A, src) and self.may_polish(key_B, dst)

    def __call__(self, key_A, src: tuple, key_B, dst: tuple, T0: np.ndarray,
                 doubt: bool = False, again: bool = False, polish: bool = False):
        """-> (the map to keep (n_A,), a dict saying what was done). ``doubt``: a shape of
        the pair failed its fit (a map from scratch is tried whatever the distortion).
        ``again``: T0 is a consensus map, refined once more from it (ZoomOut from
        ``[maps] again_from`` eigenfunctions to k_final, then smoothed; no candidates, no
        check: ``PairMaps.vote``). ``polish``: T0 is a voted map, given one ZoomOut step
        at ``[maps] polish_k`` eigenfunctions (not smoothed: ``PairMaps.vote``). Vertices
        of A outside its Laplacian basis (loose vertices, islands, a cloud's strays:
        ``spectral.basis``) keep T0."""
        from gencorres.registration import spectral

        if not self.on:
            return T0, {"kept": False, "why": "refine = none"}
        if self.keeps(src, dst):
            return T0, {"kept": False, "why": POINTS_KEPT, "generator_kept": True}
        a_in, b_out = self.generated_view(key_A, src), self.generated_view(key_B, dst)
        if a_in is not None or b_out is not None:
            # on the generated meshes instead (template topology, the scan's shape), T0
            # carried there through nearest vertices, and the result carried back
            if a_in is not None:
                src, key_A, T0 = (src[1], src[1], src[2], src[2]), ("generated", key_A), \
                    T0[a_in[1]]
            if b_out is not None:
                dst, key_B, T0 = (dst[1], dst[1], dst[2], dst[2]), ("generated", key_B), \
                    b_out[0][T0]
            T, info = self(key_A, src, key_B, dst, T0, doubt, again, polish)
            if a_in is not None:
                T = T[a_in[0]]
            if b_out is not None:
                T = b_out[1][T]
            info["domain"] = "+".join(k for k, v in (("A", a_in), ("B", b_out)) if v)
            return T, info
        VA, FA, VB, FB = src[0], src[3], dst[0], dst[3]
        if max(len(VA), len(VB)) > self.max_vertices:
            a_sub, b_sub = self.subsampled_view(key_A, src), self.subsampled_view(key_B, dst)
            if a_sub is None and b_sub is None:
                return T0, {"kept": False, "why": f"more than {self.max_vertices} vertices"}
            # refined between the subsamples (T0 carried there through nearest vertices),
            # then each vertex of A sent where its nearest subsample vertices go (their
            # images averaged by inverse distance, the nearest vertex of B to that): finer
            # than the subsample's spacing on both sides
            full_B, full_key_B, full_T0 = dst[0], key_B, T0
            off = self.outside_basis(key_A, src[0], src[3])  # (n_A,) of the full shape
            if a_sub is not None:
                src, key_A, T0 = a_sub[0], ("subsample", key_A), T0[a_sub[2]]
            if b_sub is not None:
                dst, key_B, T0 = b_sub[0], ("subsample", key_B), b_sub[1][T0]
            T, info = self(key_A, src, key_B, dst, T0, doubt, again, polish)
            if a_sub is not None:
                nb, w = a_sub[3]  # (n_A, 3) subsample vertices of each vertex, weights
                P = np.einsum("nk,nkd->nd", w, dst[0][T[nb]])  # (n_A, 3) on B
                T = self.nearest_on(full_key_B, full_B)(P)[0]
            else:
                T = b_sub[2][T]
            if off.any():  # as below, on the full shape (the subsample has few of them),
                # and with T0's own vertices of B (not carried through B's subsample)
                T = np.where(off, full_T0, T)
                info["outside_basis"] = round(float(off.mean()), 5)
            info["subsample"] = "+".join(k for k, v in (("A", a_sub), ("B", b_sub)) if v)
            return T, info
        k = self.polish_k if polish else None
        try:
            A, B = (self.basis(key, V, F, k, self.polish_k if self.may_polish(key, shape) else 0)
                    for key, V, F, shape in ((key_A, VA, FA, src), (key_B, VB, FB, dst)))
        except spectral.SpectralError as exc:
            log.warning("%s -> %s: no refinement (%s)", key_A, key_B, exc)
            return T0, {"kept": False, "why": str(exc)}
        if polish:
            T, info = spectral.zoomout(A, B, T0, [self.polish_k]), {"polished": True}
        elif again:
            T, info = spectral.zoomout(A, B, T0, self.again_ks), {"again": True}
        else:
            T, info = self._zoomout(key_A, src, key_B, dst, T0, A, B, doubt)
        if self.smooth_w > 0 and not polish:
            # last: the map smoothed in space (registration/spectral.zoomout_smooth), B's
            # coordinates scaled by its area (a point cloud's: its generated mesh's)
            from gencorres.geometry.mesh import surface_area

            area = (surface_area(VB, FB) if FB is not None and len(FB)
                    else surface_area(dst[1], dst[2]))
            S = spectral.zoomout_smooth(A, B, VB / np.sqrt(area), T, self.smooth_w,
                                        self.k_max, self.smooth_steps)
            info["smoothed"] = float((S != T).mean())
            T = S
        off = A.M <= 0  # (n_A,) outside the basis: loose vertices, islands, a cloud's strays
        if off.any():
            # they only copied the rows of their nearest vertex of the basis's piece, so the
            # refined map sends a vertex inside a hole where the hole's rim goes; T0 (the
            # generator's, through A's generated mesh, which spans the hole) places it
            T = np.where(off, T0, T)
            info["outside_basis"] = round(float(off.mean()), 5)
        return T, info

    def _zoomout(self, key_A, src: tuple, key_B, dst: tuple, T0: np.ndarray, A, B,
                 doubt: bool):
        """``__call__``'s refinement in the bases A, B (spectral.Basis) of the two shapes:
        ZoomOut from each start, the choice, the map from scratch where in doubt."""
        from gencorres.registration import spectral

        VA, FA, VB, FB = src[0], src[3], dst[0], dst[3]
        if not self.check:
            return spectral.zoomout(A, B, T0, self.schedules[0]), {"kept": True,
                                                                   "why": "no check"}
        if FA is None or FB is None:
            # point clouds: the starts in their order, a later one only where the earlier
            # is out (mirrored or broken). The kNN graph's geodesics rank two refined maps
            # no better than chance (scores 1-3 % apart), and from 5 eigenfunctions the
            # map was the better in 18 of 24 pairs (5.76 against 8.25; docs/benchmarks.md,
            # "Point clouds: ZoomOut's starts in order")
            for j, ks in enumerate(self.schedules):
                candidates = [spectral.zoomout(A, B, T0, ks)]
                i, info = choose_on_points(src, dst, T0, candidates)
                if i >= 0:
                    info["candidate"] = j  # which start (refine.csv)
                    break
        else:
            candidates = [spectral.zoomout(A, B, T0, ks) for ks in self.schedules]
            i, info = spectral.choose(VA, FA, VB, FB, T0, candidates)
        T = candidates[i] if i >= 0 else T0
        info["scratch"] = False
        if (FA is None or FB is None) and not self.scratch_points:
            return T, info
        if self.scratch == "always" or (self.scratch == "doubt" and (
                doubt or info["distortion_after"] > self.scratch_doubt)):
            # between meshes, or the Poisson meshes of point clouds (a map from scratch
            # needs faces): a_in (n_A,) the mesh vertex of each vertex of A, a_out the
            # vertex of A of each mesh vertex; the same for B
            both = FA is not None and FB is not None
            try:
                (MA, GA, a_in, a_out), (MB, GB, b_in, b_out) = (
                    self.mesh_of(key_A, src), self.mesh_of(key_B, dst))
                T_new = spectral.from_scratch(
                    MA, GA, A if FA is not None else self.basis((key_A, "mesh"), MA, GA),
                    MB, GB, B if FB is not None else self.basis((key_B, "mesh"), MB, GB),
                    self.scratch_ks)
            except spectral.SpectralError as exc:
                log.warning("%s -> %s: no map from scratch (%s)", key_A, key_B, exc)
                return T, info
            keep, why = spectral.prefer(MA, GA, MB, GB, b_in[T[a_out]], T_new,
                                        self.scratch_ratio,
                                        distortion_T=info["distortion_after"] if both else None)
            info.update(scratch=keep, scratch_distortion=why["distortion"],
                        scratch_orientation=why["orientation"])
            if keep:
                info.update(kept=True, distortion_after=why["distortion"])
                T = b_out[T_new[a_in]]
        return T, info

    def generated_view(self, key, shape: tuple):
        """Whether the refinement sees this shape through its generated mesh ([maps]
        domain): "generated" always, "auto" where the shape's own surface has another
        topology than the template's (a point cloud; a scan with merged limbs or holes,
        whose Laplacian basis the broken surface bends), "input" never. A generated mesh
        is already in template topology, so it is never viewed again. shape: as from
        ``generated``. -> None, or (in (n,) the generated vertex nearest each input vertex,
        out (n_t,) the input vertex nearest each generated vertex), computed once."""
        from gencorres.geometry.mesh import handles_and_holes

        V, Y, F, FV = shape
        if self.domain == "input" or (isinstance(key, tuple)
                                      and key[0] in ("generated", "subsample")):
            return None  # a view is not viewed again
        if key not in self.views:
            use = (self.domain == "generated" or FV is None
                   or handles_and_holes(V, FV) != handles_and_holes(Y, F))
            self.views[key] = (Nearest(Y)(V)[0], Nearest(V)(Y)[0]) if use else None
        return self.views[key]

    def subsampled_view(self, key, shape: tuple):
        """A shape with more than ``max_vertices`` vertices as ZoomOut sees it (its dense
        nearest-neighbour step costs n_A x n_B x k_final): a mesh decimated to about
        ``[maps] subsample`` vertices (fast-simplification), a point cloud's farthest
        points; None where it is small enough or ``subsample`` is 0 (the generator's map is
        kept). shape: as from ``generated``. -> None, or ((V_s, Y, F, F_s: the view as
        ``generated`` gives a shape), in (n,) the view's vertex nearest each vertex, out
        (n_s,) the vertex nearest each of the view's, (the 3 view vertices nearest each
        vertex (n, 3), their inverse-distance weights (n, 3))), computed once."""
        V, Y, F, FV = shape
        if len(V) <= self.max_vertices or self.subsample <= 0:
            return None
        if ("subsample", key) not in self.views:
            if FV is None:
                from gencorres.geometry.mesh import farthest_points

                Vs, Fs = V[farthest_points(V, self.subsample)], None
            else:
                from gencorres.models.meshing import simplify

                Vs, Fs = simplify(V, FV, 2 * self.subsample)
                used = np.unique(Fs)  # decimation can leave unreferenced points
                remap = np.full(len(Vs), -1, dtype=np.int64)
                remap[used] = np.arange(len(used))
                Vs, Fs = Vs[used], remap[Fs]
            near = Nearest(Vs)
            nb, d = near.knn(V, 3)  # (n, 3) each vertex's nearest subsample vertices
            w = 1.0 / np.maximum(d, 1e-12 * (1.0 + float(np.abs(V).max())))
            w = np.where(d[:, :1] <= 0, (np.arange(3) == 0).astype(float), w)  # on one
            w /= w.sum(1, keepdims=True)
            self.views[("subsample", key)] = ((Vs, Y, F, Fs), near(V)[0], Nearest(V)(Vs)[0],
                                              (nb, w))
        return self.views[("subsample", key)]

    def outside_basis(self, key, V: np.ndarray, F: np.ndarray | None) -> np.ndarray:
        """(n,) bool: the vertices of a shape outside the piece its Laplacian basis is
        solved on (``spectral.core``: loose vertices, islands, a cloud's strays), computed
        once per key."""
        def off():
            from gencorres.registration import spectral

            out = np.ones(len(V), dtype=bool)
            out[spectral.core(V, F)[1]] = False
            return out

        return self.once("outside", key, off)

    def nearest_on(self, key, V: np.ndarray) -> Nearest:
        """A nearest-vertex index of V, built once per key."""
        return self.once("nearest", key, lambda: Nearest(V))

    def mesh_of(self, key, shape: tuple):
        """A shape as a mesh for the map from scratch: itself, or for a point cloud a
        Poisson mesh of its points (``stage2.points_template``, oriented by its generated
        mesh), computed once. shape: as from ``generated``. -> (V (v, 3), F, in (n,) the
        mesh vertex of each point, out (v,) the point of each mesh vertex)."""
        V, Y, F, FV = shape
        if FV is not None:
            idx = np.arange(len(V))
            return V, FV, idx, idx
        if (key, "poisson") not in self.bases:
            from gencorres.models.meshing import simplify
            from gencorres.stage2 import points_template

            M, G = points_template(V, None, Y, F)
            if len(G) > 2 * len(V):
                M, G = simplify(M, G, 2 * len(V))
            self.bases[(key, "poisson")] = (M, G, Nearest(M)(V)[0], Nearest(V)(M)[0])
        return self.bases[(key, "poisson")]


def choose_on_points(src: tuple, dst: tuple, T0: np.ndarray, candidates: list):
    """``spectral.choose`` where A or B is a point cloud, through the meshes the run
    generated for them (template topology, consistently oriented, no flipped normals): a
    point cloud A is seen at its generated mesh's vertices (each maps as its nearest input
    point does), a point cloud B keeps its points, with the geodesics of its kNN graph
    scaled by its generated mesh's area and the normals of that mesh at its points. So a
    candidate that mirrors the body is caught on point clouds as on meshes.
    src, dst: as from ``generated``. -> choose's (index, info)."""
    from gencorres.geometry.mesh import surface_area, vertex_normals
    from gencorres.registration import spectral

    VA, YA, F, FA = src
    VB, YB, _, FB = dst
    if FA is None:  # A seen through its generated mesh
        at, _ = Nearest(VA)(YA)  # (n_t,) the input point of each generated vertex
        VA, FA, T0, candidates = YA, F, T0[at], [T[at] for T in candidates]
    normals_B = area_B = None
    if FB is None:
        j, _ = Nearest(YB)(VB)  # (n_B,) the generated vertex of each input point
        normals_B, area_B = vertex_normals(YB, F)[j], surface_area(YB, F)
    return spectral.choose(VA, FA, VB, FB, T0, candidates, normals_B=normals_B,
                           area_B=area_B)


def no_counterpart(src: tuple, dst: tuple, located: Located | None = None,
                   share: float = 0.04) -> np.ndarray:
    """Which vertices of A have no counterpart on B (a scan missing a hand, a foot, a
    patch): those whose point on B's generated mesh (which the shape space completes)
    lies farther than ``share`` x sqrt(area) of that mesh from B's own surface.
    src, dst: as from ``generated``. -> (n_A,) bool."""
    from gencorres.geometry.mesh import closest_points, surface_area

    VA, YA, F = src[:3]
    VB, YB, _, FB = dst
    Q = (located or Located(VA, YA, F)).on(YB)  # (n_A, 3)
    if FB is not None and len(FB):
        d = np.linalg.norm(closest_points(VB, FB, Q)["points"] - Q, axis=1)
    else:
        d = Nearest(VB)(Q)[1]
    return d > share * np.sqrt(surface_area(YB, F))


def map_between(src: tuple, dst: tuple, located: Located | None = None,
                nearest_B=None) -> np.ndarray:
    """For each vertex of shape A, the index of its vertex on shape B (0-based), through
    the generated meshes (not refined).

    src, dst: (input vertices, generated vertices, faces, input faces) as from
    ``generated``; ``located`` (A's vertices on its generated mesh) and ``nearest_B`` (a
    Nearest over B's vertices) may be passed in when they are reused across pairs."""

    VA, YA, F = src[:3]
    VB, YB = dst[:2]
    loc = located or Located(VA, YA, F)
    idx, _ = (nearest_B or Nearest(VB))(loc.on(YB))
    return idx


def fit_maps(run: Run, pairs: list, meshes: Path, cfg_maps: dict) -> dict:
    """The maps between run shapes that meshes in template topology give (``PairMaps``
    through ``meshes``/NAME.ply with the refinement off: the generator's step, never onto
    a loose vertex): `eval` scores stage II's own fits (RUN/stage2/shapes) so beside the
    generator's maps, where the mesh generator learnt from the fits made again from the
    maps ([stage2] from_maps). -> {(Y, X): (n_Y,)}."""
    made = PairMaps(run, Refiner({**cfg_maps, "refine": "none"}), meshes=meshes)
    made.refine(pairs)
    return made.raw


REFINE_FIELDS = ("source", "target", "kept", "candidate", "distortion_before",
                 "distortion_after", "moved", "orientation_before", "orientation_after",
                 "scratch", "scratch_distortion", "scratch_orientation",
                 "via", "changed", "consistency_before", "consistency_after",
                 "generator_voted", "smoothed", "again", "polished", "no_counterpart",
                 "disagreement_source", "disagreement_target", "disagree", "points_moved",
                 "generator_kept", "outside_basis", "why")


def refine_csv(done: list[dict]) -> str:
    """What the refiner did per pair (``pair_maps``'s infos) as CSV, REFINE_FIELDS."""
    rows = [",".join(REFINE_FIELDS)]
    for d in done:
        rows.append(",".join(str(round(v, 5) if isinstance(v, float) else v)
                             for v in (d.get(k, "") for k in REFINE_FIELDS)))
    return "\n".join(rows) + "\n"


def _plain(o):
    """A numpy scalar as the Python value it holds (JSON)."""
    return o.item() if hasattr(o, "item") else str(o)


REFINED = "refined.npz"  # RUN/check/REFINED: the check's refined maps (``PairMaps.save``)


# [maps] keys that only say how refined maps are voted on, marked, checked or matched, not
# how one pair is refined: a saved refinement (``refined_key``) holds whatever they are
VOTE_ONLY = frozenset({"sync", "sync_votes", "sync_rounds", "sync_generator", "sync_again",
                       "again_from", "again_passes", "disagree", "check_hubs", "check_links",
                       "match_paths", "partial", "partial_share", "points", "points_moved",
                       "polish", "polish_k"})


def refined_key(run: Run, cfg_maps: dict) -> str:
    """What a pair's refined map depends on, hashed: the published outputs
    (``Run.outputs_digest``), the inputs' record (files and frames), the [maps] section
    but its ``VOTE_ONLY`` keys, and the failed fits (a map from scratch is tried for their
    pairs)."""
    import hashlib

    h = hashlib.sha256()
    inputs = run.path / "inputs.json"
    cfg_maps = {k: v for k, v in cfg_maps.items() if k not in VOTE_ONLY}
    for part in (run.outputs_digest() or "", inputs.read_text() if inputs.is_file() else "",
                 json.dumps(cfg_maps, sort_keys=True, default=str),
                 ",".join(sorted(run.failed()))):
        h.update(part.encode())
        h.update(b"\0")
    return h.hexdigest()


class PairMaps:
    """Maps between run shapes, refined pair by pair and voted on (``pair_maps``), with what
    they share made once: each shape's generated mesh, each source located once, each
    target's KNN index (and the refiner's Laplacian bases). ``stoppable``: a stop asked
    for (Ctrl-C under ``training.StopOnSignal``) raises ``Interrupted`` after the pair at
    hand (nothing is kept: the maps are made again from the start)."""

    def __init__(self, run: Run, refiner: Refiner, stoppable: bool = False,
                 meshes: Path | None = None, failed=None):
        self.run, self.refiner, self.stoppable = run, refiner, stoppable
        self.meshes = meshes  # ``generated``'s: None for the run's outputs
        self.failed = set(run.failed() if failed is None else failed)
        self.cache, self.where, self.near, self.snap = {}, {}, {}, {}
        self.maps, self.infos, self.raw = {}, {}, {}  # refined (no vote), per (Y, X)
        self.known: dict = {}  # (Y, X) -> (refined map, info) read by ``reuse``
        self.reused = 0  # pairs taken from ``known`` instead of refined

    def reuse(self, path: Path) -> int:
        """Take the refined maps that ``save`` wrote to ``path`` for the same outputs and
        [maps] section (``refined_key``) instead of refining those pairs again: the check
        after a fit refines a few maps per shape, and `eval` asks for the same ones first
        (each pair's refinement is deterministic: the bases start from a seeded vector).
        A file made for other outputs or settings, or unreadable, is left alone.
        -> how many pairs it holds for this run."""
        if not self.refiner.on or not path.is_file():
            return 0
        try:
            with np.load(path) as z:
                if str(z["key"]) != refined_key(self.run, self.refiner.cfg):
                    return 0
                pairs, infos = json.loads(str(z["pairs"])), json.loads(str(z["infos"]))
                self.known = {(Y, X): (z[f"m{i}"].astype(np.int64), info)
                              for i, ((Y, X), info) in enumerate(zip(pairs, infos, strict=True))}
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
            log.warning("%s: not read (%s); the maps are refined again", path, exc)
            self.known = {}
        return len(self.known)

    def save(self, path: Path):
        """The refined maps made so far (before any vote) to ``path`` (npz, replaced at
        once), for ``reuse``."""
        pairs = list(self.maps)
        arrays = {f"m{i}": self.maps[p].astype(np.int32) for i, p in enumerate(pairs)}
        infos = [{k: v for k, v in self.infos[p].items() if k not in ("source", "target")}
                 for p in pairs]
        write_npz(path, compressed=True,
                  key=np.array(refined_key(self.run, self.refiner.cfg)),
                  pairs=np.array(json.dumps(pairs)),
                  infos=np.array(json.dumps(infos, default=_plain)), **arrays)

    def refine(self, pairs: list):
        """The generator's map of each (Y, X) of ``pairs`` not made yet, and its refinement."""
        from gencorres.geometry.mesh import surface_vertex
        from gencorres.training import Interrupted, stop_requested

        todo = [p for p in dict.fromkeys(pairs) if p not in self.maps]
        cache, where, near, snap = self.cache, self.where, self.near, self.snap
        with progress.bar(len(todo), "maps", unit="pair") as bar:
            for k, (Y, X) in enumerate(todo):
                for n in (Y, X):
                    if n not in cache:
                        cache[n] = generated(self.run, n, self.meshes)
                if Y not in where:
                    where[Y] = Located(*cache[Y][:3])
                if X not in near:
                    near[X] = Nearest(cache[X][0])
                    # a map never points at a loose vertex of X (no surface there)
                    snap[X] = surface_vertex(cache[X][0], cache[X][3])
                self.raw[(Y, X)] = snap[X][map_between(cache[Y], cache[X], where[Y], near[X])]
                if (Y, X) in self.known and not self.refiner.keeps(cache[Y], cache[X]):
                    # refined before, for the same outputs (``reuse``)
                    self.maps[(Y, X)], info = self.known.pop((Y, X))
                    self.reused += 1
                else:
                    T, info = self.refiner(Y, cache[Y], X, cache[X], self.raw[(Y, X)],
                                           doubt=Y in self.failed or X in self.failed)
                    self.maps[(Y, X)] = snap[X][T]
                self.infos[(Y, X)] = {"source": Y, "target": X, **info}
                bar.update(1)
                if self.stoppable and stop_requested():
                    raise Interrupted(f"stopped after {k + 1} of {len(todo)} maps (none "
                                      "kept); the same command makes them again")

    def surface(self) -> dict:
        """{name: (k,) its vertices on the surface} for every shape seen whose map may
        point elsewhere (a scan's loose vertices, a cloud's strays: ``surface_vertex``);
        shapes with none are left out (every vertex allowed)."""
        from gencorres.geometry.mesh import surface_vertex

        on = {}
        for n, c in self.cache.items():
            if n not in self.snap:
                self.snap[n] = surface_vertex(c[0], c[3])
            keep = np.flatnonzero(self.snap[n] == np.arange(len(self.snap[n])))
            if len(keep) < len(self.snap[n]):
                on[n] = keep
        return on

    def vote(self, again: bool = True, again_only=None, kept=None) -> tuple[dict, dict]:
        """Every map made so far replaced by the consensus of the paths through the other
        shapes (registration/synchronize.consensus): no path through a failed fit, nor
        through a shape whose maps disagree with the collection ([maps] disagree; named in
        each of its pairs' infos, with both shapes' medians). Then, where ``again`` and
        ``[maps] sync_again`` say (the pairs with a point cloud, by default), those pairs
        refined once more from their consensus maps (``Refiner``'s ``again``) and the
        consensus made again over them and the others' refined maps, the same shapes
        avoided (the naming and the disagreements stay the first vote's); that ``[maps]
        again_passes`` times, each pass from the last one's consensus. Last, where
        ``again`` too, each voted map between two meshes ``Refiner.polishes`` polished (one
        ZoomOut step at ``[maps] polish_k``). The refined maps are kept as they were (a
        later ``refine`` and ``vote`` votes again over all of them). ``again_only``: a set
        of pairs, the only ones made again (default: as ``sync_again`` says); ``kept``: a
        set of pairs, the only ones the caller keeps and so the only ones polished (default
        all); ``again`` false (the check's naming): the vote alone. Returns ({(Y, X): map},
        {(Y, X): info with what the vote did})."""
        from gencorres.registration.synchronize import consensus, more_rounds

        # the returned map's distortion (best = 0, T0, where no candidate was kept), for
        # votes weighted by it ([maps] sync_votes = "distortion"; "auto": not a map with a
        # point cloud, whose distortion on its kNN graph ranks maps little better than
        # chance, nor with a closed scan whose merged limbs give its geodesics short cuts:
        # a pair with such a leg votes equally, ``Refiner.votes_equally``); "equal": none
        def cloud(n):
            return is_cloud(self.cache[n])

        def equal(n):
            return self.refiner.votes_equally(n, self.cache[n])

        votes = self.refiner.sync_votes
        cost = None if votes == "equal" else {
            p: i["distortion_after"] for p, i in self.infos.items() if "distortion_after" in i
            and not (equal(p[0]) or equal(p[1]))}
        V = {n: c[0] for n, c in self.cache.items()}
        on = self.surface()  # the vertices a voted map may point at
        # [maps] sync_generator: where the refinement moved the generator's map, that map
        # votes beside it (weighted by its own distortion where the pair's votes are): on a
        # scan with holes ZoomOut in the bent Laplacian basis errs where the generator does
        # not, and the median of both with the paths beats either
        also = {p: (self.raw[p], float(self.infos[p].get("distortion_before", np.nan))
                    if cost and p in cost else np.nan)
                for p in self.maps if p in self.raw
                and self.refiner.generator_votes(p[0], self.cache[p[0]], p[1], self.cache[p[1]])
                and not np.array_equal(self.maps[p], self.raw[p])}
        fixed, median, doubted = consensus(self.maps, V, cost, avoid=self.failed,
                                           disagree=self.refiner.disagree,
                                           rounds=self.refiner.sync_rounds, on=on, also=also)
        mode = self.refiner.sync_again if again else "off"
        redo = [] if mode == "off" else [  # the pairs with a point cloud (no faces), or all
            p for p in fixed if (mode == "all" or cloud(p[0]) or cloud(p[1]))
            and not self.refiner.keeps(self.cache[p[0]], self.cache[p[1]])
            and (again_only is None or p in again_only)]
        if redo:
            Z = dict(self.maps)  # the next vote's direct maps: the others' as refined
            passes, todo = self.refiner.again_passes, self.refiner.again_passes * len(redo)
            with progress.bar(todo, "maps again", unit="pair") as bar:
                for n_pass in range(passes):
                    Z.update(self._once_more(redo, fixed, bar, n_pass * len(redo), todo,
                                             "made again", again=True))
                    fixed = more_rounds(fixed, self.maps, Z, V, cost,
                                        self.failed | set(doubted), self.refiner.sync_rounds,
                                        on, also)
            for p in redo:
                fixed[p]["again"] = True
        # last, each voted map between two closed meshes polished: one ZoomOut step at
        # polish_k (250) eigenfunctions from it. The consensus lands between the paths'
        # ZoomOut fixed points at k_final; a step in a larger basis moves it toward the
        # truth where the surfaces are whole (x100 all pairs: clean meshes 1.90 -> 1.85,
        # merged-limb scans 2.50 -> 2.45), and away where a rim bends the basis (holed
        # scans 4.34 -> 5.26: "auto" leaves them; docs/benchmarks.md, "The voted maps
        # polished")
        polish = [] if not again else [p for p in fixed if (kept is None or p in kept)
                                       and self.refiner.polishes(p[0], self.cache[p[0]],
                                                                 p[1], self.cache[p[1]])]
        if polish:
            with progress.bar(len(polish), "maps polished", unit="pair") as bar:
                done = self._once_more(polish, fixed, bar, 0, len(polish), "polished",
                                       polish=True)
            for p, T in done.items():
                fixed[p] = {**fixed[p], "T": T, "polished": True}
        maps, infos = {}, {}
        for p, r in fixed.items():
            maps[p] = r["T"]
            infos[p] = {**self.infos[p], **{k: r[k] for k in (
                "via", "changed", "consistency_before", "consistency_after")},
                "again": bool(r.get("again", False)),
                "polished": bool(r.get("polished", False)),
                "generator_voted": bool(r.get("also", False)),
                # each shape's median over every pair mapped (one number, whatever the group)
                "disagreement_source": median.get(p[0], float("nan")),
                "disagreement_target": median.get(p[1], float("nan")),
                "disagree": ";".join(n for n in p if n in doubted)}
        return maps, infos


    def _once_more(self, pairs: list, fixed: dict, bar, before: int, todo: int, what: str,
                   **mode) -> dict:
        """{(Y, X): the voted map fixed[(Y, X)]["T"] refined once more (``Refiner`` with
        ``mode``: again=True or polish=True), pointing at X's surface} for ``pairs``, each
        counted on ``bar``; with ``stoppable``, a stop asked for raises ``Interrupted``
        after the pair at hand (``before`` of ``todo`` done earlier, none kept)."""
        from gencorres.training import Interrupted, stop_requested

        out = {}
        for k, (Y, X) in enumerate(pairs):
            T, _ = self.refiner(Y, self.cache[Y], X, self.cache[X], fixed[(Y, X)]["T"], **mode)
            out[(Y, X)] = self.snap[X][T]
            bar.update(1)
            if self.stoppable and stop_requested():
                raise Interrupted(f"stopped after {before + k + 1} of {todo} maps {what} "
                                  "(none kept); the same command makes them again")
        return out


POINTS_KEPT = "a point cloud: the generator's map ([maps] points)"


def pair_maps(run: Run, pairs: list, refiner: Refiner, legs=None,
              shapes: dict | None = None) -> tuple[dict, dict, dict]:
    """Maps between run shapes for (Y, X) pairs (``PairMaps``): refined pair by pair, then
    (``[maps] sync``) each replaced by the consensus of the paths through the other shapes
    (registration/synchronize.py); a pair with a point cloud the generator's own map as
    ``[maps] points`` says (``Refiner.keeps``, ``Refiner.for_points``); last, -1 where B
    lacks A's part ([maps] partial). ``legs``: a function of the check's refined pairs
    (``PairMaps.known``, [(Y, X)]) giving more pairs that are refined and voted on beside
    ``pairs`` only as the legs of their paths (``match_legs``), not returned. ``shapes``:
    {key: (shape as from ``generated``, whether its fit failed)} for shapes at hand, named
    in ``pairs`` by key: ``match``'s new files, and the run shapes it has read already
    (not read again; a run shape's failed fit is the run's, whatever the flag says).

    Returns ({(Y, X): map (n_Y,)}, {(Y, X): dict of what was done}, {(Y, X): the
    generator's own map (n_Y,), before any refinement})."""
    pairs = list(dict.fromkeys(pairs))
    refiner.keep_points = True
    made = PairMaps(run, refiner)
    for key, (shape, bad) in (shapes or {}).items():
        made.cache[key] = shape
        if bad:
            made.failed.add(key)
    made.reuse(run.path / "check" / REFINED)
    checked = set(made.known)  # the check's pairs (``refine`` takes them out of known)
    extra = [] if legs is None or not refiner.sync else [
        p for p in dict.fromkeys(legs(list(made.known))) if p not in pairs]
    made.refine(pairs + extra)
    if made.reused:
        log.info("%d of the %d pairs' refinements taken from the check (%s)", made.reused,
                 len(pairs) + len(extra), run.path / "check" / REFINED)
    # with legs, only the pairs asked for and their new legs are made again from the
    # consensus ([maps] sync_again), not the check's pairs (minutes on clouds per `match`)
    only = None if not extra else set(pairs) | {p for p in extra if p not in checked}
    maps, infos = made.vote(again_only=only, kept=set(pairs)) if refiner.sync else (
        dict(made.maps), made.infos)
    maps, infos = {p: maps[p] for p in pairs}, {p: infos[p] for p in pairs}
    raw, cache = {p: made.raw[p] for p in pairs}, made.cache
    for p in pairs:  # a pair with a point cloud: the generator's map, as [maps] points says
        if refiner.keeps(cache[p[0]], cache[p[1]]):  # its info says so (``Refiner``)
            maps[p] = raw[p]
        else:
            maps[p], said = refiner.for_points(cache[p[0]], cache[p[1]], raw[p], maps[p])
            infos[p].update(said)
    partial = {X: refiner.partial_for(cache[X]) for X in {X for _, X in pairs}}
    if any(partial.values()):  # last: -1 where B lacks the part (the maps above need all rows)
        for (Y, X) in (p for p in pairs if partial[p[1]]):
            gone = no_counterpart(cache[Y], cache[X], made.where[Y], refiner.partial_share)
            maps[(Y, X)] = np.where(gone, -1, maps[(Y, X)])
            raw[(Y, X)] = np.where(gone, -1, raw[(Y, X)])
            infos[(Y, X)]["no_counterpart"] = float(gone.mean())
    return maps, infos, raw


def code_distances(run: Run, names: list) -> np.ndarray:
    """(S, S) the distances between the stage I codes of ``names``."""
    from gencorres.stage1 import latents

    every, mu = latents(run)
    mu = mu[[every.index(n) for n in names]]  # (S, d) the inputs' codes
    return np.linalg.norm(mu[:, None] - mu[None], axis=2)


def hub_pairs_of(run: Run, names: list, failed, hubs: int, links: int) -> tuple[list, np.ndarray]:
    """The check's pairs of ``names`` (``synchronize.hub_pairs`` over their stage I codes,
    no hub among ``failed``): ([(Y, X)], D (S, S) the codes' distances)."""
    from gencorres.registration.synchronize import hub_pairs

    D = code_distances(run, names)
    bad = [names.index(n) for n in failed]
    return [(names[i], names[j]) for i, j in hub_pairs(D, hubs, links, bad)], D


def match_legs(run: Run, A: str, B: str, paths: int):
    """For ``pair_maps``'s ``legs``: what ``match A B`` votes over besides the pair itself,
    as `eval`'s maps are voted on: the check's refined pairs (read back, no work) and the
    legs A - C, C - B to the ``paths`` shapes C of the run nearest both in stage I's codes
    (nearest the one of the run where the other is a new file; no failed fit, no shape the
    check named), each in the direction the check has it, else refined now (at most 2 x
    ``paths`` pairs). On hard12's holed scans, all 66 pairs so matched one by one, x100:
    4.44 with 4 paths, 4.49 with the check's pairs alone, against 4.39 for `eval`'s vote
    over every pair and 7.53 for the pair alone (docs/benchmarks.md, "`match` votes too").
    -> a function of the check's pairs."""
    names = run.names()
    bad = set(run.failed()) | set(run.disagreeing())
    D = code_distances(run, names)
    ours = [names.index(n) for n in (A, B) if n in names]
    near = sorted((k for k, n in enumerate(names) if n not in bad and n not in (A, B)),
                  key=lambda k: (sum(D[i, k] for i in ours), names[k]))
    Cs = [names[k] for k in near[:max(int(paths), 0)]]

    def legs(known: list) -> list:
        have = set(known)
        return known + [(X, Y) if (X, Y) in have or (Y, X) not in have else (Y, X)
                        for C in Cs for X, Y in ((A, C), (C, B))]

    return legs


def check(run: Run, cfg_maps: dict) -> dict:
    """The outputs' maps checked against each other without ground truth: each shape mapped
    to a few others (``synchronize.hub_pairs`` over stage I's codes: ``[maps] check_hubs``
    shapes spread over the collection paired with each other, every other shape with its
    ``check_links`` nearest of them), refined and voted on as ``eval``'s maps are
    (``PairMaps``); the shapes whose maps disagree with the paths through the others
    (``[maps] disagree``) are named. A shape left with too few paths (its hubs named) is
    paired with more hubs and all is voted on again. On hard12's 5k clouds, 44 pairs
    instead of 66 named the three bodies that the all-pairs vote named, and no other
    (docs/benchmarks.md, "Maps that disagree with the collection").

    Returns the report: "pairs", "disagreement" {name: median}, "disagreeing" {name:
    median} of the named shapes, "failed" (stage II's failed fits: never named again, their
    medians only reported), "unchecked" (shapes with no pair voted on: too few maps, or
    every partner named or failed), "outputs_digest" (``Run.outputs_digest``: which
    outputs it checked), "seconds", "infos" (``PairMaps.vote``'s, per pair); "skipped" (why)
    where the configuration turns the check off."""
    from gencorres.registration.synchronize import spread

    refiner = Refiner(cfg_maps)
    hubs, links = int(cfg_maps.get("check_hubs", 8)), int(cfg_maps.get("check_links", 4))
    base = {"outputs_digest": run.outputs_digest(), "threshold": refiner.disagree,
            "hubs": hubs, "links": links}
    if not refiner.sync or refiner.disagree <= 0 or hubs <= 0:
        return {**base, "skipped": "[maps] refine = 'none', sync = false, disagree = 0 or "
                                   "check_hubs = 0"}
    names, failed = run.names(), run.failed()
    pairs, D = hub_pairs_of(run, names, failed, hubs, links)
    t = time.perf_counter()
    made = PairMaps(run, refiner, stoppable=True)
    made.refine(pairs)
    _, infos = made.vote(again=False)  # the naming is the first vote's: no maps made again
    median, named = verdicts(infos.values())
    # a shape whose partners were named or failed has too few paths left: it is paired
    # with its nearest hubs (then other shapes) that were neither, until `links` of them,
    # and all is voted on again (hubs are paired with each other: each new pair has paths)
    hub = {names[i] for i in spread(D, hubs, [names.index(n) for n in failed])}
    right = {n for n in names if n not in failed and n not in named}
    extra = []
    for n in sorted(set(names) - set(median) - set(failed)):
        i = names.index(n)
        have = {m for p in pairs for m in p if n in p}
        more = sorted((m for m in right - have - {n}),
                      key=lambda m: (m not in hub, D[i, names.index(m)], m))
        extra += [tuple(sorted((n, m))) for m in more[:max(links - len(have & right), 0)]]
    if extra:
        pairs = pairs + sorted(set(extra))
        made.refine(pairs)
        _, infos = made.vote(again=False)
        median, named = verdicts(infos.values())
    made.save(run.path / "check" / REFINED)  # `eval` takes these (``reuse``)
    return {**base, "pairs": len(pairs), "disagreement": median,
            "disagreeing": {n: median[n] for n in named}, "failed": sorted(failed),
            "unchecked": sorted(set(names) - set(median) - set(failed)),
            "seconds": round(time.perf_counter() - t, 1),
            "infos": [infos[p] for p in pairs]}


def verdicts(infos) -> tuple[dict, list]:
    """What the vote said of each shape, from ``PairMaps.vote``'s infos of some pairs (the
    check's, or a group of `eval`'s): ({name: median disagreement, rounded; sorted by
    name}, the named shapes, sorted)."""
    median = {}
    for d in infos:
        for k in ("source", "target"):
            m = d.get(f"disagreement_{k}")
            if m is not None and np.isfinite(m):
                median[d[k]] = round(float(m), 5)
    named = sorted({n for d in infos for n in str(d.get("disagree") or "").split(";") if n})
    return dict(sorted(median.items())), named


def write_maps(maps: dict, pairs: list, out: Path):
    """Map files out/Y__X.txt for ``pairs`` (each in ``maps``)."""
    for Y, X in pairs:
        write_map(out / f"{Y}__{X}.txt", maps[(Y, X)])


# ----------------------------------------------------------------------------- new shapes

def fit_new(run: Run, shape, device: str = "auto", label: str = "new shape"):
    """A shape that is not an input of the run, in template topology (input frame):
    encoded by the implicit generator, the template carried to it along the latent line
    (stage II, with its hypotheses), then, where stage III exists, the mesh generator's
    latent optimized to regress that fit and then by Chamfer to the shape.
    -> (generated vertices (n, 3), template faces (m, 3), what the stage II fit failed of
    the run's quality test, in words ([] when it passed))"""
    import torch

    from gencorres import config as config_mod
    from gencorres import prealign, stage2, stage3
    from gencorres.registration.guided import Quality
    from gencorres.stage1 import encode_points, load_model

    cfg = config_mod.for_run(run)
    norm = prealign.frame_for(run, shape, cfg)
    progress.message(f"{label}: encoding it, then carrying the template to it (stage II)")
    model, names, mu, c1, dev = load_model(run, device)
    with np.load(run.stage(2) / "template.npz") as t:
        V, F, z_t = t["V"], t["F"], t["z"]
    P, N = stage2.target_of(shape, norm)
    z = encode_points(model, P, c1["enc_points"], dev, F=shape.F)
    c2 = stage2.for_this_run(run, cfg["stage2"])
    res, missing, info = stage2.carry(model, dev, V, F, V, z_t, z, (P, N), c2, shape.F,
                                      unoriented=stage2.normals_estimated(shape))
    X = res.V
    failures = stage2.fit_failures(Quality.from_config(c2), res, mean_edge_length(V, F),
                                   info["geodesic"], info["rivals"], missing,
                                   points=shape.F is None)
    if stage3.stage_done(run) is None:
        return norm.to_input(X), F, failures
    from gencorres.models.mesh_generator import chamfer, generate_all

    gen, gnames, Z, F3, c3 = stage3.load_generator(run, device)
    steps = c3.get("match_steps", 200)
    # start from the input whose generated mesh is nearest the fit
    err = ((generate_all(gen, Z) - X[None]) ** 2).sum(-1).mean(-1)  # (S,)
    zc = Z[int(err.argmin())].clone()[None].requires_grad_(True)
    Xt = torch.as_tensor(X, dtype=torch.float32, device=dev)
    opt = torch.optim.Adam([zc], lr=1e-2)
    Pt = torch.as_tensor(P, dtype=torch.float32, device=dev)
    near = Nearest(P)
    with progress.bar(2 * steps, f"{label}: mesh generator latent", unit="step") as bar:
        for it in range(2 * steps):
            Y = gen(zc)[0]
            loss = ((Y - Xt) ** 2).sum(-1).mean() if it < steps else chamfer(Y, Pt, near)
            opt.zero_grad()
            loss.backward()
            opt.step()
            bar.update(1)
    return norm.to_input(generate_all(gen, zc.detach())[0]), F, failures


@dataclass
class Spec:
    """A shape named for ``match``: a shape of the run (``name``), or a new shape read and
    checked (``shape``). ``key`` names it in logs and caches."""

    key: str
    name: str | None = None
    shape: object = None


def resolve_spec(run: Run, spec, label: str = "shape") -> Spec:
    """Check what ``match`` was given before any work: a name of a run shape, a path of a
    shape file (read and validated), or arrays (V (n, 3), or (V, F))."""
    from gencorres.io import Shape, check_shape

    names = run.names()
    if isinstance(spec, (str, Path)) and str(spec) in names:
        return Spec(str(spec), name=str(spec))
    if isinstance(spec, (tuple, list, np.ndarray)):
        V, F = (spec, None) if isinstance(spec, np.ndarray) else (spec[0], spec[1])
        V = np.asarray(V, dtype=np.float64)
        if V.ndim != 2 or V.shape[1] != 3:
            raise GencorresError(f"{label}: vertices must be an (n, 3) array, got {V.shape}")
        F = None if F is None else np.asarray(F, dtype=np.int64)
        if F is not None and (F.ndim != 2 or F.shape[1] != 3 or len(F) and (
                F.min() < 0 or F.max() >= len(V))):
            raise GencorresError(f"{label}: faces must be an (m, 3) array of vertex indices")
        shape = Shape(f"array {label}", Path(f"<array {label}>"), V, F)
    else:
        path = Path(spec)
        if not path.is_file():
            raise GencorresError(
                f"{label} = {spec}: neither a shape of {run.path} nor a file (shapes: "
                f"{', '.join(names[:6])}{' ...' if len(names) > 6 else ''})")
        shape = read_shape(path)
    problems = check_shape(shape)
    if problems:
        raise GencorresError(f"{shape.path}: {'; '.join(problems)}")
    return Spec(str(shape.path), shape=shape)


def shape_for_match(run: Run, spec: Spec, device: str):
    """A resolved shape: -> ((input vertices, generated vertices, template faces, input
    faces or None), what its fit failed in words ([] if nothing)); a new shape is fitted to
    the run first, a run shape's failures come from stage II's report."""
    if spec.name is not None:
        why = [f"its template fit failed ({w})" for w in run.failed().get(spec.name, [])]
        d = run.disagreeing().get(spec.name)
        if d is not None:
            why.append(f"its maps disagree with the paths through the other shapes ({d:.3f} "
                       "of the diagonal: `gencorres check`)")
        return generated(run, spec.name), why
    shape = spec.shape
    t0 = time.perf_counter()
    Y, F, failures = fit_new(run, shape, device, label=spec.key)
    log.info("%s fitted in %.1f s", spec.key, time.perf_counter() - t0)
    return (shape.V, Y, F, shape.F), [f"its template fit failed ({w})" for w in failures]

