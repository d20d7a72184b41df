"""The functional map from descriptors (registration/spectral.descriptor_map): the Gram
matrix of its commutativity terms by the k^4 expansion (``commutator_gram``) against
forming each residual operator's R^T R (k^6), measured in the same run.

    python benchmarks/bench_spectral.py [--k 20] [--q 50] [--repeat 3]

Prints the seconds of each and their ratio, and the largest difference of the results.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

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
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    rng = np.random.default_rng(0)
    X_A, X_B = rng.normal(size=(2, a.q, a.k, a.k))

    def best(f):
        times = []
        for _ in range(a.repeat):
            t0 = time.perf_counter()
            out = f(X_A, X_B)
            times.append(time.perf_counter() - t0)
        return min(times), out

    t_new, G = best(commutator_gram)
    t_old, H = best(formed)
    print(f"k = {a.k}, q = {a.q}: formed R^T R {t_old:.3f} s, expanded {t_new:.4f} s, "
          f"ratio {t_old / t_new:.1f}x; largest difference {np.abs(G - H).max():.2e} "
          f"(of {np.abs(H).max():.2e})")


if __name__ == "__main__":
    main()
