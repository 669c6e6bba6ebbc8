"""The camera model: projection agrees with OpenCV, and every inverse undoes its forward map."""

import cv2
import numpy as np
import pytest

from roadsign_addon.core.camera import Camera, checked_rotation, distort, look_at, undistort
from roadsign_addon.core.errors import InputError

BROWN = [-0.21, 0.09, 0.0012, -0.0008, -0.018]
RATIONAL = [0.3, -0.05, 0.001, 0.0005, 0.002, 0.35, -0.04, 0.003]
FISHEYE = [0.04, -0.012, 0.003, -0.0004]


def make_camera(model="brown", dist=BROWN, skew=0.0):
    R = look_at([3.0, -40.0, 60.0], [10.0, 5.0, 0.0])
    K = [[2400.0, skew, 2011.3], [0.0, 2410.0, 1496.8], [0.0, 0.0, 1.0]]
    return Camera("photo.jpg", 4000, 3000, K, dist, R, [3.0, -40.0, 60.0], model=model)


def ground_points(n=2000, seed=0):
    rng = np.random.default_rng(seed)
    X = np.column_stack([rng.uniform(-30, 50, n), rng.uniform(-20, 40, n), rng.uniform(0, 15, n)])
    return X


@pytest.mark.parametrize("model,dist", [("brown", BROWN), ("rational", RATIONAL)])
def test_projection_matches_opencv(model, dist):
    cam = make_camera(model, dist)
    X = ground_points()
    rvec, _ = cv2.Rodrigues(cam.R)
    tvec = -cam.R @ cam.C
    want, _ = cv2.projectPoints(X, rvec, tvec, cam.K, np.asarray(dist, float))
    got = cam.project(X)
    np.testing.assert_allclose(got, want.reshape(-1, 2), atol=1e-6)


def test_fisheye_projection_matches_opencv():
    cam = make_camera("fisheye", FISHEYE)
    X = ground_points()
    rvec, _ = cv2.Rodrigues(cam.R)
    tvec = (-cam.R @ cam.C).reshape(1, 1, 3)
    want, _ = cv2.fisheye.projectPoints(X.reshape(-1, 1, 3), rvec.reshape(1, 1, 3), tvec, cam.K,
                                        np.asarray(FISHEYE, float))
    np.testing.assert_allclose(cam.project(X), want.reshape(-1, 2), atol=1e-6)


def test_skew_enters_the_projection():
    X = ground_points(50)
    straight = make_camera(dist=[]).project(X)
    skewed = make_camera(dist=[], skew=3.5).project(X)
    xn = make_camera(dist=[]).to_camera(X)
    np.testing.assert_allclose(skewed[:, 0] - straight[:, 0], 3.5 * xn[:, 1] / xn[:, 2], atol=1e-9)


@pytest.mark.parametrize("model,dist", [("brown", BROWN), ("rational", RATIONAL), ("fisheye", FISHEYE),
                                        ("brown", BROWN + [0.004])])
def test_undistort_inverts_distort_to_the_corners(model, dist):
    # A grid out to the corners of the photo, where radial terms are largest.
    x, y = np.meshgrid(np.linspace(-0.85, 0.85, 41), np.linspace(-0.62, 0.62, 31))
    xn = np.column_stack([x.ravel(), y.ravel()])
    back = undistort(distort(xn, dist, model), dist, model)
    np.testing.assert_allclose(back, xn, atol=1e-12)


def test_ray_and_unproject_land_back_on_the_point():
    cam = make_camera()
    X = ground_points()
    uv, depth = cam.project(X, return_depth=True)
    np.testing.assert_allclose(cam.unproject(uv, depth), X, atol=1e-8)
    origins, dirs = cam.ray(uv)
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=1), 1.0, atol=1e-12)
    # The point lies on its ray: the component of X - C across the ray vanishes.
    v = X - origins
    across = v - (v * dirs).sum(1, keepdims=True) * dirs
    assert np.abs(across).max() < 1e-8


