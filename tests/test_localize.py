"""End-to-end localisation on painted photos with known truth, and the fallback paths."""

import numpy as np
import pytest

from roadsign_addon.core.ground import FlatGround
from roadsign_addon.core.localize import LocateSettings, locate_signs
from tests.painted_scene import PaintedSign, flight, paint


def unit(yaw_deg):
    t = np.radians(yaw_deg)
    return np.array([np.cos(t), np.sin(t), 0.0])


SIGNS = [
    PaintedSign("mandatory-060-bicycle", np.array([2.0, 3.0, 2.2]), unit(-80.0)),
    PaintedSign("warning-090-curve_left", np.array([-6.0, -4.0, 2.3]), unit(20.0)),
    PaintedSign("prohibitory-040-no_entry", np.array([7.0, -6.0, 2.1]), unit(135.0)),
]


@pytest.fixture(scope="module")
def painted(tmp_path_factory):
    out = tmp_path_factory.mktemp("painted")
    poses, dets, truth = paint(flight(), SIGNS, out)
    return out, poses, dets, truth


def angle_deg(a, b):
    return float(np.degrees(np.arccos(np.clip(np.dot(a, b), -1, 1))))


def nearest_truth(sign):
    return min(SIGNS, key=lambda s: np.linalg.norm(s.centre - sign.center))


def test_signs_are_located_oriented_sized_and_textured(painted):
    photos, poses, dets, truth = painted
    inv = locate_signs(poses, photos, dets)
    assert len(inv.signs) == len(SIGNS)
    for sign in inv.signs:
        t = nearest_truth(sign)
        assert np.linalg.norm(sign.center - t.centre) < 0.05, (sign.template, sign.center, t.centre)
        assert angle_deg(sign.normal, t.normal) < 3.0, sign.template
        assert sign.template == t.template, sign.scores
        # A flat no-entry disc gives SIFT little to hold on to: the flag must say so honestly.
        assert ("low_support" in sign.quality) == (sign.n_points < LocateSettings().min_points)
        assert len(sign.views) >= 3
        assert not sign.doubtful and sign.box_rms_px < 2.0, (sign.quality, sign.box_rms_px)
    assert sum("low_support" not in s.quality for s in inv.signs) >= 2


def test_paper_variant_runs_the_same_pipeline(painted):
    photos, poses, dets, truth = painted
    inv = locate_signs(poses, photos, dets, LocateSettings.paper())
    assert len(inv.signs) == len(SIGNS)
    errors = [np.linalg.norm(s.center - nearest_truth(s).centre) for s in inv.signs]
    assert max(errors) < 0.5


def test_without_matched_points_the_boxes_still_place_the_sign(painted):
    photos, poses, dets, truth = painted
    # Demand more points than any sign has: every sign takes the box-only path.
    inv = locate_signs(poses, photos, dets, LocateSettings(min_points=10_000))
    assert len(inv.signs) == len(SIGNS)
    for sign in inv.signs:
        t = nearest_truth(sign)
        assert "low_support" in sign.quality
        assert np.linalg.norm(sign.center - t.centre) < 0.15
        assert angle_deg(sign.normal, t.normal) < 25.0


def test_weak_detections_without_matched_points_make_a_sign_doubtful(painted):
    from dataclasses import replace

    photos, poses, dets, truth = painted
    own = [d for d, s in zip(dets, truth) if s == 0]
    weak = [replace(d, score=0.7) for d in own]
    doubted = locate_signs(poses, photos, weak, LocateSettings(min_points=10_000)).signs
    assert len(doubted) == 1 and {"low_support", "weak_detections"} <= set(doubted[0].quality)
    assert doubted[0].doubtful and abs(doubted[0].score - 0.7) < 1e-9
    # Matched points on a plane vouch for the sign whatever the scores; so do confident boxes.
    assert not locate_signs(poses, photos, weak).signs[0].doubtful
    assert not locate_signs(poses, photos, [replace(d, score=0.9) for d in own],
                            LocateSettings(min_points=10_000)).signs[0].doubtful


def test_boxes_no_single_plate_explains_make_a_sign_doubtful(painted):
    from dataclasses import replace

    photos, poses, dets, truth = painted
    own = [d for d, s in zip(dets, truth) if s == 1][:5]

    def grown(d, k):
        x1, y1, x2, y2 = d.box
        cx, cy, hw, hh = (x1 + x2) / 2, (y1 + y2) / 2, k * (x2 - x1) / 2, k * (y2 - y1) / 2
        return replace(d, box=(cx - hw, cy - hh, cx + hw, cy + hh))

    # Two of five boxes twice the plate's size (one odd box alone is forgiven).
    mixed = own[:3] + [grown(d, 2.0) for d in own[3:]]
    signs = locate_signs(poses, photos, mixed).signs
    assert len(signs) == 1 and "boxes_disagree" in signs[0].quality and signs[0].doubtful
    one_odd = locate_signs(poses, photos, own[:4] + [grown(own[4], 2.0)]).signs
    assert len(one_odd) == 1 and not one_odd[0].doubtful


