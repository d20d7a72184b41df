"""Real-scan conditions made from a clean ground-truth collection, and (``--fit``) the whole
tool run on each: the generator's maps and the final ones per condition, beside ZoomOut
from WKS where the inputs are meshes.

    python benchmarks/conditions.py DATA OUT [--conditions all|NAME,...] [--seed 0]
        [--fit] [--profile quick] [--config F.toml] [--workers 1] [--zoomout]

DATA is a FAUST_r-layout collection (``gencorres synth``). Each condition is written to
OUT/NAME/ in the same layout, so ``gencorres eval RUN --gt OUT/NAME`` scores it:

    OUT/NAME/off/X.off        the ground-truth mesh (geodesics are measured on it)
    OUT/NAME/corres/X.vts     its ground truth (same template samples as DATA's)
    OUT/NAME/points/X.*       the inputs, where they are point clouds
    OUT/NAME/meta.json        how it was made (units where they still hold)

Conditions (every one keeps the ground truth exact or to within a vertex spacing):

    clean       the meshes as they are
    merged      Poisson reconstruction of 30k surface samples (Open3D, depth 7): arms and
                legs that touch the body merge with it and the genus changes, as in real
                scans; re-meshed to the original vertex count; truth: the nearest vertex
    holes       six holes (balls of 4 % of the height) and one extremity (a ball of 10 %
                around the point farthest from the centre) with their faces removed; the
                vertices stay, unconnected, so the truth keeps its indices
    noisy       vertices moved by Gaussian noise of 0.5 % of the height
    points      the vertices as a point cloud, no normals, noise of 0.2 % of the height
    normals     the same with the true normals (.ply)
    outliers    `points` plus 2 % outliers anywhere in the (10 % larger) bounding box,
                appended after the vertices (and in the truth's mesh as loose vertices)
    points_2k   re-meshed by decimation to 2k vertices, those as a point cloud
    points_50k  subdivided and decimated to 50k vertices, those as a point cloud
    rotated     each mesh turned by a random rotation (uniform over SO(3)) and scaled by
                a random factor in [0.5, 2] about its centre (no units left)
    scan        all of a raw scan at once: screened Poisson (depth 8) of 200k surface
                samples with 0.1 % noise (touching limbs merge, small handles where the
                noise bridges folds: genus about 5-20), decimated to 25k vertices (above
                [maps] max_vertices, so refined on a subsample), six holes (balls of 3 %
                of the height, no extremity removed; vertices kept, unconnected), then
                turned and scaled as `rotated`; truth: the nearest vertex

With ``--fit`` every condition is then fitted (``gencorres fit``, OUT/runs/NAME) and
scored (``gencorres eval``); ``--zoomout`` adds ZoomOut from WKS on the mesh conditions
(benchmarks/run_baselines.py). A condition that refuses its input says so in the table
(its message), it does not stop the others. Written: OUT/conditions.md (the table) and
OUT/conditions.json.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script from a checkout
    sys.path.insert(0, str(ROOT))

from gencorres.dataset import gt_names, load_gt, read_meta  # noqa: E402
from gencorres.fsutil import write_json, write_text  # noqa: E402
from gencorres.geometry.mesh import vertex_normals  # noqa: E402
from gencorres.geometry.nearest import Nearest  # noqa: E402
from gencorres.io import write_off, write_ply, write_vts  # noqa: E402

CONDITIONS = ("clean", "merged", "holes", "noisy", "points", "normals", "outliers",
              "points_2k", "points_50k", "rotated", "scan")
POINT_CONDITIONS = {"points", "normals", "outliers", "points_2k", "points_50k"}


def _height(V: np.ndarray) -> float:
    return float(np.ptp(V, axis=0).max())


def _remesh_truth(V_old: np.ndarray, gt_old: np.ndarray, V_new: np.ndarray) -> np.ndarray:
    """Ground truth on a re-meshed surface: the new vertex nearest each old truth vertex."""
    idx, _ = Nearest(V_new)(V_old[gt_old])
    return idx


def _decimate(V, F, n_vertices: int):
    """Quadric decimation to about ``n_vertices`` vertices (2 faces a vertex)."""
    from gencorres.models.meshing import simplify

    return simplify(V, F, 2 * n_vertices)


def merged(V, F, rng):
    """Poisson reconstruction of surface samples: touching limbs merge (Open3D)."""
    from gencorres.models.meshing import poisson
    from gencorres.models.sampling import sample_mesh_surface

    P, N = sample_mesh_surface(V, F, 30000, rng)
    # depth from the samples' spacing (7 here), nothing trimmed: a density trim opened
    # hundreds of holes (1700 boundary edges a body at depth 8, trim 2 %), far from a scan
    Vm, Fm = poisson(P, N)
    return _decimate(Vm, Fm, len(V))


def scan_surface(V, F, rng, n_samples: int = 200000, n_vertices: int = 25000):
    """A raw scan's surface: screened Poisson at depth 8 of noisy surface samples (the noise
    0.1 % of the height, as a scanner's), decimated to about ``n_vertices`` vertices."""
    from gencorres.models.meshing import poisson
    from gencorres.models.sampling import sample_mesh_surface

    P, N = sample_mesh_surface(V, F, n_samples, rng)
    P = P + rng.normal(0.0, 0.001 * _height(V), P.shape)
    Vm, Fm = poisson(P, N, depth=8)
    return _decimate(Vm, Fm, n_vertices)


