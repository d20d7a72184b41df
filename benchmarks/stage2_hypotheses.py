"""Stage II's hypotheses measured against ground truth: for every input of a run whose stage I
is trained, each hypothesis of `stage2.carry` (path, direct, turn1, turn2), its score (no
ground truth), its geodesic distortion, and the true error of the map template -> input that
it gives; which one the score keeps, and which one the truth would have kept.

    python benchmarks/stage2_hypotheses.py RUN DATA [--out FILE.csv] [--shapes A,B] [--as-run]

``--as-run``: the hypotheses the run itself tried (its [stage2] hypotheses mode, "doubt"
by default) instead of all of them; each kept fit's rivals (`stage2.rivals`: how much
worse each other hypothesis scored, how far its fit lies) are printed as the quality test
reads them.

DATA is the FAUST_r-layout set the run was made from (corres/NAME.vts). The template must
be one of the inputs (the default medoid template is). Errors x100 as `eval` reports them
(geodesic / sqrt(area))."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def main():
    from gencorres import config as config_mod
    from gencorres.geometry.geodesic import geodesic_rows
    from gencorres.geometry.mesh import surface_area
    from gencorres.geometry.nearest import Nearest
    from gencorres.io import read_shape, read_vts
    from gencorres.run import Run
    from gencorres.stage1 import load_model
    from gencorres.stage2 import carry, normals_estimated, target_of

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("data", type=Path)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--shapes", default=None)
    ap.add_argument("--as-run", action="store_true")
    args = ap.parse_args()
    run = Run(args.run)
    cfg = config_mod.for_run(run)["stage2"]
    if not args.as_run:
        cfg = dict(cfg, hypotheses="always")
    model, names, mu, _, dev = load_model(run, "cpu")
    norms = run.normalizations()
    with np.load(run.stage(2) / "template.npz") as t:
        V, F, z_t = t["V"], t["F"], t["z"]
    tname = json.loads((run.stage(2) / "template.json").read_text())["source"]
    gt_t = read_vts(args.data / "corres" / f"{tname}.vts")
    t_entry = next(e for e in run.inputs()["shapes"] if e["name"] == tname)
    t_shape = read_shape(t_entry["source"], tname)
    if t_shape.F is None or len(t_shape.V) != len(V):  # a Poisson or simplified template:
        gt_t = Nearest(V)(norms[tname].to_unit(t_shape.V[gt_t]))[0]  # its vertex at each sample
    rows = ["shape,hypothesis,score,geodesic,residual,coverage,distortion,gt_error,kept,oracle"]
    chosen_err, oracle_err, counts = [], [], {}
    todo = [n for n in names if n != tname]
    if args.shapes:
        todo = [n for n in todo if n in args.shapes.split(",")]
    for n in todo:
        entry = next(e for e in run.inputs()["shapes"] if e["name"] == n)
        shape = read_shape(entry["source"], n)
        target = target_of(shape, norms[n])
        _, _, info = carry(model, dev, V, F, V, z_t, mu[names.index(n)], target, cfg, shape.F,
                           unoriented=normals_estimated(shape))  # as stage II fits it
        gt = read_vts(args.data / "corres" / f"{n}.vts")
        P, PF = target[0], shape.F
        if PF is None:  # a point cloud: geodesics on the truth's mesh (same vertex order),
            # every point of it (the target leaves a cloud's strays out)
            P, PF = norms[n].to_unit(shape.V), read_shape(args.data / "off" / f"{n}.off").F
        D = geodesic_rows(P, PF, gt) / np.sqrt(surface_area(P, PF))  # (K, n_S)
        near = Nearest(P)
        errs = {}
        for k, fit in info["fits"].items():
            T = near(fit.V)[0]  # template vertex -> input vertex
            errs[k] = 100 * float(D[np.arange(len(gt)), T[gt_t]].mean())
        oracle = min(errs, key=errs.get)
        kept = info["hypothesis"]
        counts[kept] = counts.get(kept, 0) + 1
        chosen_err.append(errs[kept])
        oracle_err.append(errs[oracle])
        for k, fit in info["fits"].items():
            rows.append(f"{n},{k},{info['scores'][k]:.4f},{info['geodesics'][k]:.4f},"
                        f"{fit.residual:.5f},{fit.coverage:.3f},{fit.distortion:.4f},"
                        f"{errs[k]:.2f},{int(k == kept)},{int(k == oracle)}")
        print(f"{n}: kept {kept} {errs[kept]:.2f} (oracle {oracle} {errs[oracle]:.2f}); " +
              ", ".join(f"{k} {errs[k]:.1f}/{info['geodesics'][k]:.3f}/{info['scores'][k]:.3f}"
                        for k in info["fits"]) + "; rivals: " +
              ", ".join(f"{c['hypothesis']} {100 * c['margin']:.1f} % / {c['apart']:.3f}"
                        for c in info["rivals"]), flush=True)
    print(f"kept: mean {np.mean(chosen_err):.2f}; oracle: mean {np.mean(oracle_err):.2f}; "
          f"hypotheses kept: {counts}")
    if args.out:
        args.out.write_text("\n".join(rows) + "\n")


if __name__ == "__main__":
    main()
