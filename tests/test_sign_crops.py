"""Photo crops for the reviewer: the window around a box, the resampling and the outline."""

from __future__ import annotations

import numpy as np

from roadsign_addon.core.sign_crops import OUTLINE_RGB, OUTSIDE_RGB, crop_window, sign_crop


def test_window_is_centred_on_the_box_with_the_margin():
    assert crop_window([100.5, 50.5, 120.5, 60.5], margin=0.5) == (91, 36, 40)
    # A tiny far-away sign still gets the minimum window.
    assert crop_window([10.0, 10.0, 12.0, 11.0], margin=0.5, min_side_px=24) == (-1, -1, 24)


def test_crop_at_scale_one_keeps_the_pixels_and_outlines_the_box():
    photo = np.zeros((60, 80, 3), np.uint8)
    photo[:] = (0, 0, 200)
    photo[20:36, 30:46] = (200, 10, 10)           # the sign: pixels 30..45 x 20..35
    box = [29.5, 19.5, 45.5, 35.5]                # its edges, pixel centres at integers
    crop = sign_crop(photo, box, size_px=32, margin=0.5, outline_px=2)
    x0, y0, side = crop.window
    assert (x0, y0, side) == (22, 12, 32)
    np.testing.assert_allclose(crop.box, [7.5, 7.5, 23.5, 23.5])
    px = crop.pixels
    assert px.shape == (32, 32, 4) and (px[..., 3] == 255).all()
    ring = np.zeros((32, 32), bool)
    ring[6:26, 6:26] = True
    ring[8:24, 8:24] = False
    assert (px[ring, :3] == OUTLINE_RGB).all()
    assert (px[8:24, 8:24, :3] == (200, 10, 10)).all()      # the sign as the photo has it
    outside = ~ring
    outside[8:24, 8:24] = False
    assert (px[outside, :3] == (0, 0, 200)).all()


def test_crop_past_the_photo_edge_is_padded_and_scaled():
    photo = np.full((40, 40, 3), 90, np.uint8)
    box = [-0.5, -0.5, 9.5, 19.5]                 # in the top-left corner: 10 x 20 px
    crop = sign_crop(photo, box, size_px=64, margin=0.5, outline_px=1)
    x0, y0, side = crop.window
    assert side == 40 and x0 < 0 and y0 < 0
    s = 64 / 40
    np.testing.assert_allclose(crop.box, s * (np.array(box) - [x0, y0, x0, y0] + 0.5) - 0.5)
    assert (crop.pixels[0, 0, :3] == OUTSIDE_RGB).all()    # beyond the photo
    centre = np.round((crop.box[:2] + crop.box[2:]) / 2).astype(int)
    assert (crop.pixels[centre[1], centre[0], :3] == 90).all()
    left = int(round(crop.box[0] + 0.5)) - 1
    assert (crop.pixels[centre[1], left, :3] == OUTLINE_RGB).all()
