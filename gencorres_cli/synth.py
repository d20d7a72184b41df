"""A deformable-human collection with ground truth, made offline from the `anny` body model.

Each shape: a random adult body (gender, age, muscle, weight, height, proportions) in a
random plausible pose (limbs, spine and neck within joint limits; some large poses: arms
up, squats, steps, reaches, twists; with ``poses="hard"``, what real users bring: kneeling,
lunging, bending over, sitting, lying, kicking, arms crossed, builds from slim to heavy and
any heading), re-meshed on its own by quadric decimation to about
5k vertices (a random target per shape, vertex order shuffled), so no two shapes share
connectivity or vertex positions. Ground truth comes from the decimation's own collapse
record: every anny vertex knows the decimated vertex it collapsed into, and its ground-truth
vertex is the one nearest to its posed position among the 2-ring of that vertex (so the
truth stays on the right surface where limbs touch, and within a vertex spacing of the
true point even where quadric decimation makes large clusters).

Layout written (FAUST_r's, so one evaluator serves both):

    OUT/off/NAME.off          the mesh (metres, z up, facing -y)
    OUT/points/NAME.ply       with --points: noisy point cloud of the same vertices
    OUT/corres/NAME.vts       line k: 1-based vertex of NAME for template sample k
    OUT/corres/NAME.sym.vts   line k: 1-based vertex of NAME for the mirror of sample k
    OUT/meta.json             units, seed, every shape's parameters

The anny frame: z up, x from the body's right to its left side, -y forward. The local
bone frames of anny's 'local-ref' pose parameterization are aligned with it at rest, so a
joint angle below is a rotation vector in that frame.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from gencorres import __version__
from gencorres.errors import GencorresError
from gencorres.fsutil import write_json
from gencorres.geometry.mesh import (
    farthest_points,
    k_ring,
    largest_component,
    nearest_in_rows,
    vertex_normals,
)
from gencorres.io import write_off, write_ply, write_vts

N_TEMPLATE_SAMPLES = 5000
POSE_KINDS = ("relaxed", "arms_up", "squat", "step", "reach", "twist")
POSE_PROBS = (0.30, 0.15, 0.15, 0.15, 0.15, 0.10)
# `--poses hard`: what real users bring (kneeling, lunging, bending over, sitting, lying,
# kicking, arms crossed against the chest), each body turned to any heading
HARD_KINDS = ("kneel", "lunge", "bend", "sit", "lie", "kick", "arms_crossed", "arms_up",
              "squat", "twist")
HARD_PROBS = (0.12, 0.12, 0.12, 0.12, 0.10, 0.10, 0.10, 0.08, 0.07, 0.07)
POSE_SETS = {"mild": (POSE_KINDS, POSE_PROBS), "hard": (HARD_KINDS, HARD_PROBS)}

# phenotype ranges (anny's units: age 0.667 is 25 years, 1.0 is 90; adults from ~0.55)
PHENOTYPE_RANGES = {
    "gender": (0.0, 1.0),
    "age": (0.55, 0.95),
    "muscle": (0.1, 0.9),
    "weight": (0.1, 0.9),
    "height": (0.1, 0.9),
    "proportions": (0.2, 0.8),
}
# `--poses hard` also spans builds from slim to heavy, short to tall
HARD_PHENOTYPE_RANGES = {
    "gender": (0.0, 1.0),
    "age": (0.55, 1.0),
    "muscle": (0.0, 1.0),
    "weight": (0.0, 1.0),
    "height": (0.0, 1.0),
    "proportions": (0.0, 1.0),
}


class BodyModel:
    """The anny model, its body component, template samples and mirror table (built once)."""

    def __init__(self, n_samples: int = N_TEMPLATE_SAMPLES):
        try:
            import anny
            import torch
        except ImportError as exc:
            raise GencorresError("`gencorres synth` needs the anny body model: "
                                 "pip install 'gencorres[synth]'") from exc
        self.torch = torch
        self.model = anny.Anny(skinning_method="lbs")
        self.anny_version = getattr(anny, "__version__", "?")
        self.bones = list(self.model.bone_labels)
        F = self.model.get_triangular_faces().cpu().numpy().astype(np.int64)
        V = self._forward({k: 0.5 for k in PHENOTYPE_RANGES}, None)
        # drop eyes, teeth and tongue: keep the body surface
        self.V_rest, self.F, self.body = largest_component(V, F)  # (nb,3), (mb,3), (nb,)
        self.samples = farthest_points(self.V_rest, n_samples)  # (K,) body-vertex indices
        self.mirror = mirror_table(self.V_rest)  # (nb,) body vertex -> its mirror

    def _forward(self, phenotype: dict, pose: dict | None) -> np.ndarray:
        torch = self.torch
        pheno = {k: torch.tensor([float(v)], dtype=torch.float64) for k, v in phenotype.items()}
        with torch.no_grad():
            out = self.model(pose_parameters=pose, phenotype_kwargs=pheno)
        return out["vertices"][0].cpu().numpy().astype(np.float64)  # (n_anny, 3)

    def body_vertices(self, phenotype: dict, angles: dict | None) -> np.ndarray:
        """Posed body vertices (nb, 3) for joint angles {bone: rotation vector in degrees}."""
        pose = None
        if angles:
            from scipy.spatial.transform import Rotation

            torch = self.torch
            pose = {}
            for bone, rv in angles.items():
                T = np.eye(4)
                T[:3, :3] = Rotation.from_rotvec(np.radians(rv)).as_matrix()
                pose[bone] = torch.tensor(T[None], dtype=torch.float64)
        return self._forward(phenotype, pose)[self.body]


def mirror_table(V: np.ndarray, tol: float = 1e-3) -> np.ndarray:
    """For each vertex of a left-right symmetric mesh (x = 0 plane), its mirror vertex.

    anny's template is symmetric to a fraction of a millimetre (its own skinning
    symmetrization relies on it); every mirror vertex is checked to lie within ``tol``
    metres of the mirrored position."""
    from gencorres.geometry.nearest import Nearest

    M = V * np.array([-1.0, 1.0, 1.0])
    j, dist = Nearest(V)(M)
    if dist.max() > tol:
        raise GencorresError("anny template is not left-right symmetric: no mirror table")
    return j


# ----------------------------------------------------------------------------- poses

def _u(rng, lo, hi):
    return float(rng.uniform(lo, hi))


def _side(bone: str, side: str, rx: float, ry: float, rz: float) -> tuple[str, list]:
    """A rotation vector given for the left side, mirrored (x, -y, -z) for the right."""
    if side == "L":
        return f"{bone}.L", [rx, ry, rz]
    return f"{bone}.R", [rx, -ry, -rz]


def _hard_leg(rng, kind: str, lead: bool) -> tuple:
    """(hip flexion, knee flexion, abduction, ankle) in degrees of one leg in a hard pose."""
    abd, ankle = _u(rng, -4, 18), _u(rng, -15, 15)
    if kind == "kneel":  # on both knees, or on one with the other foot forward
        if lead and rng.random() < 0.5:
            return _u(rng, 70, 95), _u(rng, 80, 100), abd, ankle
        return _u(rng, -10, 15), _u(rng, 95, 125), abd, _u(rng, 20, 45)
    if kind == "lunge":
        if lead:
            return _u(rng, 65, 95), _u(rng, 75, 110), abd, ankle
        return _u(rng, -35, -15), _u(rng, 10, 60), abd, ankle
    if kind == "sit":
        return _u(rng, 75, 100), _u(rng, 75, 105), _u(rng, 0, 25), ankle
    if kind == "kick":
        if not lead:
            return _u(rng, -10, 10), _u(rng, 0, 20), abd, ankle
        if rng.random() < 0.5:  # forward
            return _u(rng, 60, 100), _u(rng, 0, 35), _u(rng, -5, 15), ankle
        return _u(rng, 0, 30), _u(rng, 0, 30), _u(rng, 45, 75), ankle  # sideways
    if kind == "bend":
        return _u(rng, 40, 75), _u(rng, 0, 25), abd, ankle
    return _u(rng, -12, 30), _u(rng, 0, 35), abd, ankle  # lie, arms_crossed


def sample_pose(rng: np.random.Generator, kind: str) -> dict:
    """Joint angles {bone: rotation vector (degrees)} of one pose of the given kind (one of
    POSE_KINDS or HARD_KINDS)."""
    a: dict[str, list] = {}
    # arms: abduction raises the arm sideways (about -y for the left arm), flexion raises it
    # forward (about -x); elbows flex forward (about -x).
    for side in ("L", "R"):
        if kind == "arms_up":
            abd, flex = _u(rng, 95, 140), _u(rng, -10, 25)
        elif kind == "reach" and (side == "L") == (rng.random() < 0.6):
            abd, flex = _u(rng, -10, 30), _u(rng, 60, 110)
        elif kind == "arms_crossed":
            abd, flex = _u(rng, -10, 10), _u(rng, 60, 85)
        elif kind in ("bend", "kick"):
            abd, flex = _u(rng, -10, 50), _u(rng, 20, 100)
        else:
            abd, flex = _u(rng, -28, 35), _u(rng, -30, 45)
        if kind == "arms_up":
            elbow = _u(rng, 0, 40)
        elif kind == "arms_crossed":
            elbow = _u(rng, 100, 135)
        else:
            elbow = _u(rng, 0, 100)
        if kind == "arms_crossed":  # raised forward, then swung in across the chest
            from scipy.spatial.transform import Rotation

            swing = _u(rng, 50, 80)
            rv = (Rotation.from_euler("z", -swing, degrees=True)
                  * Rotation.from_rotvec(np.radians([-flex, -abd, 0.0]))).as_rotvec()
            k, v = _side("upperarm01", side, *np.degrees(rv))
        else:
            k, v = _side("upperarm01", side, -flex, -abd, _u(rng, -15, 15))
        a[k] = v
        k, v = _side("lowerarm01", side, -elbow, 0.0, 0.0)
        a[k] = v
    # legs: hip flexion forward is about -x, abduction outward about -y (left); knee about +x
    lead = "L" if rng.random() < 0.5 else "R"
    for side in ("L", "R"):  # (the mild kinds draw in the order they always did)
        if kind == "squat":
            hip, abd, knee = _u(rng, 70, 105), _u(rng, 8, 25), _u(rng, 90, 125)
            ankle = _u(rng, -25, -10)
        elif kind == "step":
            if side == lead:
                hip, knee = _u(rng, 30, 65), _u(rng, 15, 60)
            else:
                hip, knee = _u(rng, -25, -8), _u(rng, 0, 30)
            abd, ankle = _u(rng, -3, 10), _u(rng, -15, 15)
        elif kind in HARD_KINDS and kind not in POSE_KINDS:
            hip, knee, abd, ankle = _hard_leg(rng, kind, side == lead)
        else:
            hip, abd, knee = _u(rng, -12, 30), _u(rng, -4, 18), _u(rng, 0, 35)
            ankle = _u(rng, -15, 15)
        k, v = _side("upperleg01", side, -hip, -abd, _u(rng, -10, 10))
        a[k] = v
        k, v = _side("lowerleg01", side, knee, 0.0, 0.0)
        a[k] = v
        k, v = _side("foot", side, ankle, 0.0, 0.0)
        a[k] = v
    # spine (split over two joints): forward bend about +x, side bend about y, twist about z
    twist = _u(rng, -40, 40) if kind == "twist" else _u(rng, -15, 15)
    if kind == "bend":
        bend = _u(rng, 45, 80)
    elif kind in ("squat", "reach", "sit", "kneel"):
        bend = _u(rng, 10, 40)
    else:
        bend = _u(rng, -10, 25)
    side_bend = _u(rng, -15, 15)
    for bone in ("spine02", "spine04"):
        a[bone] = [bend / 2, side_bend / 2, twist / 2]
    a["neck01"] = [_u(rng, -20, 30), _u(rng, -15, 15), _u(rng, -40, 40)]
    return a


def pose_set(poses: str) -> tuple:
    """(kinds, probabilities) of the pose set ``poses`` ("mild" or "hard"), or a clear
    refusal."""
    if poses not in POSE_SETS:
        raise GencorresError(f"--poses {poses!r}: choose from {', '.join(POSE_SETS)}")
    return POSE_SETS[poses]


def body_rotation(rng: np.random.Generator, kind: str) -> tuple[np.ndarray, dict]:
    """The whole body's rotation (3, 3) in a hard set, and its parameters: any heading (yaw
    about z); a lying body is also turned onto its back, front or side (90 degrees about x
    or y), the others are tilted by up to 15 degrees."""
    from scipy.spatial.transform import Rotation

    yaw = _u(rng, -180, 180)
    if kind == "lie":
        tilt = [0.0, 0.0]
        tilt[int(rng.integers(2))] = float(rng.choice([-90.0, 90.0]))
    else:
        tilt = [_u(rng, -15, 15), _u(rng, -15, 15)]
    R = (Rotation.from_euler("z", yaw, degrees=True)
         * Rotation.from_euler("xy", tilt, degrees=True)).as_matrix()
    return R, {"yaw_deg": round(yaw, 4), "tilt_xy_deg": [round(t, 4) for t in tilt]}


# ----------------------------------------------------------------------------- one shape

def person_and_pose(index: int, n: int, people: int) -> tuple[int, int]:
    """(person, pose) of shape ``index`` of ``n`` in a set of ``people`` people who each
    take the same n / people poses (n a multiple of people), FAUST's layout: shapes
    0 .. n/people - 1 are person 0 in poses 0, 1, ...; the next block person 1 in the same
    poses."""
    per = n // people  # poses per person
    return index // per, index % per


def make_shape(body: BodyModel, seed: int, index: int, target_vertices: int = 5000,
               points: bool = False, noise: float = 0.0, poses: str = "mild",
               person: int | None = None, pose: int | None = None) -> dict:
    """One random body: returns arrays and the parameters that made it. ``poses``: "mild"
    (POSE_KINDS, headings within 20 degrees) or "hard" (HARD_KINDS, builds from slim to
    heavy, any heading). ``person`` and ``pose`` (``synthesize(people=...)``): the body
    and the joint angles are drawn from those numbers instead of the shape's, so shapes of
    one person share a body and shapes of one pose number share the joint angles; the
    heading, placement and re-meshing stay the shape's own. Pose numbers take the kinds
    in order, so 10 hard poses are each hard kind once."""
    import fast_simplification

    kinds, probs = pose_set(poses)
    rng = np.random.default_rng([seed, index])
    ranges = PHENOTYPE_RANGES if poses == "mild" else HARD_PHENOTYPE_RANGES
    phenotype = {k: _u(rng, lo, hi) for k, (lo, hi) in ranges.items()}
    kind = str(rng.choice(kinds, p=probs))
    angles = sample_pose(rng, kind)
    if person is not None:  # (the draws above keep the shape's own stream where it was)
        r = np.random.default_rng([seed, 1_000_003, person])
        phenotype = {k: _u(r, lo, hi) for k, (lo, hi) in ranges.items()}
    if pose is not None:
        # the pose numbers go through the kinds in order (a set of 10 hard poses takes
        # each hard kind once), their angles drawn from the number
        kind = kinds[pose % len(kinds)]
        angles = sample_pose(np.random.default_rng([seed, 2_000_003, pose]), kind)
    if poses == "mild":  # the mild sets as they always were (same seeds, same bodies)
        yaw = _u(rng, -20, 20)
        c, s = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        turn = {"yaw_deg": round(yaw, 4)}
    else:
        R, turn = body_rotation(rng, kind)
    shift = rng.uniform(-0.05, 0.05, size=3)

    V_rest = body.body_vertices(phenotype, None)
    height = float(np.ptp(V_rest[:, 2]))
    V = body.body_vertices(phenotype, angles)  # (nb, 3)
    # a hard set turns each body about its centre, so that a lying body stays near the
    # origin; the mild sets about the origin, as they always did
    pivot = V.mean(0) if poses == "hard" else 0.0
    V = (V - pivot) @ R.T + pivot + shift

    n_target = int(round(target_vertices * rng.uniform(0.92, 1.08)))
    P, Fd, collapses = fast_simplification.simplify(
        V.astype(np.float32), body.F.astype(np.int32), target_count=2 * n_target,
        return_collapses=True)
    _, _, collapsed_into = fast_simplification.replay_simplification(
        V.astype(np.float32), body.F.astype(np.int32), collapses)  # (nb,) -> decimated vertex
    P = P.astype(np.float64)
    perm = rng.permutation(len(P))  # new vertex order: new index of old vertex j
    new_of_old = np.empty(len(P), dtype=np.int64)
    new_of_old[perm] = np.arange(len(P))
    P_new = np.empty_like(P)
    P_new[new_of_old] = P
    F_new = new_of_old[np.asarray(Fd, dtype=np.int64)]
    ring = k_ring(len(P_new), F_new, 2)  # (nd, nd) candidate sets
    collapsed_into = new_of_old[np.asarray(collapsed_into, dtype=np.int64)]  # (nb,)

    def truth(anny_idx):  # decimated vertex nearest to the posed anny vertex, near its cluster
        return nearest_in_rows(ring, collapsed_into[anny_idx], P_new, V[anny_idx])

    vts = truth(body.samples)
    sym_vts = truth(body.mirror[body.samples])
    if noise > 0 and not points:
        P_new = P_new + rng.normal(0.0, noise, size=P_new.shape)
    out = {
        "V": P_new, "F": F_new, "vts": vts, "sym_vts": sym_vts,
        "params": {"phenotype": {k: round(v, 6) for k, v in phenotype.items()},
                   "pose_kind": kind,
                   "joint_angles_deg": {k: [round(x, 4) for x in v] for k, v in angles.items()},
                   **turn, "translation_m": [round(float(t), 6) for t in shift],
                   "rest_height_m": round(height, 6), "vertices": int(len(P_new)),
                   **({"person": int(person)} if person is not None else {}),
                   **({"pose": int(pose)} if pose is not None else {}),
                   "faces": int(len(F_new))},
    }
    if points:
        N = vertex_normals(P_new, F_new)
        out["points"] = P_new + rng.normal(0.0, noise, size=P_new.shape)
        out["normals"] = N
    return out


def synthesize(out_dir, n: int, seed: int = 0, points: bool = False,
               noise: float | None = None, target_vertices: int = 5000,
               progress=None, poses: str = "mild", samples: int = N_TEMPLATE_SAMPLES,
               people: int = 0) -> dict:
    """Write a collection of ``n`` bodies to ``out_dir``; returns the meta dictionary.
    ``samples``: template points with ground truth (farthest-point samples of the body
    surface; the evaluator computes one geodesic row per sampled vertex). ``people``: 0,
    every shape its own body in its own pose; K > 0, K people who each take the same
    n / K poses (``person_and_pose``), as in FAUST and in real users' collections, where
    one unusual pose appears once per person."""
    if n < 1:
        raise GencorresError("--n must be at least 1")
    if people < 0 or (people and n % people):  # (more people than shapes: n % people = n)
        raise GencorresError(f"--people {people}: give 0 (every shape its own body) or a "
                             f"number of people that divides --n ({n}), so that each "
                             "takes the same poses")
    if samples < 10:
        raise GencorresError("--samples must be at least 10")
    pose_set(poses)  # refused before the body model loads
    if noise is None:
        noise = 0.003 if points else 0.0
    if noise < 0:
        raise GencorresError("--noise must be >= 0")
    out = Path(out_dir)
    t0 = time.perf_counter()
    body = BodyModel(samples)
    t_model = time.perf_counter() - t0
    meta = {
        "generator": f"gencorres {__version__} synth",
        "body_model": f"anny {body.anny_version}",
        "units": "metres", "up_axis": "z", "seed": seed, "n": n, "poses": poses,
        **({"people": people} if people else {}),
        "inputs": "points/" if points else "off/",
        "points": points, "noise_m": noise, "target_vertices": target_vertices,
        "template_samples": int(len(body.samples)),
        "template_sample_vertices": "anny body-surface vertices by farthest-point sampling",
        "shapes": {},
    }
    t1 = time.perf_counter()
    for i in range(n):
        name = f"anny_{i:03d}"
        who = person_and_pose(i, n, people) if people else (None, None)
        shape = make_shape(body, seed, i, target_vertices, points, noise, poses, *who)
        write_off(out / "off" / f"{name}.off", shape["V"], shape["F"])
        if points:
            write_ply(out / "points" / f"{name}.ply", shape["points"], None, shape["normals"])
        write_vts(out / "corres" / f"{name}.vts", shape["vts"])
        write_vts(out / "corres" / f"{name}.sym.vts", shape["sym_vts"])
        meta["shapes"][name] = shape["params"]
        if progress:
            progress(i + 1, n)
    write_json(out / "meta.json", meta)
    meta["_timing"] = {"model_s": t_model, "per_shape_s": (time.perf_counter() - t1) / n}
    return meta


def prepare_dir(out, force: bool, options: dict) -> str:
    """Get ``out`` ready for a synthetic set made with ``options`` (n, seed, points,
    noise_m, target_vertices, poses, template_samples, people): "new" (empty or missing),
    "replaced" (an earlier set removed, with ``force``), or "same" (a finished set with
    these very options is already there and is kept). Any other content is refused, never
    deleted."""
    import json
    import shutil

    out = Path(out)
    if not out.exists() or not any(out.iterdir()):
        return "new"
    meta = out / "meta.json"  # written last: its presence means the set is complete
    ours = {"off", "points", "corres"}
    if not meta.exists() and {p.name for p in out.iterdir()} <= ours:
        for sub in ours:  # an unfinished set (synth was stopped): made again
            shutil.rmtree(out / sub, ignore_errors=True)
        return "new"
    old = None
    if meta.is_file():
        try:
            old = json.loads(meta.read_text())
        except ValueError:
            old = None
    if not (isinstance(old, dict) and "synth" in old.get("generator", "")):
        raise GencorresError(f"{out} is not empty and holds no synthetic set; choose another "
                             "folder")
    old.setdefault("poses", "mild")  # sets made before --poses existed
    old.setdefault("template_samples", N_TEMPLATE_SAMPLES)
    old.setdefault("people", 0)  # sets made before --people existed
    if all(old.get(k) == v for k, v in options.items()) and not force:
        return "same"
    if not force:
        raise GencorresError(f"{out} already holds another synthetic set (n {old.get('n')}, "
                             f"seed {old.get('seed')}); pass --force to replace it")
    for sub in ("off", "points", "corres"):
        shutil.rmtree(out / sub, ignore_errors=True)
    meta.unlink()
    return "replaced"
