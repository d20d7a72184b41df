"""Headless pictures of meshes with matplotlib (no display, no GPU)."""

from __future__ import annotations

import io

import numpy as np

AXES = {"x": 0, "y": 1, "z": 2}
# a cyclic permutation puts the up axis last and keeps the handedness (no mirrored pictures)
_DISPLAY_ORDER = {0: [1, 2, 0], 1: [2, 0, 1], 2: [0, 1, 2]}


def parse_up(up: str | int | None) -> int | None:
    """'x' / 'y' / 'z' / 0-2 -> the axis index; 'auto' or None -> None (inferred)."""
    if up is None or up == "auto":
        return None
    if isinstance(up, int) and up in (0, 1, 2):
        return up
    if up in AXES:
        return AXES[up]
    raise ValueError(f"up axis {up!r}: choose x, y, z or auto")


def view_axes(meshes: list, up: int | None = None) -> tuple[int, int]:
    """(up axis, depth axis) of a collection in data coordinates: the up axis is the one
    with the longest median extent (a standing body is taller than wide) unless given; the
    depth axis, along which the camera looks, the shorter of the other two (a body is
    wider than deep). Pass the collection's most typical shape alone (a template) where
    there are few, unusual poses: a lunge is deeper than wide."""
    ext = np.median(np.stack([np.ptp(V, axis=0) for V, _ in meshes]), axis=0)  # (3,)
    up = int(np.argmax(ext)) if up is None else up
    others = [a for a in range(3) if a != up]
    return up, min(others, key=lambda a: ext[a])


def mesh_strip_png(meshes: list, titles: list[str] | None = None, up: int | None = None,
                   colors: list | None = None, size: float = 2.2,
                   views: tuple = ("front", "back"), axes_from: int | None = None) -> bytes:
    """Shaded meshes side by side, one row per view (front: the camera on the negative side
    of the depth axis; back: the positive side), as PNG bytes.

    meshes: [(V (n,3), F (m,3) or None for a point cloud, drawn as its points)]; up: the
    vertical data axis (None: inferred, see
    :func:`view_axes`); colors: optional per-vertex RGB (n,3) in [0,1] for each mesh (else
    grey); every face is Lambert-shaded by a light from the camera's side. ``axes_from``:
    the index of the shape whose extents choose the view (default: all of them)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    k, rows = len(meshes), len(views)
    up, depth = view_axes(meshes if axes_from is None else [meshes[axes_from]], up)
    order = _DISPLAY_ORDER[up]
    d = order.index(depth)  # the depth axis among the display's x (0) and y (1)
    fig = plt.figure(figsize=(size * k, size * 1.5 * rows), dpi=110)
    allV = np.concatenate([m[0] for m in meshes])
    radius = 0.55 * np.ptp(allV, axis=0).max()
    for r, view in enumerate(views):
        sign = -1.0 if view == "front" else 1.0
        cam = np.zeros(3)
        cam[d] = sign  # the camera's direction from the centre, display frame
        azim = {(0, -1.0): 180, (0, 1.0): 0, (1, -1.0): -90, (1, 1.0): 90}[(d, sign)]
        side = np.cross([0.0, 0.0, 1.0], cam)
        light = 0.8 * cam + 0.5 * np.array([0.0, 0.0, 1.0]) + 0.3 * side
        light /= np.linalg.norm(light)
        for i, (V, F) in enumerate(meshes):
            ax = fig.add_subplot(rows, k, r * k + i + 1, projection="3d")
            W = V[:, order]
            if F is None:  # a point cloud: its own points, in their own colours
                pc = colors[i] if colors is not None and colors[i] is not None else \
                    np.full((len(W), 3), 0.5)
                ax.scatter(W[:, 0], W[:, 1], W[:, 2], c=np.clip(pc, 0, 1), s=3.0,
                           marker="o", linewidths=0, depthshade=False)
            else:
                _draw_mesh(ax, W, F, None if colors is None else colors[i], light)
            c = W.mean(axis=0)
            ax.set_xlim(c[0] - radius, c[0] + radius)
            ax.set_ylim(c[1] - radius, c[1] + radius)
            ax.set_zlim(c[2] - radius, c[2] + radius)
            ax.set_box_aspect((1, 1, 1), zoom=1.6)
            ax.view_init(elev=5, azim=azim)
            ax.set_axis_off()
            if titles:
                ax.set_title(f"{titles[i]}{' (back)' if view == 'back' else ''}", fontsize=8)
    fig.subplots_adjust(left=0, right=1, bottom=0, top=0.95, wspace=0)
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()


def _draw_mesh(ax, W: np.ndarray, F: np.ndarray, colors, light: np.ndarray):
    """Lambert-shaded faces (two-sided: open scans look right), coloured by the mean of
    their vertices' colours (n, 3) or grey."""
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    tri = W[F]  # (m, 3, 3)
    nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True) + 1e-12
    shade = 0.35 + 0.65 * np.abs(nrm @ light)  # (m,)
    base = colors[F].mean(axis=1) if colors is not None else np.full((len(F), 3), 0.8)
    ax.add_collection3d(Poly3DCollection(tri, facecolors=base * shade[:, None],
                                         edgecolor="none"))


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

    from gencorres.geometry.nearest import Nearest

    idx, _ = Nearest(V[sample_vertices])(V)
    t = np.clip(err[idx] / max(vmax, 1e-12), 0.0, 1.0)
    return matplotlib.colormaps["inferno"](0.1 + 0.85 * t)[:, :3]
