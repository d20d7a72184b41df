"""Rigid pre-alignment of a run's shapes before stage I (registration/align.py): each input
and augmentation shape gets its own similarity into the generators' frame, so that a
collection scanned in any orientation and at any scale gives the shape space the same
shapes as an aligned one, without the user aligning anything.

    [align] rotate = true     turn every mesh onto the reference shape
            rescale = true    scale every shape to the same surface area
            points = true     turn point clouds too, each through a Poisson mesh of its
                              points (off: they keep their input orientation)
            deformed = true   place point clouds and scans with holes by the deformed
                              test (the reference fitted onto each candidate placement)
            holes = "close"   a scan with holes seen through the watertight surface
                              through it ("keep": as it is)
            second_opinions = true
                              the placements it is least sure of tested again from the
                              best-placed shapes instead of the reference
            vote = 1.0        a second opinion's placement is taken where its judges
                              (the sources and the reference, fitted onto both) score it
                              lower than the first by a geometric mean ratio below this
            upright = true    where the inputs share an up axis (scanned standing, any
                              heading), a placement that tips it over is tried upright
            facing = true     every placement by the deformed test weighed against itself
                              turned about the up axis (facing the other way) by the
                              reference and the best-placed shapes

Written to RUN/inputs.json: "frames" (each shape's centre, scale and rotation) and "align"
(the reference, and which candidate placed each shape). A run whose stage I started
before this existed keeps the collection's single similarity.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from gencorres import progress
from gencorres.io import Normalization, estimate_normals
from gencorres.training import Interrupted, stop_requested

log = logging.getLogger("gencorres")


def shape_tuple(s, rotate_points: bool, as_points: bool = False,
                close_holes: bool = False) -> tuple:
    """(V, F, N) for registration/align.frames. A point cloud that may turn is seen through
    a Poisson mesh of its points (models/meshing.cloud_mesh: normals given, or estimated
    and signed from outside by geometry/points.py; outliers left out): the mesh's
    intrinsic map and orientation test place it as a mesh is placed, where the point
    cloud's own Laplacian is too rough to (measured in docs/benchmarks.md, "Point clouds:
    normals oriented from the outside"). ``as_points``: a mesh seen as the point cloud of
    its vertices (no normals), so that it is placed as the clouds it is aligned with are.
    ``close_holes``: a mesh with a rim (holes, a missing hand) seen through the watertight
    surface through it (models/meshing.closed_surface, as stage I and stage II's template
    see it; ``[align] holes = "close"``): on raw scans its holes bent the intrinsic map
    and the deformed test's geodesics (docs/benchmarks.md, "Raw scans: the alignment
    through the closed surface")."""
    if not through_poisson(s, rotate_points, as_points):
        if close_holes and s.F is not None and len(s.F):
            from gencorres.models.meshing import closed_surface

            closed = closed_surface(s.V, s.F)
            if closed is not None:
                return closed[0], closed[1], None
        return s.V, s.F, None
    from gencorres.models.meshing import cloud_mesh

    N = s.N if s.F is None and s.N is not None else estimate_normals(s.V)
    mesh = cloud_mesh(s.V, N)
    if mesh is None:
        return s.V, None, N
    return mesh[0], mesh[1], None


def through_poisson(s, rotate_points: bool, as_points: bool = False) -> bool:
    """Whether ``shape_tuple`` sees shape ``s`` through a Poisson mesh of its points: a
    point cloud that may turn, or a mesh seen ``as_points``."""
    return rotate_points and (s.F is None or as_points)


def doubtful(s, rotate_points: bool) -> bool:
    """Whether shape ``s`` is placed through the alignment's deformed test
    (registration/align.place_deformed): a point cloud seen through its Poisson mesh, or a
    mesh with a rim (holes, a missing hand). On those the intrinsic map and its
    orientation test, trusted on whole meshes, turned 3-4 of 11 shapes 65-180 degrees
    (docs/benchmarks.md, "The alignment's deformed test")."""
    from gencorres.geometry.mesh import rim

    if s.F is None:
        return bool(rotate_points)
    return bool(len(s.F)) and bool(rim(len(s.V), s.F).any())


def of_clouds(info: dict, a: dict) -> bool:
    """Whether a run (its inputs.json ``info``, its [align] section ``a``) aligns point
    clouds: then every mesh it places (augmentation, a template file, a new shape for
    ``match``) is seen as the point cloud of its vertices, and the reference is an input."""
    return bool(a["points"]) and any(e.get("kind") == "points" for e in info["shapes"])


