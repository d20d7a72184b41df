"""Interpolation-guided template fitting and the kNN-graph fallback (paper appendix B.1).

The template is carried to an input through the T shapes that the implicit generator
decodes on the latent line between them: register to the first, start the next from that
result, and so on, then register to the input itself. Where that direct path fails the
quality test, the input is reached through other inputs instead: a kNN graph over the
latent codes, shortest paths from the template, and the same guided fitting along each
edge of the path (composing along the path is carrying the deformed template on).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

from gencorres.registration.arap import ArapResult, arap_icp

# lighter registrations between consecutive (close) intermediate shapes
STEP_SCHEDULE = (10.0, 3.0, 1.0)
FINAL_SCHEDULE = (50.0, 20.0, 8.0, 3.0, 1.0)


@dataclass
class Quality:
    """The test a fitted template must pass: residual (mean distance to the target, in units
    of the template's mean edge length), coverage (share of vertices with a kept pair) and
    distortion (mean |log edge-length ratio| from the template)."""

    max_residual: float = 0.5
    min_coverage: float = 0.9
    max_distortion: float = 0.25

    def passes(self, r: ArapResult, edge: float) -> bool:
        return (r.residual / edge <= self.max_residual and r.coverage >= self.min_coverage
                and r.distortion <= self.max_distortion)


def fit_score(r: ArapResult, edge: float) -> float:
    """Lower is better: residual in mean edge lengths, plus the share of vertices without a
    target, plus distortion. Used to choose between two fits of the same template to the
    same target."""
    return r.residual / edge + (1.0 - r.coverage) + r.distortion


def guided_fit(V: np.ndarray, F: np.ndarray, start: np.ndarray, path: list,
               target: tuple, rest: np.ndarray | None = None, step_iters: int = 5):
    """Carry the template (rest vertices ``V`` (n,3), faces F), currently at ``start`` (n,3),
    through ``path`` (a list of (points (p,3), normals (p,3)) or None where a shape could not
    be decoded) onto ``target`` (points, normals).

    Returns (result of the last registration, number of missing path shapes). The ARAP rest
    state is the template itself (``rest``, default V), so distortion is measured from it."""
    rest = V if rest is None else rest
    X = start
    missing = 0
    for item in path:
        if item is None:
            missing += 1
            continue
        P, N = item
        X = arap_icp(rest, F, P, N, init=X, schedule=STEP_SCHEDULE, iters=step_iters).V
    P, N = target
    return arap_icp(rest, F, P, N, init=X, schedule=FINAL_SCHEDULE), missing


def knn_graph(Z: np.ndarray, k: int) -> sp.csr_matrix:
    """Symmetric kNN graph over latent codes Z (S, d), weighted by latent distance: (S, S)
    sparse, memory O(S k) (the search runs in blocks, never S x S x d)."""
    from gencorres.geometry.nearest import Nearest

    S = len(Z)
    k = min(k, S - 1)
    idx, dist = Nearest(Z).knn(Z, k + 1)  # (S, k + 1), nearest first
    own = idx == np.arange(S)[:, None]  # each row's own index, wherever ties put it
    keep = ~own
    keep[own.sum(1) == 0, -1] = False  # a duplicate code pushed itself out: drop the last
    nbr = idx[keep].reshape(S, k)
    w = dist[keep].reshape(S, k)
    rows = np.repeat(np.arange(S), k)
    W = sp.coo_matrix((w.ravel(), (rows, nbr.ravel())), shape=(S, S)).tocsr()
    return W.maximum(W.T).tocsr()


def shortest_path_parents(W: sp.csr_matrix, source: int, allowed: np.ndarray) -> np.ndarray:
    """Parent of every node on the shortest paths from ``source`` in W, where only the nodes
    in ``allowed`` (bool (S,)) may be passed through (the failed ones may only be reached).
    -9999 marks unreachable nodes and the source."""
    keep = allowed.astype(np.float64)
    keep[source] = 1.0
    Wc = (sp.diags(keep) @ W).tocsr()  # a failed node keeps its incoming edges only
    Wc.eliminate_zeros()
    _, pred = dijkstra(Wc, directed=True, indices=source, return_predecessors=True)
    pred[source] = -9999
    return pred.astype(np.int64)


def path_to(pred: np.ndarray, node: int) -> list[int]:
    """Nodes from the source to ``node`` following predecessors (source first)."""
    out = [node]
    while pred[out[-1]] >= 0:
        out.append(int(pred[out[-1]]))
    return out[::-1]