def holes(V, F, rng, n_holes: int = 6, radius: float = 0.04, extremity: bool = True):
    """Faces removed in ``n_holes`` small balls (``radius`` x the height) and around one
    extremity (a ball of 10 % around the vertex farthest from the centre); vertices kept."""
    h = _height(V)
    centres = [V[rng.integers(len(V))] for _ in range(n_holes)]
    radii = [radius * h] * n_holes
    if extremity:
        centres.append(V[np.argmax(np.linalg.norm(V - V.mean(0), axis=1))])
        radii.append(0.10 * h)
    gone = np.zeros(len(V), dtype=bool)
    for c, r in zip(centres, radii, strict=True):
        gone |= np.linalg.norm(V - c, axis=1) < r
    return F[~gone[F].any(axis=1)]


def random_rotation(rng) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.random(random_state=int(rng.integers(2**31))).as_matrix()


def make_condition(name: str, data: Path, out: Path, seed: int = 0) -> dict:
    """Write condition ``name`` of the collection ``data`` to ``out``; returns its meta."""
    names = gt_names(data)
    meshes, gt = load_gt(data, names)
    meta_in = read_meta(data) or {}
    units = meta_in.get("units")
    if out.exists():
        shutil.rmtree(out)
    made = {}
    for k, n in enumerate(names):
        rng = np.random.default_rng([seed, CONDITIONS.index(name), k])
        V, F = meshes[n]
        h = _height(V)
        g = gt[n]
        points = normals = None
        if name in ("merged", "scan"):
            V2, F2 = merged(V, F, rng) if name == "merged" else scan_surface(V, F, rng)
            g = _remesh_truth(V, g, V2)
            V, F = V2, F2
        elif name == "noisy":
            V = V + rng.normal(0.0, 0.005 * h, V.shape)
        elif name in ("points", "normals", "outliers"):
            points = V + rng.normal(0.0, 0.002 * h, V.shape)
            if name == "normals":
                normals = vertex_normals(V, F)
            if name == "outliers":
                lo, hi = V.min(0) - 0.05 * np.ptp(V, 0), V.max(0) + 0.05 * np.ptp(V, 0)
                extra = rng.uniform(lo, hi, (int(0.02 * len(V)), 3))
                points = np.vstack([points, extra])
        elif name in ("points_2k", "points_50k"):
            if name == "points_2k":
                V2, F2 = _decimate(V, F, 2000)
            else:
                import open3d as o3d

                m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(V),
                                              o3d.utility.Vector3iVector(F.astype(np.int32)))
                m = m.subdivide_midpoint(2)
                V2, F2 = _decimate(np.asarray(m.vertices), np.asarray(m.triangles), 50000)
            g = _remesh_truth(V, g, V2)
            V, F = V2, F2
            points = V + rng.normal(0.0, 0.002 * h, V.shape)
        if name in ("rotated", "scan"):
            R, s = random_rotation(rng), float(np.exp(rng.uniform(np.log(0.5), np.log(2.0))))
            c = V.mean(0)
            V = (V - c) @ R.T * s + c
            units = None
            made[n] = {"scale": round(s, 4)}
        F_in = F
        if name == "holes":
            F_in = holes(V, F, rng)
        elif name == "scan":
            F_in = holes(V, F, rng, radius=0.03, extremity=False)
        # the truth's mesh (geodesics); outliers are in it as loose vertices, so that the
        # map files keep one line per input point and a point mapped onto an outlier
        # counts as far off
        V_gt = np.vstack([V, points[len(V):]]) if name == "outliers" else V
        write_off(out / "off" / f"{n}.off", V_gt, F)
        write_vts(out / "corres" / f"{n}.vts", g)
        if points is not None:
            if normals is None:  # vertex-only: .xyz
                (out / "points").mkdir(parents=True, exist_ok=True)
                np.savetxt(out / "points" / f"{n}.xyz", points, fmt="%.6f")
            else:
                write_ply(out / "points" / f"{n}.ply", points, None, N=normals)
        elif name in ("holes", "scan"):
            write_off(out / "scans" / f"{n}.off", V, F_in)
    meta = {"condition": name, "source": str(data), "seed": seed, "shapes": len(names),
            "units": units, "per_shape": made}
    write_json(out / "meta.json", meta)
    return meta


