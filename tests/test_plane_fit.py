"""Vertical plane fitting on points of a known plate with noise and outliers."""

import numpy as np

from roadsign_addon.core.plane_fit import fit_plane_paper, fit_vertical_plane


def plate_points(yaw_deg, n=200, noise=0.005, outliers=0, seed=0, centre=(5.0, -3.0, 2.2)):
    rng = np.random.default_rng(seed)
    t = np.radians(yaw_deg)
    normal = np.array([np.cos(t), np.sin(t), 0.0])
    u = np.array([-np.sin(t), np.cos(t), 0.0])
    s = rng.uniform(-0.4, 0.4, (n, 2))
    P = np.asarray(centre) + s[:, :1] * u + s[:, 1:] * [0, 0, 1] + rng.normal(0, noise, (n, 1)) * normal
    if outliers:
        P = np.vstack([P, np.asarray(centre) + rng.uniform(-1.5, 1.5, (outliers, 3))])
    return P, normal


def angle_deg(a, b):
    return np.degrees(np.arccos(np.clip(np.dot(a, b), -1, 1)))


def test_recovers_a_noisy_plate_with_outliers():
    for yaw in (0.0, 37.0, 90.0, 151.0, -120.0):
        P, normal = plate_points(yaw, outliers=60, seed=int(yaw) % 7)
        cams = P[:200].mean(0) + 50 * normal + [0, 0, 60]
        plane = fit_vertical_plane(P, cams)
        assert angle_deg(plane.normal, normal) < 1.0, yaw
        assert plane.flags == ()
        assert plane.inliers[:200].mean() > 0.95
        assert plane.inliers[200:].mean() < 0.3
        assert plane.rms_m < 0.01


def test_normal_points_toward_the_cameras_that_saw_the_face():
    P, normal = plate_points(30.0)
    behind = P.mean(0) - 40 * normal + [0, 0, 50]
    plane = fit_vertical_plane(P, behind[None])
    np.testing.assert_allclose(plane.normal, -normal, atol=0.02)
    assert plane.normal[2] == 0.0


def test_blob_and_tiny_spreads_are_flagged():
    rng = np.random.default_rng(4)
    blob = rng.normal(0, 0.3, (100, 3))
    assert "weak_consensus" in fit_vertical_plane(blob).flags
    tiny = rng.normal(0, 0.01, (20, 3))
    assert "degenerate_spread" in fit_vertical_plane(tiny).flags
    few = plate_points(10.0, n=4)[0]
    assert "few_points" in fit_vertical_plane(few).flags


def test_plane_axes_are_horizontal_and_up():
    P, normal = plate_points(64.0)
    plane = fit_vertical_plane(P)
    u, v = plane.axes()
    np.testing.assert_allclose(v, [0, 0, 1], atol=1e-12)
    assert abs(u @ plane.normal) < 1e-12 and abs(u[2]) < 1e-12


def test_the_papers_plane_cannot_stand_vertical():
    P, normal = plate_points(20.0, noise=0.002)
    paper = fit_plane_paper(P, P.mean(0) + 50 * normal)
    ours = fit_vertical_plane(P, P.mean(0) + 50 * normal)
    # z = ax + by + c has the normal (a, b, -1): on a vertical plate with 2 mm of noise it
    # leans degrees off vertical and misses the points by several times their noise.
    assert abs(paper.normal[2]) > np.sin(np.radians(1.0))
    assert paper.rms_m > 3 * ours.rms_m
    assert ours.normal[2] == 0.0 and angle_deg(ours.normal, normal) < 0.2
    assert angle_deg(ours.normal, normal) < angle_deg(paper.normal, normal)