def test_a_sign_seen_once_is_unlocated_not_guessed(painted):
    photos, poses, dets, truth = painted
    one = [d for d, s in zip(dets, truth) if s == 0][:1]
    inv = locate_signs(poses, photos, one)
    assert inv.signs == []
    assert len(inv.unlocated) == 1 and inv.unlocated[0].reason == "seen in one photo only"


def test_inventory_json_is_in_the_crs_and_has_no_nan(painted, tmp_path):
    import json

    photos, poses, dets, truth = painted
    inv = locate_signs(poses, photos, dets, LocateSettings(ground=FlatGround(0.0)))
    inv.write(tmp_path / "inv.json")
    data = json.loads((tmp_path / "inv.json").read_text())
    assert data["origin"] == [500000.0, 5400000.0, 0.0]
    for s in data["signs"]:
        assert 499990 < s["center"][0] < 500010 and 5399990 < s["center"][1] < 5400010
        assert s["pole_base"][2] == 0.0
        assert "assumed_mount_height" not in s["quality"]


def test_cancelling_raises_and_returns_nothing(painted):
    photos, poses, dets, truth = painted
    with pytest.raises(InterruptedError):
        locate_signs(poses, photos, dets, progress=lambda done, total, stage: stage != "locating signs")


def test_robust_levenberg_marquardt_matches_scipy_on_a_plate_fit():
    from scipy.optimize import least_squares

    from roadsign_addon.core.outline_fit import robust_levenberg_marquardt, soft_l1_cost

    rng = np.random.default_rng(0)
    A = rng.normal(size=(40, 4))
    x_true = np.array([1.0, -2.0, 0.5, 3.0])
    b = A @ x_true + rng.normal(0, 0.1, 40)
    b[:4] += 25.0  # outliers the soft-L1 loss must shrug off

    def residual(x):
        return A @ x - b

    x, cost = robust_levenberg_marquardt(residual, lambda x: A, np.zeros(4))
    ref = least_squares(residual, np.zeros(4), loss="soft_l1", f_scale=1.0, xtol=1e-12, ftol=1e-12)
    np.testing.assert_allclose(x, ref.x, atol=1e-4)
    assert abs(cost - ref.cost) < 1e-5 * ref.cost and abs(soft_l1_cost(residual(x)) - cost) < 1e-12
    assert np.abs(x - x_true).max() < 0.25


def test_pinhole_rectification_by_homography_equals_projecting_every_sample():
    from roadsign_addon.core.localize import _remapped_crops, _ViewData, _warped_crops
    from roadsign_addon.core.outline_fit import CameraStack

    cams = flight()[:4]
    centre = np.array([2.0, 3.0, 2.2])
    behind = cams[0].C + 5.0 * (cams[0].C - centre) / np.linalg.norm(cams[0].C - centre)  # the plate behind camera 0
    rng = np.random.default_rng(0)
    views = []
    for cam in cams:
        u, v = cam.project(centre[None])[0]
        origin = (int(u) - 60, int(v) - 60)
        crop = rng.integers(0, 256, (120, 120, 3), dtype=np.uint8)
        views.append(_ViewData(None, 0.5, np.ascontiguousarray(crop), origin))
    yaws = np.radians([-100.0, -80.0, -60.0])
    rights = np.stack([-np.sin(yaws), np.cos(yaws), np.zeros(3)], axis=1)
    stack = CameraStack(cams)
    assert stack.pinhole
    warped = _warped_crops(stack, centre, rights, 0.9, views, 32).astype(np.float64)
    remapped = _remapped_crops(stack, centre, rights, 0.9, views, 32).astype(np.float64)
    assert warped.shape == remapped.shape == (4, 3, 32, 32, 3)
    # both interpolate bilinearly at 1/32 px: noise crops differ by rounding only
    assert np.abs(warped - remapped).mean() < 0.5 and np.percentile(np.abs(warped - remapped), 99) <= 4
    assert np.corrcoef(warped.ravel(), remapped.ravel())[0, 1] > 0.999
    # views that have the plate behind them are left out by both
    in_front = sum(bool(((behind - c.C) @ c.R[2]) > 1.0) for c in cams)
    assert in_front < 4
    assert len(_warped_crops(stack, behind, rights, 0.9, views, 32)) == in_front
    assert len(_remapped_crops(stack, behind, rights, 0.9, views, 32)) == in_front
