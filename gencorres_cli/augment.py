"""Augmentation: unorganized shapes of the same category that stages I and II learn from as
stepping stones, with no outputs of their own (the paper's remedy for few inputs: "learning
a deformable shape space from few shapes is very difficult"; it adds 1080 shapes to the 20
of FAUST).

    fit --augment N          N synthetic bodies from the anny model (humans), each placed in
                             the inputs' own frame: their size, their up axis, the heading
                             and position of one of the inputs
    fit --augment-from DIR   the user's own unlabelled shapes, as they are (same frame and
                             units as the inputs)

The frame of the inputs is estimated, not assumed: anny's rest body is moved onto each
input by rigid ICP from the 72 rotations of ``registration/guided.rotation_samples``; the
up axis is the consensus of those placements (snapped to a coordinate axis), the heading
the inputs' common one or each input's own. The scale is the square root of the ratio of
the collections' median surface areas (pose changes area little, unlike the height).

    RUN/augment/aug_NNN.ply   the synthetic bodies (input frame); inputs.json lists them
                              under "augment" and says how they were made ("augment_made")
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

from gencorres.errors import GencorresError
from gencorres.geometry.mesh import area_of

log = logging.getLogger("gencorres")

ANNY_UP = np.array([0.0, 0.0, 1.0])  # anny: z up
ANNY_FORWARD = np.array([0.0, -1.0, 0.0])  # anny: facing -y


def surface_points(V: np.ndarray, F: np.ndarray | None, n: int = 4000, seed: int = 0):
    """Points spread over a shape's surface by area (a mesh) or a subset of its points (a
    point cloud): (p, 3)."""
    from gencorres.models.sampling import sample_mesh_surface

    rng = np.random.default_rng(seed)
    if F is None:
        return V[rng.choice(len(V), min(n, len(V)), replace=False)]
    return sample_mesh_surface(V, F, n, rng)[0]


def frame_from(up: np.ndarray, forward: np.ndarray) -> np.ndarray:
    """The rotation (3, 3) that takes anny's up axis to ``up`` and its facing direction to
    ``forward`` (made orthogonal to ``up``)."""
    z = up / np.linalg.norm(up)
    f = forward - (forward @ z) * z
    f /= np.linalg.norm(f)
    y = -f  # anny faces -y
    x = np.cross(y, z)
    return np.stack([x, y, z], axis=1)  # columns: the images of e_x, e_y, e_z


def consensus_axis(U: np.ndarray, within: float = 30.0) -> np.ndarray:
    """The direction most of the unit vectors U (k, 3) agree with: the one with the most
    others within ``within`` degrees, averaged with those. -> (3,)"""
    cos = np.cos(np.radians(within))
    agree = (U @ U.T) > cos  # (k, k)
    best = int(np.argmax(agree.sum(1)))
    u = U[agree[best]].mean(0)
    return u / np.linalg.norm(u)


def snap_to_axis(u: np.ndarray, within: float = 15.0) -> np.ndarray:
    """``u`` (3,) replaced by the coordinate axis (+-x, +-y, +-z) it lies within ``within``
    degrees of, if any: scanners and modelling tools put "up" on an axis, and a rest body
    ICP-fitted to posed ones leans by several degrees."""
    k = int(np.argmax(np.abs(u)))
    if abs(u[k]) >= np.cos(np.radians(within)):
        out = np.zeros(3)
        out[k] = np.sign(u[k])
        return out
    return u


def collection_frame(shapes: list, ref_V: np.ndarray, bodies: list,
                     max_shapes: int = 16) -> dict:
    """How anny bodies are placed among ``shapes`` (Shape objects, the inputs): scale (input
    units per anny metre), up (3,), and per input used, its heading (3,) and centre (3,).

    ``ref_V`` (r, 3): anny's rest body; ``bodies``: anny bodies (V, F) whose areas the
    inputs' are compared with (as point clouds of as many points where the inputs are)."""
    from gencorres.geometry.mesh import vertex_normals
    from gencorres.registration.guided import screen_rotations

    picked = shapes[:: max(1, int(np.ceil(len(shapes) / max_shapes)))]
    pts = [surface_points(s.V, s.F) for s in picked]
    clouds = [s for s in picked if s.F is None]
    n_pts = int(np.median([len(s.V) for s in clouds])) if clouds else 0
    ours = np.median([area_of(s.V, s.F) for s in picked])
    theirs = np.median([area_of(V, F) if not n_pts else area_of(surface_points(V, F, n_pts),
                                                                 None) for V, F in bodies])
    scale = float(np.sqrt(ours / theirs))
    ref = (ref_V - ref_V.mean(0)) * scale
    ups, fwds, centres = [], [], []
    for s, P in zip(picked, pts, strict=True):
        target = (s.V, vertex_normals(s.V, s.F)) if s.F is not None else (s.V, None)
        _, R, _ = screen_rotations(ref, target, identity=True)[0]
        ups.append(R @ ANNY_UP)
        fwds.append(R @ ANNY_FORWARD)
        centres.append(P.mean(0))
    up = snap_to_axis(consensus_axis(np.array(ups)))
    headings = []
    for f, c in zip(fwds, centres, strict=True):
        h = f - (f @ up) * up
        if np.linalg.norm(h) > 0.3:  # a heading that lies mostly across the up axis
            headings.append((h / np.linalg.norm(h), c))
    if not headings:  # every placement lying along the up axis: any heading across it
        h = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
        headings = [(h / np.linalg.norm(h), np.mean(centres, axis=0))]
    H = np.array([h for h, _ in headings])
    main = consensus_axis(H)
    if np.mean(H @ main > np.cos(np.radians(30.0))) >= 0.6:
        # a collection facing one way (a single placement turned round is an ICP's error,
        # not a body facing back): every body faces that way, at the inputs' mean centre
        headings = [(main, np.mean([c for _, c in headings], axis=0))]
    return {"scale": scale, "up": up, "headings": [h for h, _ in headings],
            "centres": [c for _, c in headings]}


