"""Fitting a plate's outline to its boxes: the analytic Jacobian and the recovered plate."""

import numpy as np
import pytest

from roadsign_addon.core.camera import Camera, look_at
from roadsign_addon.core.outline_fit import (CameraStack, PlateResiduals, fit_plate, fitting_outline,
                                             plate_outline_world, predicted_boxes)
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
