"""The correspondence-evaluation protocol of the shape-matching literature (FAUST_r).

For a predicted map Y -> X (``pred[i]``: the vertex of X for vertex i of Y) and the
ground-truth template samples ``gt_X``, ``gt_Y`` (0-based, one entry per template sample k)

    err_k = d_X(gt_X[k], pred[gt_Y[k]]) / sqrt(area(X))

reported x100, averaged over the samples and the pairs. Distances are geodesic on X.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from gencorres.geometry.geodesic import geodesic_rows
from gencorres.geometry.mesh import surface_area

FAUST_TEST = [f"tr_reg_{i:03d}" for i in range(80, 100)]
PAIR_SPECS = ("190", "380", "400")


def default_shapes(names: Iterable[str]) -> list[str]:
    """FAUST's test shapes 80..99 when the collection has FAUST names, else all shapes."""
    names = sorted(names)
    if set(FAUST_TEST) <= set(names):
        return list(FAUST_TEST)
    return names


def select_shapes(spec: str | None, names: Iterable[str]) -> list[str]:
    """Shapes from ``--shapes``: None (the default), 'all', 'A,B,C' (names), or 'LO..HI' /
    'LO-HI' (the trailing number of each name, as in FAUST's tr_reg_080..099)."""
    names = sorted(names)
    if spec is None:
        return default_shapes(names)
    spec = spec.strip()
    if spec == "all":
        return names
    m = re.fullmatch(r"(\d+)\s*(?:\.\.|-)\s*(\d+)", spec)
    if m:
        lo, hi = int(m.group(1)), int(m.group(2))
        chosen = []
        for name in names:
            t = re.search(r"(\d+)$", name)
            if t and lo <= int(t.group(1)) <= hi:
                chosen.append(name)
        if not chosen:
            raise ValueError(f"--shapes {spec}: no shape name ends in a number in {lo}..{hi}")
        return chosen
    chosen = [s.strip() for s in spec.split(",") if s.strip()]
    unknown = [s for s in chosen if s not in names]
    if unknown:
        raise ValueError(f"--shapes: unknown shape(s) {', '.join(unknown)}")
    return chosen


def make_pairs(shapes: list[str], spec: str = "190") -> list[tuple[str, str]]:
    """Pairs (Y, X), each scored with the map file Y__X.

    '190': unordered pairs i < j (Y = shape i, X = shape j); '380': ordered pairs i != j;
    '400': ordered pairs with i == j too; anything else: a file with one pair per line,
    'Y X' or 'Y__X'. The names come from FAUST's 20 test shapes; with k shapes the counts
    are k(k-1)/2, k(k-1) and k^2."""
    if spec == "190":
        return [(a, b) for i, a in enumerate(shapes) for b in shapes[i + 1:]]
    if spec == "380":
        return [(a, b) for a in shapes for b in shapes if a != b]
    if spec == "400":
        return [(a, b) for a in shapes for b in shapes]
    path = Path(spec)
    if not path.is_file():
        raise ValueError(f"--pairs {spec}: not 190, 380, 400 or a file of pairs")
    pairs = []
    for ln, line in enumerate(path.read_text().splitlines(), 1):
        line = line.split("#")[0].strip()
        if not line:
            continue
        parts = line.split("__") if "__" in line else line.split()
        if len(parts) != 2:
            raise ValueError(f"{path}:{ln}: expected 'Y X' or 'Y__X', got {line!r}")
        pairs.append((parts[0].strip(), parts[1].strip()))
    return pairs


def score_pairs(meshes: dict, gt: dict, maps: dict, method: str = "heat",
                progress: Callable[[str], None] | None = None) -> dict:
    """Geodesic errors of every map, computing the distance rows of each target once.

    meshes: name -> (V (n,3), F (m,3)); gt: name -> (K,) 0-based vertex of each template
    sample; maps: (Y, X) -> (n_Y,) predicted vertex of X for each vertex of Y (keys
    (Y, X, tag) score several maps of one pair against the same rows).
    Returns key -> dict(err=(K,) geodesic error / sqrt(area(X)), dist=(K,) geodesic
    error in the mesh's units); NaN at the samples the map says have no counterpart on X
    (-1: a partial X), which the summaries skip and count in "coverage"."""
    by_target: dict[str, list] = {}
    for key in maps:  # (Y, X), or (Y, X, tag) for several maps of one pair
        by_target.setdefault(key[1], []).append(key)
    out = {}
    for X in sorted(by_target):
        V, F = meshes[X]
        gt_X = gt[X]
        sources, row_of = np.unique(gt_X, return_inverse=True)  # only the rows needed
        D = geodesic_rows(V, F, sources, method=method)  # (s, n_X)
        sqrt_area = np.sqrt(surface_area(V, F))
        for key in by_target[X]:
            pred = maps[key][gt[key[0]]]  # (K,) vertex of X hit by sample k, -1: none
            dist = np.where(pred >= 0, D[row_of, np.maximum(pred, 0)], np.nan)
            out[key] = {"err": dist / sqrt_area, "dist": dist}
        if progress:
            progress(X)
    return out


def summarize(errors: dict, pairs: list, unit_to_cm: float | None = None,
              threshold: float = 10.0) -> dict:
    """Mean, median and the share of points above ``threshold`` (x100 units) over all pairs,
    and the cm equivalents where the unit is known."""
    all_err = np.concatenate([errors[p]["err"] for p in pairs]) * 100.0
    have = ~np.isnan(all_err)  # samples with a counterpart (all, unless a map says -1)
    e = all_err[have]
    s = {
        "pairs": len(pairs),
        "samples_per_pair": int(len(all_err) / max(len(pairs), 1)),
        "mean_x100": float(e.mean()) if len(e) else float("nan"),
        "median_x100": float(np.median(e)) if len(e) else float("nan"),
        f"share_above_{threshold:g}": float((e > threshold).mean()) if len(e) else 0.0,
        "coverage": float(have.mean()) if len(have) else 0.0,
    }
    if unit_to_cm:
        all_d = np.concatenate([errors[p]["dist"] for p in pairs])[have] * unit_to_cm
        s["mean_cm"] = float(all_d.mean()) if len(all_d) else float("nan")
        s["median_cm"] = float(np.median(all_d)) if len(all_d) else float("nan")
    return s


def cumulative_curve(err_x100: np.ndarray, max_x100: float = 25.0, steps: int = 251):
    """Fraction of points with error <= t, for t in [0, max] (x100 units)."""
    t = np.linspace(0.0, max_x100, steps)
    srt = np.sort(err_x100)
    return t, np.searchsorted(srt, t, side="right") / max(len(srt), 1)


def ground_truth_map(gt_Y: np.ndarray, gt_X: np.ndarray, V_Y: np.ndarray) -> np.ndarray:
    """The map Y -> X that the template samples imply: each vertex of Y hit by a sample goes
    where that sample goes on X; every other vertex follows its nearest hit vertex (in
    space). Used to test the evaluator and as an oracle row in benchmark tables."""
    from gencorres.geometry.nearest import nearest

    n_Y = len(V_Y)
    pred = -np.ones(n_Y, dtype=np.int64)
    pred[gt_Y[::-1]] = gt_X[::-1]  # the first sample that hits a vertex wins
    hit = np.flatnonzero(pred >= 0)
    miss = np.flatnonzero(pred < 0)
    if len(miss):
        j = nearest(V_Y[miss], V_Y[hit])
        pred[miss] = pred[hit[j]]
    return pred
