"""How far the ZoomOut refinement can take a map: the truth itself, ZoomOut started from
the truth, and a run's generator and final maps, on the same pairs.

    python benchmarks/refine_floor.py DATA EVAL_DIR [--pairs 0-1,2-3] [--k 150]

DATA is a FAUST_r-layout set (off/, corres/); EVAL_DIR an `eval` report folder of a run
of it (EVAL_DIR/maps/Y__X.txt, EVAL_DIR/generator/maps/Y__X.txt: the final and the
generator's maps). ``--pairs``: input indices (sorted names), default six disjoint pairs
and two more. Prints the mean geodesic error x100 per map set and per pair:

    truth              the map the ground truth implies (its own floor: vertex sampling)
    truth_zo_k100      the truth projected once onto 100 eigenfunctions and back
    truth_zo_30_100    ZoomOut from the truth, 30 -> 100 (the refinement's fixed point)
    generator, final   the run's maps
    generator_zo_5_100, generator_zo_30_100, generator_zo_50_150   ZoomOut from the
                       generator's map at those basis sizes
    final_smooth_w3    ten ZoomOut steps at k = 100 from the final maps whose
                       nearest-neighbour step also matches the map's band-limited image
                       in B's coordinates (spectral.zoomout_smooth; `eval` applies it at
                       k_final since 2026-12-21: docs/benchmarks.md)

Measured on the hard set (docs/benchmarks.md, "What sets the final error"): the final maps
score what ZoomOut from the truth scores, so on meshes the refinement, not the start, sets
the final error."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def main():
    from gencorres.eval.protocol import ground_truth_map, score_pairs
    from gencorres.geometry.mesh import surface_area
    from gencorres.io import read_map, read_shape, read_vts
    from gencorres.registration import spectral

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", type=Path)
    ap.add_argument("eval_dir", type=Path)
    ap.add_argument("--pairs", default="0-1,2-3,4-5,6-7,8-9,10-11,1-6,3-9")
    ap.add_argument("--k", type=int, default=150, help="basis size computed per shape")
    args = ap.parse_args()
    names = sorted(p.stem for p in (args.data / "off").glob("*.off"))
    pairs = []
    for item in args.pairs.split(","):
        i, j = sorted(int(x) for x in item.split("-"))
        pairs.append((names[i], names[j]))
    used = sorted({n for p in pairs for n in p})
    shapes = {n: read_shape(args.data / "off" / f"{n}.off") for n in used}
    meshes = {n: (s.V, s.F) for n, s in shapes.items()}
    gt = {n: read_vts(args.data / "corres" / f"{n}.vts") for n in used}
    B = {n: spectral.basis(*meshes[n], args.k) for n in used}
    S = spectral.schedule
    maps = {}
    for a, b in pairs:
        T = ground_truth_map(gt[a], gt[b], meshes[a][0])
        G = read_map(args.eval_dir / "generator" / "maps" / f"{a}__{b}.txt")
        final = read_map(args.eval_dir / "maps" / f"{a}__{b}.txt")
        U_b = meshes[b][0] / np.sqrt(surface_area(*meshes[b]))
        sets = {
            "truth": T,
            "truth_zo_k100": spectral.zoomout(B[a], B[b], T, [100]),
            "truth_zo_30_100": spectral.zoomout(B[a], B[b], T, S(30, 30, 100, 5)),
            "generator": G,
            "final": final,
            "generator_zo_5_100": spectral.zoomout(B[a], B[b], G, S(5, 20, 100, 5)),
            "generator_zo_30_100": spectral.zoomout(B[a], B[b], G, S(30, 30, 100, 5)),
            "generator_zo_50_150": spectral.zoomout(B[a], B[b], G, S(50, 50, 150, 5)),
            "final_smooth_w3": spectral.zoomout_smooth(B[a], B[b], U_b, final, 3.0, 100),
        }
        maps.update({(a, b, tag): m for tag, m in sets.items()})
    err = score_pairs(meshes, gt, maps)
    for tag in dict.fromkeys(k[2] for k in maps):
        per = [100 * float(np.nanmean(err[(a, b, tag)]["err"])) for a, b in pairs]
        print(f"{tag:22s} {np.mean(per):6.3f}   " + " ".join(f"{x:.2f}" for x in per))


if __name__ == "__main__":
    main()
