"""Fitting a plate's outline to its boxes: the analytic Jacobian and the recovered plate."""

import numpy as np
import pytest

from roadsign_addon.core.camera import Camera, look_at
from roadsign_addon.core.outline_fit import (CameraStack, PlateResiduals, fit_plate, fitting_outline,
                                             measured_edges, plate_box_rms_px, plate_outline_world,
                                             predicted_boxes)
from roadsign_addon.core.plane_fit import SignPlane

CENTRE = np.array([2.0, -1.0, 2.6])
YAW = np.radians(30.0)
NORMAL = np.array([np.cos(YAW), np.sin(YAW), 0.0])


def cameras(dist=()):
    """Oblique views from in front of the plate, spread over 100 degrees of azimuth."""
    cams = []
    for k, az in enumerate(np.radians([-20.0, 5.0, 40.0, 80.0])):
        C = CENTRE + 30.0 * np.array([np.cos(YAW + az - np.radians(30)), np.sin(YAW + az - np.radians(30)), 0.9])
        K = [[2400.0, 0.0, 801.3], [0.0, 2400.0, 598.7], [0.0, 0.0, 1.0]]
        cams.append(Camera(f"v{k}.jpg", 1600, 1200, K, list(dist), look_at(C, CENTRE), C))
    return cams


def true_boxes(cams, sign_class="mandatory", size=0.4):
    return predicted_boxes(cams, plate_outline_world(fitting_outline(sign_class), CENTRE, NORMAL, size))


def finite_difference(f, p, h=1e-6):
    return np.stack([(f(p + h * e) - f(p - h * e)) / (2 * h) for e in np.eye(len(p))], axis=1)


