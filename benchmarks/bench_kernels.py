"""Hot kernels against the code they replaced, measured in the same run:

- the functional map from descriptors (registration/spectral.descriptor_map): the Gram
  matrix of its commutativity terms by the k^4 expansion (``commutator_gram``) against
  forming each residual operator's R^T R (k^6);
- the per-vertex sums of ARAP's rotations, right-hand side, vertex normals and the
  regularizers' blocks (geometry/mesh.scatter_add, one bincount per component) against
  np.add.at, on a mesh of --vertices vertices' directed edges.

    python benchmarks/bench_kernels.py [--k 20] [--q 50] [--vertices 6000] [--repeat 3]

Prints the seconds of each, their ratio, and the largest difference of the results.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from benchmarks.timing import best_of  # noqa: E402
from gencorres.geometry.mesh import scatter_add  # noqa: E402
from gencorres.registration.spectral import commutator_gram  # noqa: E402


def formed(X_A: np.ndarray, X_B: np.ndarray) -> np.ndarray:
    """The baseline: sum_d R_d^T R_d with R_d = kron(I, X_B^T) - kron(X_A, I) formed."""
    k = X_A.shape[1]
    Id = np.eye(k)
    H = np.zeros((k * k, k * k))
    for a, b in zip(X_A, X_B, strict=True):
        R = np.kron(Id, b.T) - np.kron(a, Id)
        H += R.T @ R
    return H


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--k", type=int, default=20, help="basis size of the map from scratch")
    ap.add_argument("--q", type=int, default=50, help="descriptors (WKS energies)")
    ap.add_argument("--vertices", type=int, default=6000, help="mesh size for scatter_add")
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    rng = np.random.default_rng(0)
    X_A, X_B = rng.normal(size=(2, a.q, a.k, a.k))

    t_new, G = best_of(a.repeat, commutator_gram, X_A, X_B)
    t_old, H = best_of(a.repeat, formed, X_A, X_B)
    print(f"commutator Gram, k = {a.k}, q = {a.q}: formed R^T R {t_old:.3f} s, expanded "
          f"{t_new:.4f} s, ratio {t_old / t_new:.1f}x; largest difference "
          f"{np.abs(G - H).max():.2e} (of {np.abs(H).max():.2e})")
    n = a.vertices
    i = np.repeat(np.arange(n), 6)  # a mesh's directed edges: about 6 a vertex
    rng.shuffle(i)
    outer = rng.normal(size=(len(i), 3, 3))

    def add_at(index, values, n):
        out = np.zeros((n,) + values.shape[1:])
        np.add.at(out, index, values)
        return out

    t_new, S = best_of(a.repeat, scatter_add, i, outer, n)
    t_old, S0 = best_of(a.repeat, add_at, i, outer, n)
    print(f"scatter_add of {len(i)} (3, 3) blocks into {n} vertices: np.add.at {t_old:.4f} s, "
          f"bincount {t_new:.4f} s, ratio {t_old / t_new:.1f}x; largest difference "
          f"{np.abs(S - S0).max():.2e}")


if __name__ == "__main__":
    main()
