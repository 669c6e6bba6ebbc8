"""Matching inside boxes: keypoints land in photo pixels, and the epipolar filter removes wrong pairs."""

import cv2
import numpy as np

from roadsign_addon.core.camera import Camera, look_at
from roadsign_addon.core.matching import (Features, crop_window, epipolar_mask, extract_features,
                                          fundamental_matrices, fundamental_matrix, ratio_matches,
                                          sampson_distance)


def two_cameras():
    target = np.array([0.0, 0.0, 2.0])
    K = [[2500.0, 0, 960.0], [0, 2500.0, 540.0], [0, 0, 1]]
    dist = [-0.05, 0.01, 0.0002, -0.0001, 0.0]
    cams = []
    for i, C in enumerate([[-30.0, -40.0, 50.0], [25.0, -45.0, 55.0]]):
        cams.append(Camera(f"{i}.jpg", 1920, 1080, K, dist, look_at(C, target), C))
    return cams


def test_true_matches_have_zero_sampson_distance_and_false_ones_do_not():
    c1, c2 = two_cameras()
    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, (100, 3)) + [0, 0, 2]
    uv1, uv2 = c1.project(X), c2.project(X)
    F = fundamental_matrix(c1, c2)
    d_true = sampson_distance(F, c1.undistort(uv1), c2.undistort(uv2))
    assert d_true.max() < 1e-6
    shuffled = uv2[rng.permutation(100)]
    mask = epipolar_mask(c1, c2, uv1, shuffled, max_px=2.0)
    assert mask.mean() < 0.2
    assert epipolar_mask(c1, c2, uv1, uv2).all()


def test_many_camera_pairs_at_once_give_each_pair_its_own_distances():
    c1, c2 = two_cameras()
    c3 = Camera("2.jpg", 1920, 1080, c1.K, [], look_at([40.0, 30.0, 45.0], [0.0, 0.0, 2.0]), [40.0, 30.0, 45.0])
    firsts, seconds = [c1, c2, c3, c3], [c2, c1, c1, c2]
    F = fundamental_matrices(firsts, seconds)
    np.testing.assert_allclose(F, [fundamental_matrix(a, b) for a, b in zip(firsts, seconds)], rtol=1e-12)
    rng = np.random.default_rng(1)
    X = rng.uniform(-1, 1, (4, 3)) + [0, 0, 2]
    u1 = np.array([a.undistort(a.project(x[None]))[0] for a, x in zip(firsts, X)])
    u2 = np.array([b.undistort(b.project(x[None]))[0] for b, x in zip(seconds, X)]) + [2.0, -1.0]
    one_by_one = [sampson_distance(F[k], u1[k:k + 1], u2[k:k + 1])[0] for k in range(4)]
    np.testing.assert_allclose(sampson_distance(F, u1, u2), one_by_one, rtol=1e-12)
    assert max(one_by_one) > 0.5   # off their epipolar lines, so the comparison means something


def test_sampson_distance_is_in_pixels():
    c1, c2 = two_cameras()
    X = np.array([[0.1, 0.2, 2.3]])
    u1, u2 = c1.undistort(c1.project(X)), c2.undistort(c2.project(X))
    F = fundamental_matrix(c1, c2)
    line = F @ np.append(u1[0], 1.0)
    normal = line[:2] / np.linalg.norm(line[:2])
    moved = u2 + 3.0 * normal  # 3 px straight off the epipolar line
    d = sampson_distance(F, u1, moved)[0]
    assert 1.4 < d < 2.2  # Sampson splits the error between both images: about 3 / sqrt(2)


def textured_photo(seed=0, size=(600, 800)):
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur((rng.random(size) * 255).astype(np.uint8), (0, 0), 2.0)
    return cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX)


def test_keypoints_of_a_shifted_upsampled_crop_map_back_to_photo_pixels():
    img = textured_photo()
    shift = np.array([7.0, 4.0])
    M = np.float32([[1, 0, shift[0]], [0, 1, shift[1]]])
    moved = cv2.warpAffine(img, M, (img.shape[1], img.shape[0]))
    box = [300, 200, 330, 228]  # 30 px: gets upsampled
    a = extract_features(img, box)
    b = extract_features(moved, [box[0] + 7, box[1] + 4, box[2] + 7, box[3] + 4])
    assert len(a) > 5 and len(b) > 5
    pairs = ratio_matches(a, b)
    assert len(pairs) > 5
    offsets = b.uv[pairs[:, 1]] - a.uv[pairs[:, 0]]
    np.testing.assert_allclose(np.median(offsets, axis=0), shift, atol=0.15)
    # Every keypoint lies inside the searched window.
    x0, y0, x1, y1 = crop_window(box, img.shape[1], img.shape[0])
    assert (a.uv[:, 0] >= x0 - 0.5).all() and (a.uv[:, 0] <= x1 - 0.5).all()


def test_ratio_test_and_unique_targets():
    rng = np.random.default_rng(1)
    d = rng.random((5, 128)).astype(np.float32)
    a = Features(np.zeros((3, 2)), d[[0, 1, 1]])     # two features claim the same target
    b = Features(np.zeros((5, 2)), d)
    pairs = ratio_matches(a, b)
    assert sorted(pairs[:, 1].tolist()) == [0, 1]
    ambiguous = Features(np.zeros((2, 2)), np.vstack([d[0], d[0]]))
    assert len(ratio_matches(Features(np.zeros((1, 2)), d[:1]), ambiguous)) == 0


def test_ratio_matches_agree_with_brute_force_distances():
    # The matrix-product distances must give exactly the brute-force answer: same nearest
    # neighbour, same ratio decisions, same winner of every contested target.
    rng = np.random.default_rng(4)
    raw = rng.random((120, 128)).astype(np.float32) ** 3
    desc = np.sqrt(raw / raw.sum(axis=1, keepdims=True))
    noisy = np.abs(desc[rng.permutation(120)[:90]] + rng.normal(0, 0.03, (90, 128))).astype(np.float32)
    a, b = Features(np.zeros((120, 2)), desc), Features(np.zeros((90, 2)), noisy)
    d2 = ((desc[:, None, :].astype(np.float64) - noisy[None].astype(np.float64)) ** 2).sum(axis=2)
    order = np.argsort(d2, axis=1)
    rows = np.arange(len(desc))
    best, second = d2[rows, order[:, 0]], d2[rows, order[:, 1]]
    passing = np.flatnonzero(np.sqrt(best) < 0.8 * np.sqrt(second))
    expected = {}
    for i in sorted(passing, key=lambda i: best[i]):
        expected.setdefault(int(order[i, 0]), int(i))   # the nearer claimant keeps a target
    pairs = ratio_matches(a, b, 0.8)
    assert 40 < len(pairs) <= 90
    assert sorted(map(tuple, pairs.tolist())) == sorted((i, j) for j, i in expected.items())
