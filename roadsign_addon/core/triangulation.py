"""3D points from 2D observations in photos with known poses: multi-view DLT and ray intersection.

Observations arrive as pixels; each is undistorted and taken through ``K^-1`` first, so the
linear system is built in normalised camera coordinates (values near 1): that is the
conditioning Hartley's normalisation buys, and it makes lens distortion harmless.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .camera import Camera


@dataclass(frozen=True, eq=False)
class Triangulated:
    """Points ``X [N, 3]`` with their quality and why any were rejected.

    ``reprojection_px [N]``: the largest reprojection error over the point's views;
    ``angle_deg [N]``: the largest angle between two of its viewing rays;
    ``ok [N]``: passed every check; ``reason [N]``: "" when ok, else the first failed check.
    """

    X: np.ndarray
    reprojection_px: np.ndarray
    angle_deg: np.ndarray
    ok: np.ndarray
    reason: np.ndarray


def normalized_observations(cameras: list[Camera], uv: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Pixels ``uv [N, V, 2]`` seen by ``cameras[v]`` where ``mask [N, V]`` -> normalised coordinates."""
    xn = np.full(uv.shape, np.nan)
    for v, cam in enumerate(cameras):
        rows = mask[:, v]
        if rows.any():
            xn[rows, v] = cam.undistort_normalized(uv[rows, v])
    return xn


def triangulate(cameras: list[Camera], uv: np.ndarray, mask: np.ndarray | None = None,
                max_reprojection_px: float = 2.0, min_angle_deg: float = 1.0) -> Triangulated:
    """Triangulate ``N`` points, each seen in a subset of ``V`` cameras.

    ``uv [N, V, 2]`` pixels, ``mask [N, V]`` which views observe each point (default: all).
    A point is rejected when it has fewer than two views, lies behind any of its cameras,
    reprojects worse than ``max_reprojection_px`` in any view, or all its rays meet at less
    than ``min_angle_deg`` (depth is then unconstrained).
    """
    uv = np.asarray(uv, dtype=np.float64)
    N, V = uv.shape[:2]
    mask = np.ones((N, V), bool) if mask is None else np.asarray(mask, bool)
    mask = mask & np.all(np.isfinite(uv), axis=2)
    xn = normalized_observations(cameras, uv, mask)
    mask = mask & np.all(np.isfinite(xn), axis=2)

    # Rows x * P3 - P1 and y * P3 - P2 of the normalised camera P = [R | -R C].
    P = np.stack([np.hstack([c.R, (-c.R @ c.C)[:, None]]) for c in cameras])  # [V, 3, 4]
    A = np.zeros((N, V, 2, 4))
    A[:, :, 0] = xn[..., 0:1] * P[None, :, 2] - P[None, :, 0]
    A[:, :, 1] = xn[..., 1:2] * P[None, :, 2] - P[None, :, 1]
    A[~mask] = 0.0
    A = A.reshape(N, 2 * V, 4)
    # Unit-norm rows weight every view alike whatever its distance.
    norms = np.linalg.norm(A, axis=2, keepdims=True)
    A = np.divide(A, norms, out=np.zeros_like(A), where=norms > 0)
    n_views = mask.sum(axis=1)
    X = np.zeros((N, 3))
    solvable = n_views >= 2
    if solvable.any():
        _, _, Vt = np.linalg.svd(A[solvable])
        h = Vt[:, -1]
        with np.errstate(divide="ignore", invalid="ignore"):
            X[solvable] = h[:, :3] / h[:, 3:4]
    at_infinity = ~np.all(np.isfinite(X), axis=1)
    X[at_infinity] = 0.0

    reproj = np.zeros(N)
    behind = np.zeros(N, bool)
    dirs = np.zeros((N, V, 3))
    for v, cam in enumerate(cameras):
        rows = mask[:, v]
        if not rows.any():
            continue
        proj, depth = cam.project(X[rows], return_depth=True)
        err = np.linalg.norm(proj - uv[rows, v], axis=1)
        err[~np.isfinite(err)] = np.inf
        reproj[rows] = np.maximum(reproj[rows], err)
        behind[rows] |= depth <= 0
        d = X[rows] - cam.C
        dirs[rows, v] = d / np.linalg.norm(d, axis=1, keepdims=True).clip(1e-12)
    angle = max_ray_angle_deg(dirs, mask)

    reason = np.full(N, "", dtype=object)
    reason[angle < min_angle_deg] = "small triangulation angle"
    reason[reproj > max_reprojection_px] = "large reprojection error"
    reason[behind] = "behind a camera"
    reason[at_infinity] = "at infinity"
    reason[~solvable] = "fewer than two views"
    ok = reason == ""
    return Triangulated(X, reproj, angle, ok, reason)


