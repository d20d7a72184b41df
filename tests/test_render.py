"""Pictures (gencorres/render.py): the view follows the data's up axis, front and back."""

import io

import numpy as np
from conftest import sphere

from gencorres.render import mesh_strip_png, view_axes


def _drawn_box(png: bytes, row: int, rows: int):
    import matplotlib.image

    img = matplotlib.image.imread(io.BytesIO(png), format="png")[..., :3]
    H = img.shape[0]
    band = img[int(0.05 * H) + 12 + row * (H - int(0.05 * H)) // rows:
               (row + 1) * H // rows - 12]
    ys, xs = np.nonzero(band.min(axis=2) < 0.9)
    return ys.max() - ys.min() + 1, xs.max() - xs.min() + 1  # (height, width) in pixels


def test_a_y_up_body_is_seen_standing_from_the_front_and_the_back():
    V, F = sphere(1.0, 24)
    body = V * np.array([0.4, 1.8, 0.25])  # wide in x, tall in y (FAUST's convention), thin in z
    assert view_axes([(body, F)]) == (1, 2)  # up y, the camera looks along z
    assert view_axes([(body[:, [0, 2, 1]], F)]) == (2, 1)  # the same body z-up
    png = mesh_strip_png([(body, F)], ["body"])
    for row in (0, 1):  # front, back
        h, w = _drawn_box(png, row, 2)
        assert h > 2.5 * w, (row, h, w)  # standing, not the view from above
    h, w = _drawn_box(mesh_strip_png([(body, F)], up=2), 0, 2)  # told the wrong up axis
    assert h < 1.5 * w
