"""Headless pictures of meshes with matplotlib (no display, no GPU)."""

from __future__ import annotations

import io

import numpy as np


def mesh_strip_png(meshes: list, titles: list[str] | None = None, up: int = 2,
                   colors: list | None = None, size: float = 2.2) -> bytes:
    """Shaded meshes side by side, seen from the front, as PNG bytes.

    meshes: [(V (n,3), F (m,3))]; up: the vertical axis; colors: optional per-vertex RGB
    (n,3) in [0,1] for each mesh (else grey with Lambert shading)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    k = len(meshes)
    fig = plt.figure(figsize=(size * k, size * 1.5), dpi=110)
    allV = np.concatenate([m[0] for m in meshes])
    radius = 0.55 * np.ptp(allV, axis=0).max()
    light = np.array([0.3, -0.8, 0.5])
    for i, (V, F) in enumerate(meshes):
        ax = fig.add_subplot(1, k, i + 1, projection="3d")
        order = [0, 1, 2] if up == 2 else [0, 2, 1]
        W = V[:, order]
        tri = W[F]  # (m, 3, 3)
        nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True) + 1e-12
        shade = 0.35 + 0.65 * np.clip(nrm @ (light / np.linalg.norm(light)), 0, 1)
        if colors is not None and colors[i] is not None:
            base = colors[i][F].mean(axis=1)  # (m, 3)
        else:
            base = np.full((len(F), 3), 0.8)
        ax.add_collection3d(Poly3DCollection(tri, facecolors=base * shade[:, None],
                                             edgecolor="none"))
        c = W.mean(axis=0)
        ax.set_xlim(c[0] - radius, c[0] + radius)
        ax.set_ylim(c[1] - radius, c[1] + radius)
        ax.set_zlim(c[2] - radius, c[2] + radius)
        ax.set_box_aspect((1, 1, 1), zoom=1.6)
        ax.view_init(elev=5, azim=-90)
        ax.set_axis_off()
        if titles:
            ax.set_title(titles[i], fontsize=8)
    fig.subplots_adjust(left=0, right=1, bottom=0, top=0.95, wspace=0)
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()


def template_colors(V: np.ndarray, bands: float = 1.5) -> np.ndarray:
    """A smooth colour field on the template (n, 3) -> RGB (n, 3) in [0, 1]: each channel a
    slow sine of one normalized coordinate, so that a wrong correspondence shows as a seam or
    a patch of foreign colour."""
    lo, hi = V.min(axis=0), V.max(axis=0)
    t = (V - lo) / np.maximum(hi - lo, 1e-12)  # (n, 3) in [0, 1]
    return 0.15 + 0.7 * (0.5 + 0.5 * np.sin(2 * np.pi * bands * t + np.array([0.0, 2.1, 4.2])))


def error_colors(V: np.ndarray, sample_vertices: np.ndarray, err: np.ndarray,
                 vmax: float) -> np.ndarray:
    """Per-vertex RGB (n, 3) of a heat-map: every vertex takes the error of the nearest
    ground-truth sample (samples at vertices ``sample_vertices`` (K,), errors (K,)), on the
    'inferno' scale from 0 to ``vmax``."""
    import matplotlib

    from registration.arap import Nearest

    idx, _ = Nearest(V[sample_vertices])(V)
    t = np.clip(err[idx] / max(vmax, 1e-12), 0.0, 1.0)
    return matplotlib.colormaps["inferno"](0.1 + 0.85 * t)[:, :3]