@pytest.mark.parametrize("fit_yaw, with_plane", [(True, False), (False, False), (True, True)])
def test_the_jacobian_is_the_derivative_of_the_residuals(fit_yaw, with_plane):
    cams = cameras()
    plane = SignPlane(NORMAL, float(NORMAL @ CENTRE) + 0.01, np.ones(1, bool), 0.0) if with_plane else None
    model = PlateResiduals("warning", CameraStack(cams), true_boxes(cams, "warning", 0.7) + 1.5, fit_yaw,
                           YAW - 0.05, plane=plane, yaw_sigma=np.radians(3.0) if with_plane else None)
    # Away from the start so every edge's extreme outline point is a clear one.
    p = np.array([*(CENTRE + [0.03, -0.02, 0.01]), 0.66] + ([YAW + 0.04] if fit_yaw else []))
    np.testing.assert_allclose(model.jacobian(p), finite_difference(model.residual, p), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("dist", [(), (-0.08, 0.02, 0.0, 0.0, 0.0)], ids=["pinhole", "distorted"])
def test_fit_plate_recovers_the_plate_its_boxes_came_from(dist):
    cams = cameras(dist)
    fit = fit_plate("mandatory", cams, true_boxes(cams), CENTRE + [0.2, 0.1, -0.1],
                    np.array([np.cos(YAW + 0.2), np.sin(YAW + 0.2), 0.0]), fit_yaw=True)
    assert np.linalg.norm(fit.centre - CENTRE) < 2e-3
    assert abs(fit.size_m - 0.4) < 2e-3
    assert np.degrees(np.arccos(np.clip(fit.normal @ NORMAL, -1, 1))) < 0.5
    assert fit.rms_px < 0.05


def test_box_edges_on_the_photo_border_are_not_measured():
    cams = cameras()[:2]
    boxes = np.array([[0.4, 100.0, 40.0, 1199.0], [10.0, 0.0, 1598.6, 50.0]])
    np.testing.assert_array_equal(measured_edges(cams, boxes), [[False, True, True, False], [True, False, False, True]])


def test_a_plate_running_out_of_a_photo_is_fitted_from_its_measured_edges():
    cams = cameras()
    boxes = true_boxes(cams)
    # The first photo sees the plate cut by its left border: the box ends there, not at the plate.
    shift = boxes[0, 0] + 6.0
    cams[0] = Camera(cams[0].name, cams[0].width, cams[0].height, cams[0].K - np.array([[0, 0, shift], [0, 0, 0], [0, 0, 0]]),
                     [], cams[0].R, cams[0].C)
    boxes = true_boxes(cams)
    assert boxes[0, 0] < 0
    boxes[0, 0] = 0.0
    fit = fit_plate("mandatory", cams, boxes, CENTRE + [0.2, 0.1, -0.1],
                    np.array([np.cos(YAW + 0.2), np.sin(YAW + 0.2), 0.0]), fit_yaw=True)
    assert np.linalg.norm(fit.centre - CENTRE) < 2e-3 and abs(fit.size_m - 0.4) < 2e-3
    assert plate_box_rms_px("mandatory", cams, boxes, CENTRE, NORMAL, 0.4) < 1e-6


def test_box_rms_is_small_for_one_plate_large_for_boxes_of_two_and_spares_one_odd_box():
    cams = cameras()
    boxes = true_boxes(cams)
    assert plate_box_rms_px("mandatory", cams, boxes, CENTRE, NORMAL, 0.4) < 1e-6
    # Two photos' boxes from a plate 1.5 m away: no one plate explains them.
    other = predicted_boxes(cams, plate_outline_world(fitting_outline("mandatory"), CENTRE + [0, 0, 1.5], NORMAL, 0.4))
    mixed = np.vstack([boxes[:2], other[2:]])
    assert plate_box_rms_px("mandatory", cams, mixed, CENTRE, NORMAL, 0.4) > 10.0
    # One odd box among four is left out.
    odd = boxes.copy()
    odd[3] = other[3]
    assert plate_box_rms_px("mandatory", cams, odd, CENTRE, NORMAL, 0.4) < 1e-6
    assert plate_box_rms_px("mandatory", cams[:3], mixed[:3], CENTRE, NORMAL, 0.4) > 10.0


def test_a_fisheye_camera_with_zero_coefficients_still_bends_rays():
    K = np.array([[900.0, 0, 800], [0, 900.0, 600], [0, 0, 1]])
    C = np.array([30.0, -5.0, 25.0])
    cam = Camera("f.jpg", 1600, 1200, K, [0.0, 0.0, 0.0, 0.0], look_at(C, CENTRE), C, model="fisheye")
    stack = CameraStack([cam])
    assert not stack.pinhole
    X = CENTRE + np.array([[0.0, 0.0, 0.0], [6.0, 4.0, 3.0]])
    np.testing.assert_allclose(stack.project(X)[0], cam.project(X), atol=1e-9)
    # The equidistant lens maps the angle off the axis, theta, to f theta (a pinhole: f tan theta).
    x_cam = cam.R @ (X[1] - C)
    theta = np.arctan(np.hypot(x_cam[0], x_cam[1]) / x_cam[2])
    got = stack.project(X)[0, 1] - K[:2, 2]
    assert np.hypot(*got) == pytest.approx(900.0 * theta, abs=1e-6)
    assert np.hypot(*got) < 900.0 * np.tan(theta) - 1.0


def test_pinhole_box_residuals_equal_the_general_projection_even_behind_a_camera():
    cams = cameras()
    # A fifth camera behind the plate's centre looking away from it: its box is undefined.
    away = CENTRE - 3.0 * NORMAL
    cams.append(Camera("behind.jpg", 1600, 1200, cams[0].K, [], look_at(away, away - NORMAL), away))
    stack = CameraStack(cams)
    assert stack.pinhole
    boxes = np.nan_to_num(true_boxes(cams[:4]), nan=0.0)
    boxes = np.vstack([boxes, [[700.0, 500.0, 760.0, 560.0]]])
    model = PlateResiduals("prohibitory", stack, boxes, True, YAW)
    p = np.array([*(CENTRE + [0.05, 0.0, -0.02]), 0.45, YAW - 0.1])
    general = predicted_boxes(cams, model.outline(p)[0])
    assert np.isnan(general[4]).all() and np.isfinite(general[:4]).all()
    expected = np.where(model.measured, np.nan_to_num((general - boxes).ravel() / 2.0, nan=1e3), 0.0)
    np.testing.assert_allclose(model.box_residual(p), expected, rtol=1e-12, atol=1e-9)
    assert np.all(model.jacobian(p).reshape(5, 4, -1)[4] == 0.0)
