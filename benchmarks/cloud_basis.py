"""Where a point cloud's refinement basis could gain: ZoomOut from the truth (and from a
run's generator maps) in the cloud's own Laplacian basis, in its Poisson mesh's, and in
its Laplacian with the bridges cut (edges that join points lying far apart on the body).

    python benchmarks/cloud_basis.py COND [--pairs 0-1,2-3] [--k 150] [--ratio 3]
        [--run RUN --eval EVAL_DIR]

COND is a point-cloud condition of ``benchmarks/conditions.py`` (COND/off, COND/corres,
COND/points: the clouds are the truth meshes' vertices, so the truth's geodesics are the
body's). Bridges: a Laplacian edge (i, j) whose ends lie more than ``ratio`` x |p_i - p_j|
apart on the true surface, and more than 0.05 sqrt(area) (``truecut``, an oracle); the
same test on the shape's generated mesh (RUN/shapes/NAME.ply, the points at their nearest
vertices: ``fitcut``, with ``--run``); both ends' estimated normals within 45 degrees of
the edge (``normalcut``). With ``--eval`` (an `eval` folder of RUN: maps/, generator/maps/)
ZoomOut also starts from the generator's maps (15 -> k), as `eval` refines. The bases are
solved on every point (`spectral.basis` leaves a cloud's strays out): use it on clouds
without outliers (`points`, `normals`, the point counts). Prints the mean
geodesic error x100 per map set and per pair. Measured in docs/benchmarks.md, "Point
clouds: what the refinement's basis could gain": on hard12's 5k clouds 3.09 (own basis),
7.28 (Poisson mesh), 2.78 (oracle cut), 3.57 (normals), 4.05 (generated meshes).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script from a checkout
    sys.path.insert(0, str(ROOT))


def cut(L, drop: np.ndarray, i: np.ndarray, j: np.ndarray):
    """The stiffness L (n, n) (off-diagonals negative) without the edges (i[drop],
    j[drop]) (i < j), its diagonal made the rows' sums again. -> csr (n, n)."""
    import scipy.sparse as sp

    if not drop.any():
        return L
    W = sp.coo_matrix((np.asarray(L[i[drop], j[drop]]).ravel(), (i[drop], j[drop])),
                      shape=L.shape)
    L2 = (L - W - W.T).tocsr()
    return (L2 - sp.diags(np.asarray(L2.sum(axis=1)).ravel())).tocsr()


def far_on(V, F, pts_at: np.ndarray, i, j, ratio: float, length: np.ndarray) -> np.ndarray:
    """Edges (i, j) whose ends (at the mesh vertices ``pts_at``) lie more than ratio x their
    ``length`` apart on the mesh (V, F), and more than 0.05 sqrt(area). -> (e,) bool."""
    from gencorres.geometry.geodesic import geodesic_rows
    from gencorres.geometry.mesh import surface_area

    used = np.unique(pts_at[i])
    row = -np.ones(len(V), dtype=np.int64)
    row[used] = np.arange(len(used))
    G = geodesic_rows(V, F, used)  # (u, n_V)
    d = G[row[pts_at[i]], pts_at[j]]  # (e,)
    return (d > ratio * length) & (d > 0.05 * np.sqrt(surface_area(V, F)))


