"""Stage II's core on a shared machine: ``--jobs`` processes at once (two fits, or stage
II's parallel workers, on the same cores), each fitting a template by ARAP ICP
(registration/arap.arap_icp: Procrustes SVDs, sparse solves, CG's dots and norms) onto a
deformed copy of it, once with the thread pools as they come (torch's, numpy's and scipy's
OpenBLAS: one thread a core each) and once with each process held to its share of the
cores (training.limit_threads, what `gencorres --threads` and stage II's workers do).

    python benchmarks/bench_threads.py [--jobs 2] [--vertices 5000] [--repeat 2]

Prints the wall seconds of each setting (all jobs started together, the slowest counted),
their ratio, and that both settings give the same fit.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def problem(vertices: int):
    """A UV sphere of about ``vertices`` vertices (V, F) and its target: the sphere
    stretched and bent (points, normals)."""
    import numpy as np
    import open3d as o3d

    res = max(8, int(round((vertices / 2) ** 0.5)))
    m = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=res)
    V, F = np.asarray(m.vertices).copy(), np.asarray(m.triangles).astype(np.int64)
    x, y, z = V.T
    W = np.stack([1.6 * x + 0.3 * z ** 2, 0.8 * y, 0.6 * z + 0.2 * np.sin(2 * x)], 1)
    t = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(W), m.triangles)
    t.compute_vertex_normals()
    return V, F, W, np.asarray(t.vertex_normals)


def job(args):
    vertices, share, q = args
    if share:
        from gencorres.training import limit_threads

        limit_threads(share)
    import numpy as np

    from gencorres.registration.arap import arap_icp

    V, F, P, N = problem(vertices)
    q.get()  # every job starts together
    t0 = time.perf_counter()
    r = arap_icp(V, F, P, N)
    return time.perf_counter() - t0, float(np.abs(r.V).sum())


def measure(jobs: int, vertices: int, share: int | None) -> tuple[float, list]:
    ctx = mp.get_context("spawn")
    with ctx.Manager() as man:
        q = man.Queue()
        with ctx.Pool(jobs) as pool:
            res = pool.map_async(job, [(vertices, share, q)] * jobs)
            time.sleep(3.0)  # the workers import and build their problem, then wait
            for _ in range(jobs):
                q.put(1)
            out = res.get()
    return max(t for t, _ in out), [s for _, s in out]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--vertices", type=int, default=5000)
    ap.add_argument("--repeat", type=int, default=2)
    a = ap.parse_args(argv)
    cores = os.cpu_count() or 1
    share = max(1, cores // a.jobs)
    print(f"{a.jobs} jobs at once on {cores} cores, ARAP ICP of a {a.vertices}-vertex mesh")
    best = {}
    sums = {}
    for _ in range(a.repeat):
        for label, s in (("pools as they come", None), (f"{share} thread(s) a job", share)):
            t, sm = measure(a.jobs, a.vertices, s)
            best[label] = min(best.get(label, float("inf")), t)
            sums[label] = sm
    for label, t in best.items():
        print(f"  {label:24s} {t:8.2f} s")
    free, held = best.values()
    same = all(abs(x - y) <= 1e-6 * abs(x) for x, y in zip(*sums.values(), strict=True))
    print(f"  ratio {free / held:.2f}x; the same fits: {same}")


if __name__ == "__main__":
    main()
