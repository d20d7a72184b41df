"""Stage I quality of finished runs: reconstruction Chamfer of the training shapes, and the
ARAP/ACAP energy of the induced deformations between consecutive shapes on latent lines.

    python benchmarks/bench_stage1.py RUN [RUN ...] [--pairs 10] [--steps 10] [--out F.md]

For each run: the Chamfer of its stage I report (% of each shape's height), then for
``pairs`` random pairs of training shapes (the same pairs for every run) the latent line
z_0 .. z_T is decoded (marching cubes, simplified to 2000 faces) and the induced
displacement d = -G (z_{k+1} - z_k) of mesh k (``Eq:Displacement:Defn``) is scored by its
ARAP and ACAP energies per unit squared motion, d^T L d / |d|^2 (lower: more rigid / more
conformal), with the mesh's mean edge length squared as the unit. Also counted: latents on
the lines with no surface, and meshes with more than one component (blobs).

Lost limbs: a limb that thins out or vanishes mid-line (the linear blend of two signed
distances does that to a leg that moves) shows as missing surface. For each line, the area
of mesh k's largest component is compared with the linear interpolation of the end shapes'
areas, deficit_k = 1 - A_k / ((1 - t_k) A_0 + t_k A_T); reported are the mean over lines of
the line's largest deficit, and the number of lines whose largest deficit exceeds 10 %."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def line_energies(run_dir: Path, pairs: list, steps: int, grid: int) -> dict:
    import torch

    from gencorres.geometry.mesh import largest_component, surface_area, unique_edges
    from gencorres.models.meshing import extract_surface, simplify
    from gencorres.models.regularizers import (
        InducedSystem,
        acap_hessian,
        arap_hessian,
        decoder_as_numpy,
        implicit_jacobians,
        induced,
    )
    from gencorres.run import Run
    from gencorres.stage1 import load_model

    model, names, mu, c, dev = load_model(Run(run_dir), "cpu")
    e_arap, e_acap, empty, blobs, total, deficits = [], [], 0, 0, 0, []
    for a, b in pairs:
        ts = np.linspace(0, 1, steps + 1)
        zs = [(1 - t) * mu[a] + t * mu[b] for t in ts]
        areas = np.full(steps + 1, np.nan)  # area of the largest component along the line
        for k in range(steps + 1):
            total += k < steps
            z = torch.as_tensor(zs[k], dtype=torch.float32)
            raw = extract_surface(decoder_as_numpy(model.decoder, z), resolution=grid,
                                  keep_largest=False)
            if raw is None:
                empty += k < steps
                areas[k] = 0.0
                continue
            big = largest_component(*raw)
            if len(big[0]) < len(raw[0]) and k < steps:  # more than one component
                blobs += 1
            areas[k] = surface_area(big[0], big[1])
            if k == steps:
                continue
            g, F = simplify(big[0], big[1], 2000)
            La, Lc = arap_hessian(g, F), acap_hessian(g, F)
            system = InducedSystem(10.0 * La + Lc)
            nrm, Fz = implicit_jacobians(model.decoder, torch.as_tensor(g, dtype=torch.float32),
                                         z, create_graph=False)
            dz = torch.as_tensor(zs[k + 1] - zs[k], dtype=torch.float32)[:, None]
            _, G = induced(nrm.double(), (Fz @ dz).double(), system)
            d = -G[:, :, 0].numpy().reshape(-1)  # (3n,)
            E = unique_edges(F)
            h2 = np.mean(np.sum((g[E[:, 0]] - g[E[:, 1]]) ** 2, axis=1))
            norm = (d @ d) * h2
            e_arap.append(d @ (La @ d) / norm)
            e_acap.append(d @ (Lc @ d) / norm)
        deficit = 1 - areas[1:-1] / ((1 - ts) * areas[0] + ts * areas[-1])[1:-1]  # (steps-1,)
        worst = int(np.argmax(deficit))
        deficits.append(float(deficit[worst]))
        print(f"  {names[a]} -> {names[b]}: largest area deficit {100 * deficits[-1]:.1f} % "
              f"(t = {ts[1 + worst]:.2f})", flush=True)
    return {"deficit_mean": float(np.mean(deficits)),
            "deficit_over_10": int(np.sum(np.array(deficits) > 0.1)),
            "arap": float(np.mean(e_arap)) if e_arap else None,
            "acap": float(np.mean(e_acap)) if e_acap else None,
            "no_surface": empty, "multi_component": blobs, "meshes": total}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--pairs", type=int, default=10)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--grid", type=int, default=64)  # the output grid of stage I
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    rows = []
    n_shapes = None
    for run in args.runs:
        rep = json.loads((run / "stage1" / "report.json").read_text())
        n_shapes = n_shapes or rep["shapes"]
        rng = np.random.default_rng(args.seed)
        pairs = [tuple(rng.choice(rep["shapes"], 2, replace=False)) for _ in range(args.pairs)]
        e = line_energies(run, pairs, args.steps, args.grid)
        c = rep["config"]
        label = ("with r_geo + r_cyc" if c["geo"] and c["cycle"] else
                 "r_geo only" if c["geo"] else "r_cyc only" if c["cycle"] else "no regularizer")
        if c.get("arap_only"):
            label += " (ARAP only)"
        rows.append(f"| {run.name} | {label} | {rep['mean_chamfer_pct_height']:.2f} | "
                    f"{rep['max_chamfer_pct_height']:.2f} | {e['arap']:.3f} | {e['acap']:.3f} | "
                    f"{e['no_surface']} / {e['multi_component']} of {e['meshes']} | "
                    f"{100 * e['deficit_mean']:.1f} | {e['deficit_over_10']} of {len(pairs)} | "
                    f"{rep['train_seconds'] / 60:.1f} |")
        print(rows[-1], flush=True)
    table = ("| run | regularizers | Chamfer mean % height | max | ARAP energy / motion | "
             "ACAP energy / motion | empty / multi-component | area deficit % | lines > 10 % | "
             "train min |\n"
             "|---|---|---|---|---|---|---|---|---|---|\n" + "\n".join(rows) + "\n")
    print(table)
    if args.out:
        args.out.write_text(table)


if __name__ == "__main__":
    main()