def main():
    import scipy.sparse as sp

    from gencorres.eval.protocol import ground_truth_map, score_pairs
    from gencorres.geometry.mesh import surface_area
    from gencorres.geometry.nearest import Nearest
    from gencorres.io import estimate_normals, read_map, read_shape, read_vts
    from gencorres.models.meshing import cloud_mesh
    from gencorres.registration import spectral

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cond", type=Path)
    ap.add_argument("--pairs", default="0-1,2-3,4-5,6-7,8-9,10-11,1-6,3-9")
    ap.add_argument("--k", type=int, default=150)
    ap.add_argument("--ratio", type=float, default=3.0)
    ap.add_argument("--run", type=Path)
    ap.add_argument("--eval", type=Path, dest="eval_dir")
    args = ap.parse_args()
    names = sorted(p.stem for p in (args.cond / "off").glob("*.off"))
    pairs = []
    for item in args.pairs.split(","):
        a, b = (int(x) for x in item.split("-"))
        pairs.append((names[a], names[b]))
    used = sorted({n for p in pairs for n in p})
    truth = {n: read_shape(args.cond / "off" / f"{n}.off") for n in used}
    meshes = {n: (s.V, s.F) for n, s in truth.items()}
    gt = {n: read_vts(args.cond / "corres" / f"{n}.vts") for n in used}
    P = {n: read_shape(next((args.cond / "points").glob(f"{n}.*"))).V for n in used}
    k = args.k
    bases: dict = {}  # (kind, name) -> Basis
    views: dict = {}  # name -> (point -> mesh vertex, mesh vertex -> point) of its Poisson mesh
    for n in used:
        L, m = spectral.laplacian(P[n], None)  # (p, p), (p,)
        E = sp.triu(L, k=1).tocoo()
        i, j = E.row, E.col  # (e,) the Laplacian's edges, i < j
        length = np.linalg.norm(P[n][i] - P[n][j], axis=1)
        drops = {"cloud": np.zeros(len(i), dtype=bool),
                 "truecut": far_on(*meshes[n], np.arange(len(P[n])), i, j, args.ratio, length)}
        N = estimate_normals(P[n])
        e = (P[n][j] - P[n][i]) / np.maximum(length[:, None], 1e-12)
        drops["normalcut"] = ((np.abs(np.einsum("ij,ij->i", e, N[i])) > 0.7)
                              & (np.abs(np.einsum("ij,ij->i", e, N[j])) > 0.7))
        if args.run is not None:
            g = read_shape(args.run / "shapes" / f"{n}.ply")
            drops["fitcut"] = far_on(g.V, g.F, Nearest(g.V)(P[n])[0], i, j, args.ratio,
                                     length)
        for kind, drop in drops.items():
            bases[(kind, n)] = spectral.eigenbasis(cut(L, drop, i, j), m, k)
        print(n, " ".join(f"{kind} {int(d.sum())}" for kind, d in drops.items()
                          if kind != "cloud"), f"of {len(i)} edges", flush=True)
        M = cloud_mesh(P[n])
        bases[("poisson", n)] = spectral.basis(*M, k)
        views[n] = (Nearest(M[0])(P[n])[0], Nearest(P[n])(M[0])[0])
    kinds = sorted({kind for kind, _ in bases})
    zo, zo_gen = spectral.schedule(30, 30, k, 5), spectral.schedule(15, 20, k, 5)
    area = {n: surface_area(*meshes[n]) for n in used}
    maps = {}
    for a, b in pairs:
        T = ground_truth_map(gt[a], gt[b], P[a])  # (p_a,)
        maps[(a, b, "truth")] = T
        G = None
        if args.eval_dir is not None:
            G = read_map(args.eval_dir / "generator" / "maps" / f"{a}__{b}.txt")
            maps[(a, b, "generator")] = G
            maps[(a, b, "final")] = read_map(args.eval_dir / "maps" / f"{a}__{b}.txt")
        for kind in kinds:
            A, B = bases[(kind, a)], bases[(kind, b)]
            if kind == "poisson":  # on the meshes, read back at the points
                (a_in, a_out), (b_in, b_out) = views[a], views[b]
                maps[(a, b, "poisson_truth_zo")] = b_out[
                    spectral.zoomout(A, B, b_in[T[a_out]], zo)[a_in]]
                continue
            maps[(a, b, f"{kind}_truth_zo")] = spectral.zoomout(A, B, T, zo)
            if G is not None:
                Z = spectral.zoomout(A, B, G, zo_gen)
                maps[(a, b, f"{kind}_gen_zo")] = Z
                maps[(a, b, f"{kind}_gen_zo_smooth")] = spectral.zoomout_smooth(
                    A, B, P[b] / np.sqrt(area[b]), Z, 3.0, k, 10)
    res = score_pairs(meshes, gt, maps)
    for tag in sorted({key[2] for key in res}):
        v = [100 * float(np.nanmean(res[key]["err"])) for key in res if key[2] == tag]
        print(f"{tag:24s} mean {np.mean(v):6.2f}   per pair " + " ".join(f"{x:.2f}" for x in v))


if __name__ == "__main__":
    main()
