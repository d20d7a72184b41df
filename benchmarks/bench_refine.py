"""The map refinement's cost at two final basis sizes, measured in the same run: for one
pair of synthetic bodies, the Laplacian bases of both shapes and the refinement's two
ZoomOut candidates (``[maps] k_init = "5,15"``, steps of 1 to ``k_fine`` = 20, of 5 to
100, of 10 above: ``spectral.schedule``) up to ``[maps] k_final`` = 100 (the value before
2026-12-21) and 150 (the default since),
started from the ground-truth map with a fifth of its vertices sent to random ones (a
start that needs repairing, as the generator's maps do). One thread (what `gencorres
--threads 1` gives each process on a 2-core machine).

    python benchmarks/bench_refine.py [--vertices 5000] [--repeat 2] [--poses hard]
                                      [--k 100,150]

Prints, per final basis size, the seconds of the two bases and of the two candidates
(the best of --repeat) and each candidate's mean geodesic error x100 against the truth,
so that the slower setting is seen to be the more accurate one. `eval` and `match` spend
most of a pair's time here (the geodesic choice between the candidates and the
consensus are the same at either size).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--vertices", type=int, default=5000)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--poses", default="hard", choices=["mild", "hard"])
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--k", default="100,150", help="final basis sizes to compare")
    args = ap.parse_args()

    from benchmarks.timing import best_of
    from gencorres.eval.protocol import ground_truth_map, score_pairs
    from gencorres.registration import spectral
    from gencorres.synth import BodyModel, make_shape
    from gencorres.training import limit_threads

    limit_threads(1)
    body = BodyModel()
    A = make_shape(body, args.seed, 0, args.vertices, poses=args.poses)
    B = make_shape(body, args.seed, 1, args.vertices, poses=args.poses)
    meshes = {"A": (A["V"], A["F"]), "B": (B["V"], B["F"])}
    gt = {"A": A["vts"], "B": B["vts"]}
    T = ground_truth_map(A["vts"], B["vts"], A["V"])  # (n_A,)
    rng = np.random.default_rng(0)
    T0 = T.copy()
    wrong = rng.random(len(T0)) < 0.2
    T0[wrong] = rng.integers(0, len(B["V"]), int(wrong.sum()))

    maps, rows = {}, []
    for k in (int(x) for x in args.k.split(",")):
        t_basis, (bA, bB) = best_of(args.repeat, lambda k=k: (spectral.basis(*meshes["A"], k),
                                              spectral.basis(*meshes["B"], k)))
        ks = [spectral.schedule(k0, 20, k, 5) for k0 in (5, 15)]
        t_zo, cands = best_of(args.repeat, lambda bA=bA, bB=bB, ks=ks: [
            spectral.zoomout(bA, bB, T0, s) for s in ks])
        for j, Tc in enumerate(cands):
            maps[("A", "B", f"k{k}_c{j}")] = Tc
        rows.append((k, t_basis, t_zo))
    maps[("A", "B", "start")] = T0
    err = score_pairs(meshes, gt, maps)
    e = {key[2]: 100 * float(np.nanmean(v["err"])) for key, v in err.items()}
    print(f"start map: {e['start']:.2f} x100 ({int(wrong.sum())} of {len(T0)} vertices "
          "sent to random ones)")
    base = rows[0]
    for k, t_basis, t_zo in rows:
        print(f"k_final {k}: bases {t_basis:.2f} s, two ZoomOut candidates {t_zo:.2f} s "
              f"({(t_basis + t_zo) / (base[1] + base[2]):.2f}x k_final {base[0]}); "
              f"candidates' error {e[f'k{k}_c0']:.2f} / {e[f'k{k}_c1']:.2f} x100")


if __name__ == "__main__":
    main()
