"""Fitting a sign template's outline to its boxes in several photos: centre, size and yaw.

A detector's box is the bounding box of the plate's projected outline. Given the cameras, a
hypothesised plate (centre, size, facing direction) predicts every box exactly; solving for
the plate that predicts the observed boxes best locates it, sizes it, and (with three or more
views at different angles, through foreshortening) orients it. The residual also tells
whether the boxes can be one plate at all: two plates facing each other across a street,
paired wrongly, would have to be seen edge-on from both sides and predict boxes far thinner
than the ones observed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import templates as catalogue
from .camera import Camera

UP = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True, eq=False)
class PlateFit:
    centre: np.ndarray   # [3] local, the plate's (bounding-box) centre
    size_m: float        # the class's size measure (triangle side, circle radius, square side)
    normal: np.ndarray   # [3] unit, horizontal, toward the cameras
    rms_px: float        # RMS of the box-edge residuals


def plate_outline_world(unit_outline: np.ndarray, centre, normal, size_m: float) -> np.ndarray:
    """The outline ``[N, 2]`` (x, z at size 1) of a plate facing ``normal``, in world ``[N, 3]``.

    The template's readable face looks along its -Y; facing ``normal``, its +X is ``up x normal``
    (the viewer's right) and its +Z is up.
    """
    right = np.cross(UP, normal)
    right /= np.linalg.norm(right)
    return np.asarray(centre) + size_m * (unit_outline[:, :1] * right + unit_outline[:, 1:2] * UP)


class CameraStack:
    """Several cameras' projections of one point set at once (the fit's inner loop)."""

    def __init__(self, cams: list[Camera]):
        self.cams = cams
        self.R = np.stack([c.R for c in cams])            # [V, 3, 3]
        self.C = np.stack([c.C for c in cams])            # [V, 3]
        self.K = np.stack([c.K for c in cams])            # [V, 3, 3]
        self.pinhole = all(not np.any(c.dist) for c in cams)
        # Cameras of one distortion model are distorted in one pass, coefficients per point.
        models = {c.model for c in cams}
        self.model = models.pop() if len(models) == 1 else None
        if self.model is not None and not self.pinhole:
            k = max(c.dist.size for c in cams)
            self.D = np.stack([np.pad(c.dist, (0, k - c.dist.size)) for c in cams])   # [V, K]

    def project(self, X: np.ndarray) -> np.ndarray:
        """World points ``[N, 3]`` -> pixels ``[V, N, 2]`` (NaN behind a camera)."""
        X = np.asarray(X, dtype=np.float64).reshape(-1, 3)
        Xc = np.einsum("vij,vnj->vni", self.R, X[None] - self.C[:, None])
        z = Xc[..., 2:3]
        with np.errstate(divide="ignore", invalid="ignore"):
            xn = np.where(z > 0, Xc[..., :2] / z, np.nan)
        if not self.pinhole:
            from .camera import distort
            if self.model is not None:
                V, N = xn.shape[:2]
                per_point = np.broadcast_to(self.D[:, None, :], (V, N, self.D.shape[1])).reshape(V * N, -1)
                xn = distort(xn.reshape(-1, 2), per_point, self.model).reshape(V, N, 2)
            else:
                xn = np.stack([distort(xn[v], c.dist, c.model) for v, c in enumerate(self.cams)])
        K = self.K
        u = K[:, None, 0, 0:1] * xn[..., 0:1] + K[:, None, 0, 1:2] * xn[..., 1:2] + K[:, None, 0, 2:3]
        v = K[:, None, 1, 1:2] * xn[..., 1:2] + K[:, None, 1, 2:3]
        return np.concatenate([u, v], axis=2)


def predicted_boxes(cams, outline_world: np.ndarray) -> np.ndarray:
    """``[V, 4]`` boxes ``[x1, y1, x2, y2]`` the outline projects to in each camera (NaN: behind).

    ``cams``: a list of cameras or a ``CameraStack`` of them.
    """
    stack = cams if isinstance(cams, CameraStack) else CameraStack(cams)
    uv = stack.project(outline_world)                     # [V, N, 2]
    boxes = np.concatenate([uv.min(axis=1), uv.max(axis=1)], axis=1)
    return boxes  # a camera that sees any outline point behind it gives NaN there


def fitting_outline(sign_class: str) -> np.ndarray:
    """The unit outline thinned for fitting (the box of a projection only needs its extremes):
    every fourth point of the circle (24 keep the box within 0.9 % of the radius, 3 mm at 40 cm),
    every other point of the corner arcs (30-degree steps on a 5 cm corner: under 2 mm)."""
    unit = catalogue.plate_outline(sign_class, 1.0)
    return unit[::4] if catalogue.SHAPES[sign_class] == "circle" else unit[::2]


def fit_plate(sign_class: str, cams: list[Camera], boxes: np.ndarray, centre0, normal0,
              fit_yaw: bool, box_sigma_px: float = 2.0, plane=None, plane_sigma_m: float = 0.02,
              yaw_sigma_deg: float | None = None) -> PlateFit:
    """The plate whose outline best predicts ``boxes [V, 4]`` seen by ``cams``.

    Unknowns: the centre (3), the size and, with ``fit_yaw``, the yaw of the normal. ``plane``
    (a ``SignPlane`` from matched points), when given, holds the centre to its offset within
    ``plane_sigma_m`` and the yaw to its normal within ``yaw_sigma_deg``. Box edges count in
    units of ``box_sigma_px`` under a soft-L1 loss, so one bad box cannot drag the sign.
    """
    from scipy.optimize import least_squares

    unit = fitting_outline(sign_class)
    stack = CameraStack(cams)
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    s0 = float(np.median(catalogue.STANDARD_SIZES_M[sign_class]))
    c0 = np.asarray(centre0, dtype=np.float64)
    if plane is not None:
        c0 = c0 - plane.distances(c0[None])[0] * plane.normal
    yaw0 = float(np.arctan2(normal0[1], normal0[0]))
    normal0 = np.array([np.cos(yaw0), np.sin(yaw0), 0.0])
    yaw_sigma = np.radians(yaw_sigma_deg) if yaw_sigma_deg else None

    yaw_fixed = yaw0

    def yaw_of(p):
        return p[4] if fit_yaw else yaw_fixed

    def outline(p):
        """Outline points [N, 3] and the plate's right vector (up x normal) for parameters p."""
        psi = yaw_of(p)
        right = np.array([-np.sin(psi), np.cos(psi), 0.0])
        return p[:3] + max(p[3], 1e-3) * (unit[:, :1] * right + unit[:, 1:2] * UP), right

    def box_residual(p):
        pred = predicted_boxes(stack, outline(p)[0])
        return np.nan_to_num((pred - boxes) / box_sigma_px, nan=1e3).ravel()

    def residual(p):
        r = box_residual(p)
        if plane is not None:
            r = np.append(r, (plane.normal @ p[:3] - plane.offset) / plane_sigma_m)
            if fit_yaw and yaw_sigma:
                r = np.append(r, np.angle(np.exp(1j * (p[4] - yaw0))) / yaw_sigma)
        return r

    def jacobian(p):
        """d residual / d p for pinhole cameras: each box edge follows its extreme outline point."""
        X, right = outline(p)
        psi, s = yaw_of(p), max(p[3], 1e-3)
        dX = np.zeros((len(unit), 3, len(p)))                       # [N, 3 (xyz), P]
        dX[:, :, :3] = np.eye(3)
        dX[:, :, 3] = unit[:, :1] * right + unit[:, 1:2] * UP
        if fit_yaw:
            dX[:, :, 4] = s * unit[:, :1] * np.array([-np.cos(psi), -np.sin(psi), 0.0])
        Xc = np.einsum("vij,vnj->vni", stack.R, X[None] - stack.C[:, None])   # [V, N, 3]
        x, y, z = Xc[..., 0], Xc[..., 1], Xc[..., 2]
        fx, sk, fy = stack.K[:, 0, 0, None], stack.K[:, 0, 1, None], stack.K[:, 1, 1, None]
        with np.errstate(divide="ignore", invalid="ignore"):
            du = np.stack([fx / z, sk / z, -(fx * x + sk * y) / z ** 2], axis=-1)   # [V, N, 3]
            dv = np.stack([np.zeros_like(z), fy / z, -fy * y / z ** 2], axis=-1)
            u = (fx * x + sk * y) / z + stack.K[:, 0, 2, None]
            v = fy * y / z + stack.K[:, 1, 2, None]
        # Through R: d(u)/dX = du @ R, then d/dp through dX.
        du_dp = np.einsum("vnk,vkj,njp->vnp", du, stack.R, dX)          # [V, N, P]
        dv_dp = np.einsum("vnk,vkj,njp->vnp", dv, stack.R, dX)
        views = np.arange(len(stack.cams))
        rows = np.stack([du_dp[views, np.argmin(u, axis=1)], dv_dp[views, np.argmin(v, axis=1)],
                         du_dp[views, np.argmax(u, axis=1)], dv_dp[views, np.argmax(v, axis=1)]], axis=1)
        rows[~np.all(z > 0, axis=1)] = 0.0   # behind a camera: the residual is a constant
        J = np.nan_to_num(rows.reshape(-1, len(p)) / box_sigma_px)
        if plane is not None:
            extra = np.zeros((1, len(p)))
            extra[0, :3] = plane.normal / plane_sigma_m
            J = np.vstack([J, extra])
            if fit_yaw and yaw_sigma:
                extra = np.zeros((1, len(p)))
                extra[0, 4] = 1.0 / yaw_sigma
                J = np.vstack([J, extra])
        return J

    def unpack(p):
        psi = yaw_of(p)
        return p[:3], p[3], np.array([np.cos(psi), np.sin(psi), 0.0])

    p0 = np.array([*c0, s0] + ([yaw0] if fit_yaw else []))
    # Without a plane the yaw has a mirror solution about the line of sight: start on both sides.
    # (Facing the cameras square-on is where the two meet, so the start is either side of it.)
    starts = [p0]
    if fit_yaw and plane is None:
        starts = [np.append(p0[:4], yaw0 + 0.5), np.append(p0[:4], yaw0 - 0.5)]
    best = None
    for start in starts:
        if stack.pinhole:
            x, cost = robust_levenberg_marquardt(residual, jacobian, start)
        else:
            # Boxes carry ~2 px of error: 1e-6 relative is far finer than the answer needs.
            sol = least_squares(residual, start, loss="soft_l1", f_scale=1.0, max_nfev=200,
                                ftol=1e-6, xtol=1e-6, gtol=1e-6)
            x, cost = sol.x, sol.cost
        if best is None or cost < best[1]:
            best = (x, cost)
    c, s, n = unpack(best[0])
    towards = np.mean([cam.C for cam in cams], axis=0) - c
    if n @ towards < 0:  # keep the face toward the cameras that saw it
        n = -n
    rms = float(np.sqrt(np.mean((box_residual(best[0]) * box_sigma_px) ** 2)))
    return PlateFit(c, float(abs(s)), n, rms)