def synthetic_bodies(n: int, seed: int = 0, vertices: int = 3000, body=None):
    """``n`` random anny bodies (every pose kind of `synth`, mild and hard; builds from slim
    to heavy) in anny's own frame, each decimated to about ``vertices`` vertices: a list of
    (V (v, 3) metres, F (m, 3)), and the body model used."""
    import fast_simplification
    from scipy.spatial.transform import Rotation

    from gencorres import synth

    body = body or synth.BodyModel()
    kinds = sorted(set(synth.POSE_KINDS) | set(synth.HARD_KINDS))
    out = []
    for k in range(n):
        rng = np.random.default_rng([seed, 7919, k])
        phenotype = {key: synth._u(rng, lo, hi)
                     for key, (lo, hi) in synth.HARD_PHENOTYPE_RANGES.items()}
        kind = kinds[int(rng.integers(len(kinds)))]
        V = body.body_vertices(phenotype, synth.sample_pose(rng, kind))
        R, turn = synth.body_rotation(rng, kind)  # its tilt only: the heading comes later
        R = Rotation.from_euler("z", -turn["yaw_deg"], degrees=True).as_matrix() @ R
        c = V.mean(0)
        V = (V - c) @ R.T + c
        P, Fd = fast_simplification.simplify(V.astype(np.float32), body.F.astype(np.int32),
                                             target_count=2 * vertices)
        out.append((P.astype(np.float64), np.asarray(Fd, dtype=np.int64)))
    return out, body


def place(V: np.ndarray, frame: dict, k: int) -> np.ndarray:
    """An anny body V (v, 3) in the inputs' frame: scaled, stood on their up axis, turned to
    the heading of input k (cyclically) and moved to its centre."""
    h = len(frame["headings"])
    R = frame_from(np.asarray(frame["up"]), np.asarray(frame["headings"][k % h]))
    return (V - V.mean(0)) * frame["scale"] @ R.T + np.asarray(frame["centres"][k % h])


def ensure(run, cfg: dict) -> int:
    """Make and record the augmentation shapes of a run ([augment] of ``cfg``) unless it
    has them: returns their number. Synthetic bodies are written to RUN/augment/; a folder
    of the user's shapes is used where it is."""
    from gencorres import progress
    from gencorres.io import read_shape, require_folder, write_ply

    a = cfg["augment"]
    if not a["n"] and not a["dir"]:
        return 0
    info = run.inputs()
    if "augment" in info:
        return len(info["augment"])
    t0 = time.perf_counter()
    used = set(run.names())  # names taken: an augmentation shape's must differ

    def fresh(stem: str) -> str:
        name = stem
        while name in used:
            name = "_" + name
        used.add(name)
        return name

    shapes = []
    made: dict = {"n": a["n"], "dir": a["dir"], "seed": a["seed"]}
    if a["dir"]:
        inputs = {str(Path(e["source"]).resolve()) for e in info["shapes"]}
        skipped = 0
        for s in require_folder(a["dir"], load_normals=False):
            if str(Path(s.path).resolve()) in inputs:  # an input is no stepping stone
                skipped += 1
                continue
            s.name = fresh(f"aug_{s.name}")
            shapes.append(s)
        if skipped:
            log.warning("--augment-from %s: %d file(s) are inputs of the run; not added "
                        "again", a["dir"], skipped)
    if a["n"]:
        inputs = run.load_shapes()
        norm = run.normalization()
        progress.message(f"augmentation: {a['n']} synthetic bodies, placed in the inputs' frame")
        try:
            bodies, body = synthetic_bodies(3 * a["n"], a["seed"])
        except GencorresError as exc:
            raise GencorresError(f"--augment {a['n']} needs the anny body model (pip install "
                                 "'gencorres[synth]'), or give your own shapes with "
                                 f"--augment-from DIR ({exc})") from exc
        frame = collection_frame(inputs, body.V_rest, bodies[:16])
        folder = run.path / "augment"
        kept = 0
        for k, (V, F) in enumerate(bodies):
            X = place(V, frame, k)
            if np.linalg.norm(norm.to_unit(X), axis=1).max() > 0.98:
                continue  # outside the generator's domain
            path = folder / f"aug_{kept:03d}.ply"
            write_ply(path, X, F)
            s = read_shape(path, fresh(f"aug_{kept:03d}"))
            shapes.append(s)
            kept += 1
            if kept == a["n"]:
                break
        if kept < a["n"]:
            raise GencorresError(f"--augment {a['n']}: only {kept} synthetic bodies fit in "
                                 "the inputs' frame (are the inputs human bodies?)")
        made["frame"] = {"scale": round(frame["scale"], 6),
                         "up": [round(float(x), 4) for x in frame["up"]],
                         "headings": len(frame["headings"])}
        log.info("augmentation frame: scale %.4g, up %s", frame["scale"], made["frame"]["up"])
    made["seconds"] = round(time.perf_counter() - t0, 1)
    run.set_augment(shapes, made)
    return len(shapes)
