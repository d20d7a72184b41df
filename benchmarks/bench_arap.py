"""Stage II's core, ARAP ICP (registration/arap.arap_icp), with the factorization of its
linear systems as it was (SuperLU's default COLAMD ordering, for unsymmetric matrices)
and as it is (registration/arap.factorize: minimum degree on A^T + A, pivots on the
diagonal, as for the SPD systems these are), measured in the same run.

Two synthetic bodies (synth's body model, offline): the first, decimated to --vertices,
is fitted onto the second. One thread (what `gencorres --threads 1` and stage II's
workers give each process on a 2-core machine).

    python benchmarks/bench_arap.py [--vertices 6000] [--repeat 2] [--poses hard]

Prints the seconds of each fit (the best of --repeat), their ratio, the factors' fill,
and both fits' mean distance from the truth (the template's ground-truth samples against
the target's), so that the faster fit is seen to be as good.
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
    ap.add_argument("--vertices", type=int, default=6000)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--poses", default="mild", choices=["mild", "hard"])
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    import scipy.sparse.linalg as spla

    from benchmarks.timing import best_of
    from gencorres.geometry.mesh import surface_area, vertex_normals
    from gencorres.registration import arap
    from gencorres.synth import BodyModel, make_shape
    from gencorres.training import limit_threads

    limit_threads(1)
    body = BodyModel()
    A = make_shape(body, args.seed, 0, args.vertices, poses=args.poses)
    B = make_shape(body, args.seed, 1, args.vertices, poses=args.poses)
    N_B = vertex_normals(B["V"], B["F"])
    scale = np.sqrt(surface_area(B["V"], B["F"]))
    fill = {}
    new = arap.factorize

    def colamd(M):
        lu = spla.splu(M)
        fill.setdefault("colamd", lu.L.nnz + lu.U.nnz)
        return lu

    def symmetric(M):
        lu = new(M)
        fill.setdefault("symmetric", lu.L.nnz + lu.U.nnz)
        return lu

    results = {}
    for label, factor in (("colamd (before)", colamd), ("symmetric (now)", symmetric)):
        arap.factorize = factor
        best, res = best_of(args.repeat, arap.arap_icp, A["V"], A["F"], B["V"], N_B)
        err = np.linalg.norm(res.V[A["vts"]] - B["V"][B["vts"]], axis=1).mean() / scale
        results[label] = (best, res, err)
    arap.factorize = new
    print(f"template {len(A['V'])} vertices onto {len(B['V'])}, {args.poses} poses, 1 thread")
    for label, (t, res, err) in results.items():
        key = label.split()[0]
        print(f"  {label:17s} {t:6.2f} s  fill {fill[key]:>9d}  residual {res.residual:.5f}  "
              f"iterations {len(res.history)}  from the truth {err:.4f} sqrt(area)")
    (t0, r0, _), (t1, r1, _) = results.values()
    print(f"  ratio {t0 / t1:.2f}x; largest vertex difference "
          f"{np.abs(r0.V - r1.V).max() / scale:.2e} sqrt(area)")


if __name__ == "__main__":
    main()