def soft_l1_cost(r: np.ndarray) -> float:
    """Half the sum of the soft-L1 loss ``2 (sqrt(1 + r^2) - 1)`` (scipy's ``least_squares`` cost)."""
    return float(np.sum(np.sqrt(1.0 + r * r) - 1.0))


def robust_levenberg_marquardt(residual, jacobian, x0: np.ndarray, max_iterations: int = 60,
                               tolerance: float = 1e-7) -> tuple[np.ndarray, float]:
    """Minimise the soft-L1 cost of ``residual(x)`` with its analytic ``jacobian(x)``.

    Levenberg-Marquardt on iteratively reweighted least squares (weights ``1 / sqrt(1 + r^2)``,
    the soft-L1 loss's derivative): for a handful of unknowns it converges in a few steps, at a
    fraction of a general solver's overhead, which matters when every sign is fitted several
    times. Returns (x, cost).
    """
    x = np.asarray(x0, dtype=np.float64).copy()
    r = residual(x)
    cost = soft_l1_cost(r)
    lam = 1e-3
    for _ in range(max_iterations):
        J = jacobian(x)
        w = 1.0 / np.sqrt(1.0 + r * r)
        JW = J * w[:, None]
        A = JW.T @ J
        g = JW.T @ r
        improved = False
        for _ in range(10):
            try:
                step = -np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-12), g)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            r_new = residual(x + step)
            cost_new = soft_l1_cost(r_new)
            if cost_new < cost:
                x, r, improved = x + step, r_new, True
                relative = (cost - cost_new) / max(cost, 1e-12)
                cost = cost_new
                lam = max(lam / 10.0, 1e-9)
                break
            lam *= 10.0
        if not improved or relative < tolerance or np.linalg.norm(step) < tolerance * (1.0 + np.linalg.norm(x)):
            break
    return x, cost


def size_from_boxes(sign_class: str, cams: list[Camera], boxes: np.ndarray, centre, normal) -> float:
    """Size by scaling the outline until its predicted box diagonals match the boxes' (median)."""
    unit = catalogue.plate_outline(sign_class, 1.0)
    pred = predicted_boxes(cams, plate_outline_world(unit, centre, normal, 1.0))
    predicted = np.hypot(pred[:, 2] - pred[:, 0], pred[:, 3] - pred[:, 1])
    seen = np.hypot(boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1])
    ok = np.isfinite(predicted) & (predicted > 0)
    if not ok.any():
        return float(np.median(catalogue.STANDARD_SIZES_M[sign_class]))
    return float(np.median(seen[ok] / predicted[ok]))