def test_undistorted_pixels_follow_the_pinhole():
    cam = make_camera()
    X = ground_points(300)
    pinhole = cam.replace(dist=np.zeros(5))
    np.testing.assert_allclose(cam.undistort(cam.project(X)), pinhole.project(X), atol=1e-8)


def test_projection_matrix_equals_distortion_free_projection():
    cam = make_camera(dist=[])
    X = ground_points(100)
    h = np.hstack([X, np.ones((len(X), 1))]) @ cam.P.T
    np.testing.assert_allclose(h[:, :2] / h[:, 2:], cam.project(X), atol=1e-8)


def test_points_behind_the_camera_do_not_project():
    cam = make_camera()
    behind = cam.C - 10 * cam.viewing_direction
    uv, depth = cam.project(behind[None], return_depth=True)
    assert depth[0] < 0 and np.all(np.isnan(uv))
    assert not cam.sees(behind[None])[0]


def test_sees_uses_the_pixel_centre_convention():
    cam = make_camera(dist=[])
    # Pixel centres of the first and last pixel lie inside; half a pixel further does not.
    corners = np.array([[0.0, 0.0], [cam.width - 1.0, cam.height - 1.0], [-0.6, 10.0], [cam.width - 0.4, 10.0]])
    X = cam.unproject(corners, np.full(4, 50.0))
    assert cam.sees(X).tolist() == [True, True, False, False]


def test_camera_refuses_bad_values():
    good = make_camera()
    with pytest.raises(ValueError, match="non-finite"):
        good.replace(C=[0.0, np.nan, 1.0])
    with pytest.raises(ValueError, match="orthonormal"):
        good.replace(R=good.R * 1.01)
    with pytest.raises(ValueError, match="reflection"):
        good.replace(R=-good.R)
    with pytest.raises(ValueError, match="unknown distortion model"):
        good.replace(model="division")
    with pytest.raises(ValueError, match="6 distortion coefficients"):
        good.replace(model="fisheye", dist=np.zeros(6))
    with pytest.raises(ValueError, match="positive"):
        good.replace(width=0)


def test_checked_rotation_names_the_element_and_cleans_rounding():
    R = look_at([0, 0, 10], [1, 2, 0])
    rounded = np.round(R, 9)
    clean = checked_rotation(rounded, "cams.xml", "Photo[3]/Pose/Rotation")
    assert np.abs(clean @ clean.T - np.eye(3)).max() < 1e-15
    assert np.abs(clean - R).max() < 1e-8
    with pytest.raises(InputError) as err:
        checked_rotation(R * 2, "cams.xml", "Photo[3]/Pose/Rotation")
    assert str(err.value).startswith("cams.xml: Photo[3]/Pose/Rotation: rotation is not orthonormal")


def test_closed_form_inverse_of_k_with_skew():
    cam = make_camera(skew=3.7)
    np.testing.assert_allclose(cam.K_inv @ cam.K, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(cam.K_inv, np.linalg.inv(cam.K), rtol=1e-12, atol=1e-15)
    assert cam.K_inv is cam.K_inv and not cam.K_inv.flags.writeable


@pytest.mark.parametrize("cams", [
    [make_camera("brown", BROWN), make_camera("brown", [0.1, -0.02]), make_camera("brown", BROWN + [0.004])],
    [make_camera("brown", BROWN), make_camera("rational", RATIONAL), make_camera("fisheye", FISHEYE)],
    [make_camera("brown", []), make_camera("brown", [])],
])
def test_a_camera_stack_projects_as_each_camera_does(cams):
    from roadsign_addon.core.outline_fit import CameraStack

    X = ground_points(300)
    got = CameraStack(cams).project(X)
    for v, cam in enumerate(cams):
        np.testing.assert_allclose(got[v], cam.project(X), rtol=0, atol=1e-9)