def ensure(run, cfg: dict) -> dict | None:
    """Compute and record the frames once, before stage I; None where they exist already
    or stage I has started without them (its samples are in the collection's frame)."""
    from gencorres.registration import align

    info = run.inputs()
    if "frames" in info:
        return None
    samples = run.stage(1) / "samples"
    if samples.is_dir() and any(samples.iterdir()):
        log.info("stage I started before alignment: the collection's frame is kept")
        return None
    a = cfg["align"]
    t0 = time.perf_counter()
    shapes = run.load_shapes(augment=True)
    rotate = bool(a["rotate"])
    holes = a.get("holes", "keep")  # how a scan with holes is seen; recorded for frame_for
    progress.message(f"alignment: {len(shapes)} shapes"
                     + (", turned onto one reference" if rotate else "")
                     + (", each scaled to the same area" if a["rescale"] else ""))
    turnable = [s.F is not None or a["points"] for s in shapes]
    # where the inputs are point clouds, the augmentation meshes are aligned as point
    # clouds too, onto an input: a mesh and a cloud's Poisson mesh give no intrinsic map
    # to place one on the other by (an augmentation mesh as the reference left 8 of 12
    # clouds 55-165 degrees off; docs/benchmarks.md, "Point clouds with augmentation")
    n_in = len(run.names())
    clouds = of_clouds(info, a)
    as_points = [clouds and i >= n_in for i in range(len(shapes))]
    meshed = [through_poisson(s, bool(a["points"]), p)
              for s, p in zip(shapes, as_points, strict=True)]
    with progress.bar((len(shapes) + sum(turnable) if rotate else 0) + sum(meshed), "align",
                      unit="step") as bar:

        def step(n=1):  # a stop asked for (Ctrl-C, SIGTERM) ends the alignment at once:
            if stop_requested():  # nothing of it is written before it ends
                raise Interrupted("stopped during the alignment (it starts over when the "
                                  "fit continues)")
            bar.update(n)

        seen = []
        for s, m, p in zip(shapes, meshed, as_points, strict=True):
            seen.append(shape_tuple(s, a["points"], p, close_holes=holes == "close"))
            step(int(m))
        # the inputs only: an augmentation shape is a stepping stone, and the deformed
        # test costs a few seconds a shape
        doubt = [i < n_in and a["deformed"] and doubtful(s, bool(a["points"]))
                 for i, s in enumerate(shapes)]
        found, how = align.frames(seen, max_vertices=a["max_vertices"], rotate=rotate,
                                  rescale=bool(a["rescale"]), turnable=turnable,
                                  progress=step, may_lead=[not p for p in as_points],
                                  doubtful=doubt,
                                  second=bool(a.get("second_opinions", True)),
                                  vote=float(a.get("vote", 1.0)),
                                  shared_up=[i < n_in and t for i, t in enumerate(turnable)]
                                  if a.get("upright", True) else None,
                                  face=bool(a.get("facing", True)),
                                  more=lambda n: progress.grow(bar, n))
    names = [s.name for s in shapes]
    frames = {n: Normalization(c, s, R) for n, (c, s, R) in zip(names, found, strict=True)}
    record = {"rotate": rotate, "rescale": bool(a["rescale"]), "points": bool(a["points"]),
              "holes": holes, "seconds": round(time.perf_counter() - t0, 1)}
    if "reference" in how:
        record["reference"] = names[how["reference"]]
        record["placed"] = {names[i]: p for i, p in how["placed"].items()}
        for p in record["placed"].values():
            if "second_opinion" in p:  # the sources by name
                o = p["second_opinion"]
                o["source"] = names[o["source"]]
                if "sources" in o:
                    o["sources"] = {names[j]: v for j, v in o["sources"].items()}
        chosen = [p.get("chosen", "kept") for p in how["placed"].values()]
        record["chosen"] = {c: chosen.count(c) for c in sorted(set(chosen))}
        log.info("alignment: reference %s; %s", record["reference"], record["chosen"])
        moved = [n for n, p in record["placed"].items()
                 if p.get("second_opinion", {}).get("taken")]
        record["second_opinions"] = moved  # placed again from another shape
        if moved:
            log.info("alignment: placed again from another shape (second opinion): %s",
                     ", ".join(moved))
        if "up_axis" in how:  # the inputs' shared up axis (reference's input frame) or None
            record["up_axis"] = how["up_axis"]
            ups = {n: p["upright"] for n, p in record["placed"].items() if "upright" in p}
            record["upright"] = sorted(n for n, u in ups.items() if u["taken"])
            record["tipped"] = sorted(n for n, u in ups.items() if not u["taken"])
            if record["upright"]:
                log.info("alignment: placed upright (their placements tipped the inputs' "
                         "shared up axis over): %s", ", ".join(record["upright"]))
            for n in record["tipped"]:
                u = ups[n]
                log.warning("alignment: %s stays tipped %.0f degrees against the up axis "
                            "that the other inputs share (upright it fitted the reference "
                            "worse: %.3f against %.3f); if it was scanned standing, its "
                            "maps are suspect: look at it with `gencorres show`", n,
                            u["tilt"], u["score"], u["first"])
        faced = {n: p["facing"] for n, p in record["placed"].items() if "facing" in p}
        if faced:  # each placement weighed against itself turned about the up axis
            record["facing_axis"] = how.get("facing_axis")
            record["turned_round"] = sorted(n for n, f in faced.items() if f["taken"])
            record["facing_unsure"] = sorted(n for n, f in faced.items() if f["near"])
            if record["turned_round"]:
                log.info("alignment: turned round (their judges fitted them better facing "
                         "the other way): %s", ", ".join(record["turned_round"]))
            for n in record["facing_unsure"]:
                log.warning("alignment: %s fits its judges almost as well facing the other "
                            "way (ratio turned / placed %.3f, kept as placed); if its maps "
                            "look turned round (left and right swapped), look at it with "
                            "`gencorres show`", n, faced[n]["ratio"])
    run.set_frames(frames, record)
    return record


