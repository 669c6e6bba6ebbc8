"""Point correspondences between two photos of one sign: SIFT inside the boxes, ratio test, epipolar filter.

Only the detected box (plus a margin) is searched, which is what makes matching fast enough per
sign; boxes of 20-40 px are upsampled first because SIFT finds few stable keypoints that small.
With known poses, a correct match must lie near its epipolar line; the Sampson distance tests
that in pixels (the paper uses the ratio test alone).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .camera import Camera

LOWE_RATIO = 0.8          # the paper's d1/d2 threshold
BOX_MARGIN = 0.25         # of the box size, on every side
MIN_CROP_PX = 64          # a crop's shorter side is upsampled to at least this
MAX_UPSAMPLE = 4.0


@dataclass(frozen=True, eq=False)
class Features:
    """Keypoints ``uv [N, 2]`` in the photo's own pixels and descriptors ``[N, 128]`` float32."""

    uv: np.ndarray
    descriptors: np.ndarray

    def __len__(self) -> int:
        return len(self.uv)


def crop_window(box, width: int, height: int, margin: float = BOX_MARGIN) -> tuple[int, int, int, int]:
    """The integer pixel window ``(x0, y0, x1, y1)`` (exclusive end) around ``box`` with a margin."""
    x1, y1, x2, y2 = (float(v) for v in box)
    mx, my = margin * (x2 - x1), margin * (y2 - y1)
    x0 = int(np.floor(max(0.0, x1 - mx)))
    y0 = int(np.floor(max(0.0, y1 - my)))
    xe = int(np.ceil(min(width - 1.0, x2 + mx))) + 1
    ye = int(np.ceil(min(height - 1.0, y2 + my))) + 1
    return x0, y0, max(xe, x0 + 1), max(ye, y0 + 1)


def extract_features(gray: np.ndarray, box, margin: float = BOX_MARGIN, root_sift: bool = True,
                     min_crop_px: int = MIN_CROP_PX) -> Features:
    """SIFT features inside ``box`` ``[x1, y1, x2, y2]`` (pixels) of a grey photo ``[H, W]`` uint8.

    RootSIFT (L1-normalise, square root) makes Euclidean matching behave like the Hellinger
    kernel, which matches better at no cost. Keypoints are mapped back to photo pixels
    (our convention: (0, 0) is the centre of the top-left pixel, as is OpenCV's).
    """
    import cv2

    h, w = gray.shape[:2]
    x0, y0, x1, y1 = crop_window(box, w, h, margin)
    crop = gray[y0:y1, x0:x1]
    scale = float(np.clip(min_crop_px / max(1, min(crop.shape[:2])), 1.0, MAX_UPSAMPLE))
    if scale > 1.0:
        crop = cv2.resize(crop, None, fx=scale, fy=scale, interpolation=cv2.INTER_CUBIC)
    sift = cv2.SIFT_create()
    keypoints, desc = sift.detectAndCompute(crop, None)
    if desc is None or not keypoints:
        return Features(np.zeros((0, 2)), np.zeros((0, 128), np.float32))
    pts = np.array([k.pt for k in keypoints], dtype=np.float64)
    # Resizing by s maps pixel centre i to s * (i + 0.5) - 0.5.
    uv = (pts + 0.5) / scale - 0.5 + [x0, y0]
    desc = desc.astype(np.float32)
    if root_sift:
        desc /= desc.sum(axis=1, keepdims=True).clip(1e-7)
        desc = np.sqrt(desc)
    return Features(uv, desc)


def ratio_matches(a: Features, b: Features, ratio: float = LOWE_RATIO) -> np.ndarray:
    """Brute-force 2-NN matches ``[M, 2]`` (indices into a, b) passing Lowe's ratio test.

    A match is kept when ``d1 < ratio * d2``; each feature of ``b`` is used at most once
    (the nearer of two claimants wins), so one keypoint never triangulates twice.
    """
    if len(a) == 0 or len(b) < 2:
        return np.zeros((0, 2), int)
    # Squared distances as |a|^2 + |b|^2 - 2 a.b: one matrix product instead of an [Na, Nb, 128]
    # difference array (float64, so the cancellation costs nothing the ratio test would notice).
    A, B = a.descriptors.astype(np.float64), b.descriptors.astype(np.float64)
    d2 = np.einsum("ij,ij->i", A, A)[:, None] + np.einsum("ij,ij->i", B, B)[None] - 2.0 * (A @ B.T)
    np.maximum(d2, 0.0, out=d2)
    rows = np.arange(len(a))
    two = np.argpartition(d2, 1, axis=1)[:, :2]        # the two nearest, in either order
    near = d2[rows[:, None], two]
    first = np.argmin(near, axis=1)
    nearest = two[rows, first]
    best, second = near[rows, first], near[rows, 1 - first]
    keep = np.sqrt(best) < ratio * np.sqrt(second)
    pairs = np.column_stack([rows[keep], nearest[keep]])
    dist = best[keep]
    # Unique targets: sort by distance, keep the first claimant of each b index.
    by_dist = np.argsort(dist, kind="stable")
    _, first = np.unique(pairs[by_dist, 1], return_index=True)
    return pairs[by_dist[np.sort(first)]]


