"""Small square cut-outs of the photos a sign was detected in, its box outlined, for the reviewer.

The crop is centred on the box with a margin of context around it, resampled to a fixed size so
every sign's crops line up in the panel. Pixels follow our convention (pixel (0, 0)'s centre is
at (0, 0)): a photo point ``x`` lands at ``u = s (x - x0 + 0.5) - 0.5`` in a crop of scale ``s``
whose window starts at the photo's column ``x0``. The outline is drawn just OUTSIDE the box, so
the sign's own pixels stay as the detector saw them.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

CROP_PX = 128
MARGIN = 0.6           # context on each side, as a fraction of the box's larger side
MIN_WINDOW_PX = 24     # a tiny far-away sign still gets some street around it
OUTLINE_RGB = (255, 0, 255)  # magenta: rare in street photos
OUTLINE_PX = 2
OUTSIDE_RGB = (40, 40, 40)   # where the window runs past the photo's edge


class SignCrop(NamedTuple):
    """``pixels`` RGBA ``[size, size, 4]`` uint8 (row 0 at the top); ``box`` ``[4]``: the
    detection's box in crop pixels; ``window`` ``(x0, y0, side)``: the photo pixels it covers."""

    pixels: np.ndarray
    box: np.ndarray
    window: tuple[int, int, int]


def crop_window(box, margin: float = MARGIN, min_side_px: int = MIN_WINDOW_PX) -> tuple[int, int, int]:
    """The square window ``(x0, y0, side)`` in photo pixels centred on ``box`` ``[x1, y1, x2, y2]``
    (it may reach past the photo's edges)."""
    x1, y1, x2, y2 = (float(v) for v in box)
    side = int(np.ceil(max(x2 - x1, y2 - y1, 1.0) * (1.0 + 2.0 * margin)))
    side = max(side, min_side_px)
    # The box centre in pixel-edge coordinates is the mean of its edges plus half a pixel.
    x0 = int(np.floor((x1 + x2) / 2 + 0.5 - side / 2))
    y0 = int(np.floor((y1 + y2) / 2 + 0.5 - side / 2))
    return x0, y0, side


def sign_crop(photo: np.ndarray, box, size_px: int = CROP_PX, margin: float = MARGIN,
              outline_rgb=OUTLINE_RGB, outline_px: int = OUTLINE_PX) -> SignCrop:
    """The crop of ``photo`` (RGB ``[H, W, 3]`` uint8) around ``box``, ``size_px`` square, the box
    outlined ``outline_px`` wide in ``outline_rgb``."""
    import cv2

    H, W = photo.shape[:2]
    x0, y0, side = crop_window(box, margin)
    window = np.empty((side, side, 3), np.uint8)
    window[:] = OUTSIDE_RGB
    # The part of the window inside the photo.
    a, b = max(x0, 0), max(y0, 0)
    c, d = min(x0 + side, W), min(y0 + side, H)
    if c > a and d > b:
        window[b - y0:d - y0, a - x0:c - x0] = photo[b:d, a:c, :3]
    shrink = side > size_px
    scaled = cv2.resize(window, (size_px, size_px), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    s = size_px / side
    edges = np.asarray(box, dtype=np.float64).reshape(4) - [x0, y0, x0, y0] + 0.5   # pixel-edge coords
    crop_box = s * edges - 0.5
    rgba = np.empty((size_px, size_px, 4), np.uint8)
    rgba[..., :3] = scaled
    rgba[..., 3] = 255
    _outline(rgba, s * edges, outline_rgb, outline_px)
    return SignCrop(rgba, crop_box, (x0, y0, side))


def _outline(rgba: np.ndarray, edges: np.ndarray, rgb, width: int) -> None:
    """Paint a ring ``width`` pixels wide around the rectangle ``edges`` ``[left, top, right,
    bottom]`` (pixel-edge coordinates: pixel k spans [k, k + 1]), clipped to the image."""
    n = rgba.shape[0]
    left, top, right, bottom = (int(round(v)) for v in edges)
    right, bottom = max(right, left + 1), max(bottom, top + 1)
    ring = np.zeros((n, n), bool)
    ring[max(top - width, 0):max(bottom + width, 0), max(left - width, 0):max(right + width, 0)] = True
    ring[max(top, 0):max(bottom, 0), max(left, 0):max(right, 0)] = False
    rgba[ring, :3] = rgb
