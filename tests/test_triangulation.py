"""Triangulation and ray intersection on constructed cases with known answers."""

import numpy as np

from roadsign_addon.core.camera import Camera, look_at
from roadsign_addon.core.triangulation import intersect_ray_sets, intersect_rays, triangulate

SIGN = np.array([12.0, 7.0, 2.2])


def oblique_cameras(n=4, radius=60.0, height=60.0):
    cams = []
    for i in range(n):
        a = 2 * np.pi * i / n + 0.3
        C = SIGN + [radius * np.cos(a), radius * np.sin(a), height]
        K = [[3000.0, 0, 1000.0], [0, 3000.0, 750.0], [0, 0, 1]]
        cams.append(Camera(f"p{i}.jpg", 2000, 1500, K, [-0.08, 0.01, 0.0004, -0.0002, 0.002],
                           look_at(C, SIGN), C))
    return cams


def test_noise_free_points_come_back_exactly():
    cams = oblique_cameras()
    X = SIGN + np.random.default_rng(0).uniform(-0.4, 0.4, (200, 3))
    uv = np.stack([c.project(X) for c in cams], axis=1)
    tri = triangulate(cams, uv)
    assert tri.ok.all()
    np.testing.assert_allclose(tri.X, X, atol=1e-7)
    assert tri.reprojection_px.max() < 1e-5


def test_pixel_noise_gives_centimetre_error_at_drone_range():
    cams = oblique_cameras()
    rng = np.random.default_rng(1)
    X = SIGN + rng.uniform(-0.4, 0.4, (500, 3))
    uv = np.stack([c.project(X) for c in cams], axis=1) + rng.normal(0, 0.5, (500, 4, 2))
    tri = triangulate(cams, uv)
    err = np.linalg.norm(tri.X - X, axis=1)
    # 0.5 px at 3000 px focal and ~85 m range is ~1.4 cm per view: a few views average it down.
    assert np.median(err) < 0.02
    assert tri.ok.mean() > 0.98


def test_partial_views_and_rejections_are_explained():
    cams = oblique_cameras()
    X = np.vstack([SIGN, SIGN + [0.2, 0, 0], SIGN, SIGN])
    uv = np.stack([c.project(X) for c in cams], axis=1)
    mask = np.ones((4, 4), bool)
    mask[0, 1:] = False           # one view only
    mask[1, 2:] = False           # two views: still fine
    uv[2, 0] += [25.0, 0.0]       # a wrong match in one view
    tri = triangulate(cams, uv, mask)
    assert tri.reason[0] == "fewer than two views"
    assert tri.ok[1] and np.allclose(tri.X[1], X[1], atol=1e-6)
    assert tri.reason[2] == "large reprojection error"
    assert tri.ok[3]


def test_narrow_baseline_is_rejected_for_its_angle():
    C1 = np.array([0.0, 0.0, 80.0])
    C2 = C1 + [0.2, 0.0, 0.0]  # 20 cm baseline at 80 m: ~0.14 degrees
    K = [[3000.0, 0, 1000.0], [0, 3000.0, 750.0], [0, 0, 1]]
    target = np.array([0.0, 0.0, 0.0])
    cams = [Camera(f"{i}", 2000, 1500, K, [], look_at(C, target, up=(0, 1, 0)), C) for i, C in enumerate([C1, C2])]
    uv = np.stack([c.project(target[None]) for c in cams], axis=1)
    tri = triangulate(cams, uv)
    assert tri.angle_deg[0] < 0.2
    assert tri.reason[0] == "small triangulation angle"


def test_a_point_behind_the_cameras_is_rejected():
    cams = [c.replace(dist=[]) for c in oblique_cameras(2)]
    above = SIGN + [0.0, 0.0, 300.0]  # far above drones that look down: negative depth in both
    # Its pinhole image ignoring the sign of the depth, as a mismatched pair of features could give.
    uv = []
    for c in cams:
        xc = c.to_camera(above[None])[0]
        assert xc[2] < 0
        uv.append(c.K[:2, :2] @ (xc[:2] / xc[2]) + c.K[:2, 2])
    tri = triangulate(cams, np.array(uv)[None])
    np.testing.assert_allclose(tri.X[0], above, atol=1e-6)  # the linear solution is that point...
    assert tri.reason[0] == "behind a camera"               # ...and it is refused


def test_rays_through_a_known_point_meet_there():
    rng = np.random.default_rng(2)
    origins = SIGN + rng.normal(0, 50, (6, 3)) + [0, 0, 60]
    dirs = SIGN - origins
    hit = intersect_rays(origins, dirs)
    assert hit.reason == ""
    np.testing.assert_allclose(hit.X, SIGN, atol=1e-9)
    assert hit.rms_distance_m < 1e-9


def test_noisy_rays_meet_near_the_point_with_an_honest_residual():
    rng = np.random.default_rng(3)
    origins = SIGN + rng.normal(0, 50, (8, 3)) + [0, 0, 60]
    dirs = (SIGN + rng.normal(0, 0.05, (8, 3))) - origins
    hit = intersect_rays(origins, dirs)
    assert np.linalg.norm(hit.X - SIGN) < 0.1
    assert 0.005 < hit.rms_distance_m < 0.1


def test_parallel_rays_are_reported_not_nan():
    origins = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]])
    dirs = np.array([[0.0, 0, 1], [0.0, 0, 1], [0.0, 0, 1]])
    hit = intersect_rays(origins, dirs)
    assert hit.reason == "rays are parallel"
    assert np.all(np.isfinite(hit.X))
    assert intersect_rays(origins[:1], dirs[:1]).reason == "fewer than two rays"


def test_many_ray_sets_at_once_match_one_at_a_time():
    rng = np.random.default_rng(4)
    origins = SIGN + rng.normal(0, 50, (5, 3, 3)) + [0, 0, 60]
    dirs = (SIGN + rng.normal(0, 0.05, (5, 3, 3))) - origins
    origins[2], dirs[2] = [[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]], [[0.0, 0, 1]] * 3   # a parallel set
    X, rms, ok = intersect_ray_sets(origins, dirs)
    for k in range(5):
        one = intersect_rays(origins[k], dirs[k])
        assert ok[k] == (one.reason == "")
        np.testing.assert_allclose(X[k], one.X, atol=1e-9)
        assert abs(rms[k] - one.rms_distance_m) < 1e-12
    assert ok.sum() == 4 and np.all(np.isfinite(X))