def max_ray_angle_deg(dirs: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The widest angle between any two of each point's unit rays ``dirs [N, V, 3]`` (``mask [N, V]``)."""
    d = np.where(mask[..., None], dirs, 0.0)
    cos = np.einsum("nvk,nwk->nvw", d, d)
    pair = mask[:, :, None] & mask[:, None, :]
    cos = np.where(pair, cos, 1.0)
    return np.degrees(np.arccos(np.clip(cos.min(axis=(1, 2)), -1.0, 1.0)))


@dataclass(frozen=True, eq=False)
class RayIntersection:
    """Least-squares meeting point of rays; ``reason`` is "" when it is well defined."""

    X: np.ndarray
    rms_distance_m: float
    reason: str


def intersect_rays(origins: np.ndarray, directions: np.ndarray, max_condition: float = 1e8) -> RayIntersection:
    """The point closest, in the least-squares sense, to rays ``origins [N, 3] + t directions [N, 3]``.

    Minimises the sum of squared perpendicular distances (see ``intersect_ray_sets``). Parallel
    or single rays leave the system singular: reported in ``reason`` with X at the origins'
    mean, never NaN.
    """
    o = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
    d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    if len(o) < 2:
        return RayIntersection(o.mean(axis=0) if len(o) else np.zeros(3), 0.0, "fewer than two rays")
    X, rms, ok = intersect_ray_sets(o[None], d[None], max_condition)
    if not ok[0]:
        return RayIntersection(o.mean(axis=0), 0.0, "rays are parallel")
    return RayIntersection(X[0], float(rms[0]), "")


def intersect_ray_sets(origins: np.ndarray, directions: np.ndarray,
                       max_condition: float = 1e8) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``P`` independent ray intersections at once: rays ``origins [P, N, 3] + t directions [P, N, 3]``.

    Each set's ``sum_i (I - d_i d_i^T)(X - o_i) = 0`` gives the normal equations
    ``(sum_i M_i) X = sum_i M_i o_i``. Returns ``X [P, 3]``, the RMS ray distance ``[P]`` and
    ``ok [P]``: False where the system is singular or worse conditioned than ``max_condition``
    (parallel rays), X there being the origins' mean.
    """
    o = np.asarray(origins, dtype=np.float64)
    d = np.asarray(directions, dtype=np.float64)
    d = d / np.linalg.norm(d, axis=2, keepdims=True)
    M = np.eye(3) - d[..., :, None] * d[..., None, :]   # [P, N, 3, 3] projectors across each ray
    A = M.sum(axis=1)
    b = np.einsum("pnij,pnj->pi", M, o)
    w = np.linalg.eigvalsh(A)
    with np.errstate(divide="ignore", invalid="ignore"):
        ok = (w[:, 0] > 0) & (w[:, -1] / w[:, 0] <= max_condition)
    X = o.mean(axis=1)
    if ok.any():
        X[ok] = np.linalg.solve(A[ok], b[ok][..., None])[..., 0]
    perp = np.einsum("pnij,pnj->pni", M, X[:, None] - o)
    rms = np.where(ok, np.sqrt((perp ** 2).sum(axis=2).mean(axis=1)), 0.0)
    return X, rms, ok