def inputs_of(cond_dir: Path) -> Path:
    """Where a condition's inputs are: points/, scans/ (holes) or off/."""
    for sub in ("points", "scans", "off"):
        if (cond_dir / sub).is_dir():
            return cond_dir / sub
    raise FileNotFoundError(cond_dir)


def _run(cmd: list[str], log: Path) -> tuple[int, str]:
    with open(log, "w") as fh:
        rc = subprocess.call(cmd, stdout=fh, stderr=subprocess.STDOUT)
    text = log.read_text(errors="replace")
    last = [ln for ln in text.splitlines() if ln.strip() and "%|" not in ln]
    return rc, last[-1] if last else ""


def fit_and_score(name: str, cond: Path, runs: Path, args) -> dict:
    exe = [sys.executable, "-m", "gencorres"]
    run = runs / name
    fit = exe + ["fit", str(inputs_of(cond)), "--out", str(run), "--resume",
                 "--workers", str(args.workers)]
    if args.profile and not (run / "config.toml").is_file():
        fit += ["--profile", args.profile]
    if args.config:
        fit += ["--config", str(args.config)]
    t0 = time.perf_counter()
    rc, last = _run(fit, runs / f"{name}.fit.log")
    row = {"condition": name, "fit_minutes": round((time.perf_counter() - t0) / 60, 1)}
    if rc != 0:
        return {**row, "refused": last}
    rc, last = _run(exe + ["eval", str(run), "--gt", str(cond), "--pairs", "all"],
                    runs / f"{name}.eval.log")
    if rc != 0:
        return {**row, "refused": f"eval: {last}"}
    rep = json.loads((run / "eval" / "all_pairs" / "report.json").read_text())
    row.update(final=round(rep["mean_x100"], 2), final_median=round(rep["median_x100"], 2),
               generator=round(rep["generator"]["mean_x100"], 2),
               failed=len(json.loads((run / "report.json").read_text()).get("failed", {})))
    if args.zoomout and name not in POINT_CONDITIONS | {"holes", "scan"}:  # off/ is whole
        zo = runs / f"{name}.zoomout"
        rc, last = _run([sys.executable, str(ROOT / "benchmarks" / "run_baselines.py"),
                         str(cond), "--out", str(zo), "--methods", "zoomout", "--shapes",
                         "all", "--pairs", "190"], runs / f"{name}.zoomout.log")
        if rc == 0:
            res = json.loads((zo / "baselines.json").read_text())
            row["zoomout"] = round(res["methods"]["zoomout"]["summary"]["mean_x100"], 2)
    return row


def table(rows: list[dict]) -> str:
    lines = ["| condition | generator's maps | final maps | final median | ZoomOut (WKS) | "
             "fits failed | fit minutes | note |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['condition']} | {r.get('generator', '')} | {r.get('final', '')} | "
                     f"{r.get('final_median', '')} | {r.get('zoomout', '')} | "
                     f"{r.get('failed', '')} | {r.get('fit_minutes', '')} | "
                     f"{r.get('refused', '')} |")
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("data", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--conditions", default="all")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--fit", action="store_true")
    ap.add_argument("--profile", default="quick")
    ap.add_argument("--config", type=Path, default=None)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--zoomout", action="store_true")
    args = ap.parse_args(argv)
    names = CONDITIONS if args.conditions == "all" else args.conditions.split(",")
    unknown = [n for n in names if n not in CONDITIONS]
    if unknown:
        ap.error(f"unknown conditions {unknown}; choose from {', '.join(CONDITIONS)}")
    rows = []
    for name in names:
        t0 = time.perf_counter()
        make_condition(name, args.data, args.out / name, args.seed)
        print(f"{name}: made in {time.perf_counter() - t0:.1f} s", flush=True)
        if args.fit:
            (args.out / "runs").mkdir(parents=True, exist_ok=True)
            rows.append(fit_and_score(name, args.out / name, args.out / "runs", args))
            print(rows[-1], flush=True)
            write_text(args.out / "conditions.md", table(rows))
            write_json(args.out / "conditions.json", rows)


if __name__ == "__main__":
    main()