def fundamental_matrix(cam1: Camera, cam2: Camera) -> np.ndarray:
    """``F`` with ``x2^T F x1 = 0`` for *undistorted* pixels of ``cam1`` and ``cam2``."""
    return fundamental_matrices([cam1], [cam2])[0]


def fundamental_matrices(cams1: list[Camera], cams2: list[Camera]) -> np.ndarray:
    """``F [P, 3, 3]`` of each camera pair ``(cams1[p], cams2[p])``, as ``fundamental_matrix``."""
    R1, R2 = np.stack([c.R for c in cams1]), np.stack([c.R for c in cams2])
    C1, C2 = np.stack([c.C for c in cams1]), np.stack([c.C for c in cams2])
    R = R2 @ R1.transpose(0, 2, 1)
    t = np.einsum("pij,pj->pi", R2, C1 - C2)
    tx = np.zeros((len(t), 3, 3))
    tx[:, 0, 1], tx[:, 0, 2], tx[:, 1, 2] = -t[:, 2], t[:, 1], -t[:, 0]
    tx -= tx.transpose(0, 2, 1)
    K1_inv = np.stack([c.K_inv for c in cams1])
    K2_inv = np.stack([c.K_inv for c in cams2])
    return K2_inv.transpose(0, 2, 1) @ (tx @ R) @ K1_inv


def sampson_distance(F: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """First-order geometric (Sampson) distance, in pixels, of matches ``x1 [M, 2]`` <-> ``x2 [M, 2]``.

    ``sqrt((x2^T F x1)^2 / ((F x1)_1^2 + (F x1)_2^2 + (F^T x2)_1^2 + (F^T x2)_2^2))``; ``F`` is one
    ``[3, 3]`` for all matches or one per match ``[M, 3, 3]``.
    """
    h1 = np.hstack([x1, np.ones((len(x1), 1))])
    h2 = np.hstack([x2, np.ones((len(x2), 1))])
    F = np.asarray(F, dtype=np.float64)
    Fx1 = (F @ h1[:, :, None])[..., 0]
    Ftx2 = (np.swapaxes(F, -1, -2) @ h2[:, :, None])[..., 0]
    num = (h2 * Fx1).sum(axis=1) ** 2
    den = Fx1[:, 0] ** 2 + Fx1[:, 1] ** 2 + Ftx2[:, 0] ** 2 + Ftx2[:, 1] ** 2
    return np.sqrt(num / np.maximum(den, 1e-300))


def epipolar_mask(cam1: Camera, cam2: Camera, uv1: np.ndarray, uv2: np.ndarray,
                  max_px: float = 2.0) -> np.ndarray:
    """Which matches of distorted pixels ``uv1 [M, 2]`` / ``uv2 [M, 2]`` fit the known poses."""
    if len(uv1) == 0:
        return np.zeros(0, bool)
    F = fundamental_matrix(cam1, cam2)
    return sampson_distance(F, cam1.undistort(uv1), cam2.undistort(uv2)) <= max_px


def match_pair(cam1: Camera, f1: Features, cam2: Camera, f2: Features, ratio: float = LOWE_RATIO,
               epipolar_px: float | None = 2.0) -> np.ndarray:
    """Matches ``[M, 2]`` between two photos' features: ratio test, then (unless None) epipolar."""
    pairs = ratio_matches(f1, f2, ratio)
    if epipolar_px is None or len(pairs) == 0:
        return pairs
    keep = epipolar_mask(cam1, cam2, f1.uv[pairs[:, 0]], f2.uv[pairs[:, 1]], epipolar_px)
    return pairs[keep]
