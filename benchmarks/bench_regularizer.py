"""Cost of one r_geo + r_cyc evaluation (value and gradient): ours (sparse KKT + adjoint)
against the paper's dense formula, at n of about 500, 1000 and 2000 vertices.

    python benchmarks/bench_regularizer.py [--sizes 500,1000,2000] [--latent 64] [--out F.md]

Timed: from C and F to the decoder's gradient (the solve, its backward and the double
backprop); building L_bar and the first-order jacobians is shared and not timed. One torch
thread. Each (method, n) runs in a fresh process so that its peak memory (max RSS) is its own. The
mesh is an anny body simplified to n vertices when anny is installed, else a sphere; C and
F come from a random MLP decoder through autograd, as in training."""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def mesh_with(n: int):
    import fast_simplification
    import numpy as np

    try:
        sys.path.insert(0, str(ROOT))
        from gencorres.synth import BodyModel

        body = BodyModel(n_samples=10)
        V, F = body.V_rest, body.F
        V = (V - V.mean(0)) / np.abs(V).max()
    except Exception:  # noqa: BLE001 - anny missing: a sphere will do
        import open3d as o3d

        m = o3d.geometry.TriangleMesh.create_sphere(0.6, 60)
        V, F = np.asarray(m.vertices), np.asarray(m.triangles)
    P, Fd = fast_simplification.simplify(V.astype(np.float32), F.astype(np.int32),
                                         target_count=2 * n)
    return P.astype(np.float64), Fd.astype(np.int64)


def one(method: str, mesh_file: str, latent: int) -> dict:
    import numpy as np
    import torch

    from gencorres.models.implicit import ImplicitDecoder
    from gencorres.models.regularizers import (
        InducedSystem,
        deformation_hessian,
        dense_reference,
        implicit_jacobians,
        r_cyc,
        r_geo,
    )

    torch.set_num_threads(1)  # one core: no oversubscription when the machine is shared
    torch.manual_seed(0)
    with np.load(mesh_file) as m:
        g, F = m["V"], m["F"]
    dec = ImplicitDecoder(latent, 128, 4).double()
    for p in dec.parameters():  # away from the latent-free initialization
        p.data += 0.05 * torch.randn_like(p)
    z = torch.randn(latent, dtype=torch.float64) * 0.3
    gt = torch.as_tensor(g)
    eps = 1e-3
    e0 = torch.zeros(latent, dtype=torch.float64)
    e0[0] = 1.0
    Lb = deformation_hessian(g, F)  # shared by both methods, not timed
    nrm, Fz = implicit_jacobians(dec, gt, z)
    nrm1, Fz1 = implicit_jacobians(dec, gt, z + eps * e0)
    t0 = time.perf_counter()
    if method == "ours":
        system = InducedSystem(Lb)
        geo = r_geo(nrm, Fz, system)
        cyc = r_cyc(nrm, Fz, nrm1, Fz1, system, eps)
    else:
        Lbd = Lb.toarray()
        G0, E = dense_reference(nrm, Fz, Lbd)
        G1, _ = dense_reference(nrm1, Fz1, Lbd)
        geo = torch.trace(E)
        cyc = ((G1 - G0) ** 2).sum() / eps ** 2
    (geo + 1e-4 * cyc).backward()  # includes the double backprop into the decoder
    seconds = time.perf_counter() - t0
    grad = torch.cat([p.grad.reshape(-1) for p in dec.parameters() if p.grad is not None])
    return {"method": method, "n": int(len(g)), "seconds": seconds, "r_geo": float(geo),
            "r_cyc": float(cyc), "grad_norm": float(grad.norm()),
            "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "grad": grad[:50].tolist()}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="500,1000,2000")
    ap.add_argument("--latent", type=int, default=64)
    ap.add_argument("--out", default=None, help="markdown table file")
    ap.add_argument("--one", nargs=2, metavar=("METHOD", "MESH"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        sys.path.insert(0, str(ROOT))
        print(json.dumps(one(args.one[0], args.one[1], args.latent)))
        return
    import tempfile

    import numpy as np

    rows = []
    tmpdir = Path(tempfile.mkdtemp(prefix="bench_reg_"))
    for n in [int(s) for s in args.sizes.split(",")]:
        V, F = mesh_with(n)
        mesh_file = tmpdir / f"mesh_{n}.npz"
        np.savez(mesh_file, V=V, F=F)
        res = {}
        for method in ("ours", "dense"):
            out = subprocess.run([sys.executable, __file__, "--one", method, str(mesh_file),
                                  "--latent", str(args.latent)], capture_output=True,
                                 text=True, check=True)
            res[method] = json.loads(out.stdout.strip().splitlines()[-1])
        o, d = res["ours"], res["dense"]
        rel_val = abs(o["r_geo"] - d["r_geo"]) / abs(d["r_geo"])
        rel_cyc = abs(o["r_cyc"] - d["r_cyc"]) / abs(d["r_cyc"])
        rel_grad = float(np.abs(np.array(o["grad"]) - np.array(d["grad"])).max()
                         / np.abs(np.array(d["grad"])).max())
        rows.append(f"| {o['n']} | {o['seconds']:.3f} | {d['seconds']:.3f} | "
                    f"{d['seconds'] / o['seconds']:.1f}x | {o['peak_mb']:.0f} | "
                    f"{d['peak_mb']:.0f} | {rel_val:.1e} / {rel_cyc:.1e} / {rel_grad:.1e} |")
        print(rows[-1], flush=True)
    table = ("| n vertices | ours s | dense s | speed-up | ours peak MB | dense peak MB | "
             "rel. diff r_geo / r_cyc / grad |\n|---|---|---|---|---|---|---|\n"
             + "\n".join(rows) + "\n")
    print(table)
    if args.out:
        Path(args.out).write_text(table)


if __name__ == "__main__":
    main()