def frame_for(run, shape, cfg: dict) -> Normalization:
    """The similarity into the run's generators' frame for a shape that is not one of its
    inputs (``match`` of a new file), found as the inputs' were: its centre and area, and,
    where the run turned its shapes, its placement on the run's reference."""
    from gencorres.registration import align

    info = run.inputs()
    if "frames" not in info:
        return run.normalization()
    a, how = cfg["align"], info["align"]
    ref_name = how.get("reference", info["shapes"][0]["name"])
    ref = run.load_shapes(augment=True, only={ref_name})[0]
    ref_frame = run.normalization(ref_name)
    close = a.get("holes", "keep") == "close" and how.get("holes", "keep") == "close"
    V, F, N = shape_tuple(ref, a["points"], close_holes=close)
    A = align.lighten(V, F, N, a["max_vertices"])
    g = ref_frame.scale / A.s  # the collection's scale, in the reference's sizes
    V, F, N = shape_tuple(shape, a["points"], of_clouds(info, a), close_holes=close)
    B = align.lighten(V, F, N, a["max_vertices"])
    if not how.get("rescale", True):  # every frame has the reference's scale
        B = align.Light(B.V * B.s / A.s, B.F, B.c, A.s, B.N)
    R, t = np.eye(3), np.zeros(3)
    if "reference" in how and (shape.F is not None or a["points"]):
        from gencorres.registration import spectral

        try:
            bA, bB = spectral.basis(A.V, A.F, 50), spectral.basis(B.V, B.F, 50)
        except spectral.SpectralError as exc:
            log.warning("%s: no Laplacian basis (%s); it keeps its orientation", shape.path,
                        exc)
        else:
            deform = a.get("deformed", False) and doubtful(shape, bool(a["points"]))
            A_coarse = align.coarse(A) if deform else None
            R, t, placed = align.place(A, B, bA, bB, align.mirror_map(A, bA),
                                       A_coarse=A_coarse)
            log.info("%s placed on the reference %s: %s", shape.path, ref_name,
                     placed.get("chosen"))
            if deform and a.get("facing", True):
                R, t = facing_for(run, info, shape, B, R, t, A, A_coarse, g, close, a)
    C = np.eye(3) if ref_frame.R is None else ref_frame.R  # the reference's principal frame
    R, t = C @ R, C @ t
    return Normalization(B.c - B.s * (R.T @ t), B.s * g, R)


def facing_for(run, info: dict, shape, B, R: np.ndarray, t: np.ndarray, A, A_coarse: tuple,
               g: float, close: bool, a: dict,
               judges: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """A new shape's placement (R, t: B.V @ R.T + t on the reference A, both lightened)
    weighed against itself turned about the run's up axis, as the fit weighed its inputs'
    (registration/align.facing): judged by the reference (``A_coarse``) and the ``judges``
    inputs the deformed test placed best, each where the run placed it (its frame,
    brought back into the reference's: unit frame @ C, times ``g``), and turned where
    their geometric mean ratio turned / placed is below 1 / ``align.FACING_MARGIN``, named
    where it lies within that margin of 1 either way. Without such inputs (a run of whole
    meshes) the placement is kept: the reference alone decides 1-2 of 11 wrong. ``info``:
    the run's inputs.json, ``close``: scans seen through their closed surfaces, ``a``: the
    [align] section. -> (R, t)."""
    from gencorres.registration import align

    how = info["align"]
    best = align.best_scores(how.get("placed", {}))
    chosen = sorted(best, key=best.get)[:judges]
    if not chosen:
        return R, t
    frames = run.normalizations()
    C = frames[how["reference"]].R  # the reference's principal frame
    C = np.eye(3) if C is None else C
    on_ref = [A_coarse]
    for s in run.load_shapes(augment=False, only=set(chosen)):
        V, F, _ = shape_tuple(s, a["points"], close_holes=close)
        if F is None:
            continue
        Y = frames[s.name].to_unit(V) @ C * g  # (n, 3) the reference's frame
        on_ref.append(align.coarse(align.Light(Y, F, np.zeros(3), 1.0)))
    H = align.half_turn(align.facing_axis(how.get("up_axis"), A))
    ratio = align.turn_ratio(on_ref, B, R, t, H)
    taken, near = align.facing_verdict(ratio)
    if taken:
        log.info("%s turned round: its judges fitted it better facing the other way "
                 "(ratio %.3f, %d judges)", shape.path, ratio, len(on_ref))
        R, t = H @ R, H @ t
    if near:
        log.warning("%s fits its judges almost as well facing the other way (ratio %.3f); "
                    "if its maps look turned round, look at it with `gencorres show`",
                    shape.path, ratio)
    return R, t
