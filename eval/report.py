"""Evaluation reports: per-pair CSV text and the cumulative error curve as PNG bytes.

Nothing here writes files: the caller writes the returned text/bytes atomically."""

from __future__ import annotations

import io

import numpy as np

from gencorres.eval.protocol import cumulative_curve


def pairs_csv(errors: dict, pairs: list, threshold: float = 10.0) -> str:
    rows = [f"source,target,mean_x100,median_x100,share_above_{threshold:g}"]
    for (Y, X) in pairs:
        e = errors[(Y, X)]["err"] * 100.0
        e = e[~np.isnan(e)]  # the samples with a counterpart
        rows.append(f"{Y},{X},{e.mean():.4f},{np.median(e):.4f},{(e > threshold).mean():.4f}"
                    if len(e) else f"{Y},{X},nan,nan,0")
    return "\n".join(rows) + "\n"


def curve_png(curves: dict, title: str = "", max_x100: float = 25.0) -> bytes:
    """Cumulative error curves, one per label: label -> (N,) errors in x100 units."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 4.0), dpi=120)
    for label, err in curves.items():
        err = np.asarray(err)
        err = err[~np.isnan(err)]
        t, frac = cumulative_curve(err, max_x100)
        ax.plot(t, 100 * frac, label=f"{label} (mean {np.mean(err):.2f})")
    ax.set_xlabel("geodesic error x100 (fraction of sqrt(area))")
    ax.set_ylabel("% of correspondences")
    ax.set_xlim(0, max_x100)
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    if title:
        ax.set_title(title, fontsize=10)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()
