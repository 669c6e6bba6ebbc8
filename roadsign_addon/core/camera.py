"""The camera every pose format is read into: a pinhole with lens distortion, OpenCV conventions.

Conventions, stated once here and relied on everywhere:

* camera axes: x right, y down, z forward (the direction the lens looks);
* ``x_cam = R @ (X - C)``: ``R`` rotates world to camera, ``C`` is the projection centre;
* pixel ``(0, 0)`` is the *centre* of the top-left pixel (COLMAP and Metashape put the
  corner there; their parsers shift by half a pixel);
* ``K = [[fx, skew, cx], [0, fy, cy], [0, 0, 1]]`` in pixels;
* distortion acts on normalised coordinates ``(x/z, y/z)`` before ``K``, as in OpenCV.

World coordinates are the *local* frame of the scene (CRS minus the georeference origin), so
values stay small enough for Blender's float32 and for well-conditioned arithmetic.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import InputError

# Distortion models and the coefficients each one carries, in order.
#   brown:    OpenCV's default k1 k2 p1 p2 k3, optionally k4 as a further r^8 radial term
#             (Metashape carries one; OpenCV does not).
#   rational: OpenCV's CALIB_RATIONAL_MODEL k1 k2 p1 p2 k3 k4 k5 k6 (COLMAP FULL_OPENCV).
#   fisheye:  OpenCV's equidistant fisheye k1 k2 k3 k4 on theta = atan(r).
DISTORTION_MODELS = {
    "brown": ("k1", "k2", "p1", "p2", "k3", "k4"),
    "rational": ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"),
    "fisheye": ("k1", "k2", "k3", "k4"),
}

ORTHONORMAL_TOLERANCE = 1e-6


@dataclass(frozen=True, eq=False)
class Camera:
    """One photo's intrinsics and pose.

    ``name`` is the photo's path as the pose file gives it (relative to the photos folder
    where the file says so); ``dist`` holds the coefficients of ``model`` in the order of
    ``DISTORTION_MODELS`` (trailing ones may be omitted and count as zero).
    """

    name: str
    width: int
    height: int
    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray
    C: np.ndarray
    model: str = "brown"
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        K = np.array(self.K, dtype=np.float64).reshape(3, 3)
        R = np.array(self.R, dtype=np.float64).reshape(3, 3)
        C = np.array(self.C, dtype=np.float64).reshape(3)
        if self.model not in DISTORTION_MODELS:
            raise ValueError(f"camera {self.name!r}: unknown distortion model {self.model!r}")
        names = DISTORTION_MODELS[self.model]
        dist = np.zeros(len(names))
        given = np.asarray(self.dist, dtype=np.float64).reshape(-1)
        if given.size > len(names):
            raise ValueError(
                f"camera {self.name!r}: {given.size} distortion coefficients for model "
                f"{self.model!r}, which has {len(names)}"
            )
        dist[: given.size] = given
        if self.model == "brown" and dist[5] == 0.0:
            dist = dist[:5]
        for label, arr in (("K", K), ("R", R), ("C", C), ("dist", dist)):
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"camera {self.name!r}: {label} has a non-finite value")
        if int(self.width) != self.width or int(self.height) != self.height:
            raise ValueError(f"camera {self.name!r}: width and height must be whole pixels")
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"camera {self.name!r}: width and height must be positive")
        if K[0, 0] <= 0 or K[1, 1] <= 0 or K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
            raise ValueError(f"camera {self.name!r}: K is not an upper-triangular camera matrix "
                             "with positive focal lengths")
        problem = rotation_problem(R)
        if problem:
            raise ValueError(f"camera {self.name!r}: R {problem}")
        for name, value in (("K", K), ("R", R), ("C", C), ("dist", dist)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    # -- derived quantities ------------------------------------------------------------------
    @property
    def P(self) -> np.ndarray:
        """The 3x4 projection matrix ``K [R | -R C]`` (distortion not included)."""
        return self.K @ np.hstack([self.R, (-self.R @ self.C)[:, None]])

    @property
    def K_inv(self) -> np.ndarray:
        """``K^-1`` in closed form (K is upper-triangular); cached, since epipolar geometry asks
        for it for every pair of photos and a general 3x3 inverse through LAPACK costs far more."""
        cached = self.__dict__.get("_K_inv")
        if cached is None:
            fx, s, cx = self.K[0]
            fy, cy = self.K[1, 1], self.K[1, 2]
            cached = np.array([[1 / fx, -s / (fx * fy), (s * cy - cx * fy) / (fx * fy)],
                               [0.0, 1 / fy, -cy / fy],
                               [0.0, 0.0, 1.0]])
            cached.setflags(write=False)
            object.__setattr__(self, "_K_inv", cached)
        return cached

    @property
    def viewing_direction(self) -> np.ndarray:
        """Unit vector, in world coordinates, along the optical axis (camera +z)."""
        return self.R[2].copy()

    def coefficients(self) -> dict[str, float]:
        """The distortion coefficients by name (all of the model's, zeros included)."""
        names = DISTORTION_MODELS[self.model]
        padded = np.zeros(len(names))
        padded[: self.dist.size] = self.dist
        return dict(zip(names, padded.tolist()))

    def replace(self, **changes) -> "Camera":
        """A copy with some fields changed (the camera itself is immutable)."""
        fields = dict(name=self.name, width=self.width, height=self.height, K=self.K,
                      dist=self.dist, R=self.R, C=self.C, model=self.model, meta=dict(self.meta))
        fields.update(changes)
        return Camera(**fields)

    # -- world <-> pixels --------------------------------------------------------------------
    def to_camera(self, X: np.ndarray) -> np.ndarray:
        """World points ``[N, 3]`` into camera coordinates ``[N, 3]``."""
        X = np.asarray(X, dtype=np.float64).reshape(-1, 3)
        return (X - self.C) @ self.R.T

    def project(self, X: np.ndarray, return_depth: bool = False):
        """World points ``[N, 3]`` to distorted pixels ``[N, 2]`` (and depth along +z ``[N]``).

        Points at or behind the camera (depth <= 0) come back as NaN pixels so a caller can
        never mistake a mirrored projection for a real one.
        """
        Xc = self.to_camera(X)
        z = Xc[:, 2]
        xn = Xc[:, :2] / np.where(z > 0, z, np.nan)[:, None]   # NaN divides without a warning
        if self.model == "fisheye" or self.dist.any():   # (a fisheye bends rays even with zeros)
            xn = distort(xn, self.dist, self.model)
        uv = self.normalized_to_pixels(xn)
        return (uv, z) if return_depth else uv

    def normalized_to_pixels(self, xy: np.ndarray) -> np.ndarray:
        """Normalised image coordinates ``[N, 2]`` through ``K`` to pixels."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        return xy @ self.K[:2, :2].T + self.K[:2, 2]

    def pixels_to_normalized(self, uv: np.ndarray) -> np.ndarray:
        """Pixels ``[N, 2]`` through ``K^-1`` to (still distorted) normalised coordinates."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        fx, s, cx = self.K[0]
        fy, cy = self.K[1, 1], self.K[1, 2]
        y = (uv[:, 1] - cy) / fy
        x = (uv[:, 0] - cx - s * y) / fx
        return np.stack([x, y], axis=1)

    def undistort(self, uv: np.ndarray) -> np.ndarray:
        """Distorted pixels ``[N, 2]`` to the pixels an ideal pinhole with the same K sees."""
        return self.normalized_to_pixels(self.undistort_normalized(uv))

    def undistort_normalized(self, uv: np.ndarray) -> np.ndarray:
        """Distorted pixels ``[N, 2]`` to undistorted normalised coordinates ``[N, 2]``."""
        return undistort(self.pixels_to_normalized(uv), self.dist, self.model)

    def ray(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Viewing rays of pixels ``[N, 2]``: origins ``[N, 3]`` (= C) and unit directions ``[N, 3]``."""
        xn = self.undistort_normalized(uv)
        d_cam = np.hstack([xn, np.ones((xn.shape[0], 1))])
        d = d_cam @ self.R  # R^T applied row-wise: camera -> world
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return np.broadcast_to(self.C, d.shape).copy(), d

    def unproject(self, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Pixels ``[N, 2]`` at depths ``[N]`` (along the optical axis, not the ray) to world ``[N, 3]``."""
        xn = self.undistort_normalized(uv)
        z = np.broadcast_to(np.asarray(depth, dtype=np.float64).reshape(-1), (xn.shape[0],))
        Xc = np.hstack([xn * z[:, None], z[:, None]])
        return Xc @ self.R + self.C

    def sees(self, X: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Whether world points ``[N, 3]`` project inside the photo (in front of the camera)."""
        uv = self.project(X)
        with np.errstate(invalid="ignore"):
            return ((uv[:, 0] >= -0.5 + margin) & (uv[:, 0] <= self.width - 0.5 - margin)
                    & (uv[:, 1] >= -0.5 + margin) & (uv[:, 1] <= self.height - 0.5 - margin))


# -- distortion models --------------------------------------------------------------------------

def distort(xn: np.ndarray, dist: np.ndarray, model: str = "brown") -> np.ndarray:
    """Apply a distortion model to undistorted normalised coordinates ``[N, 2]``.

    ``dist``: the model's coefficients ``[K]``, or one row of them per point ``[N, K]`` (points
    of several cameras of the same model projected at once).
    """
    xn = np.asarray(xn, dtype=np.float64).reshape(-1, 2)
    names = DISTORTION_MODELS[model]
    d = np.asarray(dist, dtype=np.float64)
    d = d.reshape(-1) if d.ndim < 2 else d
    c = np.zeros(d.shape[:-1] + (len(names),))
    c[..., : d.shape[-1]] = d
    c = c.T   # coefficient first: c[0] is k1 (a number, or [N] per point)
    x, y = xn[:, 0], xn[:, 1]
    if model == "fisheye":
        r = np.hypot(x, y)
        theta = np.arctan(r)
        t2 = theta * theta
        theta_d = theta * (1 + t2 * (c[0] + t2 * (c[1] + t2 * (c[2] + t2 * c[3]))))
        with np.errstate(divide="ignore", invalid="ignore"):
            scale = np.where(r > 1e-12, theta_d / r, 1.0)
        return xn * scale[:, None]
    k1, k2, p1, p2, k3 = c[:5]
    r2 = x * x + y * y
    if model == "rational":
        k4, k5, k6 = c[5:8]
        radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    else:
        k4 = c[5]
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * (k3 + r2 * k4)))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([xd, yd], axis=1)


def undistort(xd: np.ndarray, dist: np.ndarray, model: str = "brown",
              tolerance: float = 1e-14, max_iterations: int = 50) -> np.ndarray:
    """Invert ``distort`` by Newton's method, per point, to ``tolerance`` in normalised units.

    OpenCV's ``undistortPoints`` runs a fixed five fixed-point iterations, which leaves
    errors of 1e-4 px at the corners of wide lenses; we iterate to convergence instead.
    Points where the model folds over (no inverse) come back as NaN.
    """
    xd = np.asarray(xd, dtype=np.float64).reshape(-1, 2)
    d = np.asarray(dist, dtype=np.float64).reshape(-1)
    if not np.any(d):
        return xd.copy()
    x = xd.copy()
    h = 1e-7
    active = np.all(np.isfinite(xd), axis=1)
    for _ in range(max_iterations):
        if not active.any():
            break
        xa = x[active]
        f = distort(xa, d, model) - xd[active]
        fx = (distort(xa + [h, 0.0], d, model) - distort(xa - [h, 0.0], d, model)) / (2 * h)
        fy = (distort(xa + [0.0, h], d, model) - distort(xa - [0.0, h], d, model)) / (2 * h)
        det = fx[:, 0] * fy[:, 1] - fy[:, 0] * fx[:, 1]
        with np.errstate(divide="ignore", invalid="ignore"):
            dx = (fy[:, 1] * f[:, 0] - fy[:, 0] * f[:, 1]) / det
            dy = (fx[:, 0] * f[:, 1] - fx[:, 1] * f[:, 0]) / det
        x[active] = xa - np.stack([dx, dy], axis=1)
        done = np.hypot(dx, dy) < tolerance
        idx = np.flatnonzero(active)
        active[idx[done | ~np.isfinite(dx) | ~np.isfinite(dy)]] = False
    bad = ~np.all(np.isfinite(x), axis=1)
    residual = np.full(len(x), np.inf)
    good = ~bad
    residual[good] = np.abs(distort(x[good], d, model) - xd[good]).max(axis=1)
    x[residual > 1e-9] = np.nan
    return x


# -- rotations ----------------------------------------------------------------------------------

def rotation_problem(R: np.ndarray, tolerance: float = ORTHONORMAL_TOLERANCE) -> str | None:
    """Why ``R`` is not a proper rotation matrix, or None when it is one."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        return "is not a finite 3x3 matrix"
    err = np.abs(R @ R.T - np.eye(3)).max()
    if err > tolerance:
        return f"is not orthonormal (|R R^T - I| = {err:.2e}, tolerance {tolerance:.0e})"
    if np.linalg.det(R) < 0:
        return "is a reflection (determinant -1), not a rotation"
    return None


def checked_rotation(R, path, element: str) -> np.ndarray:
    """``R`` as a float64 rotation, re-orthonormalised to machine precision, or an InputError.

    Pose files print rotations to 10-15 digits; projecting onto the nearest rotation (SVD)
    removes that rounding so later round trips hold to 1e-12.
    """
    R = np.asarray(R, dtype=np.float64)
    problem = rotation_problem(R)
    if problem:
        raise InputError(path, element, f"rotation {problem}")
    U, _, Vt = np.linalg.svd(R)
    return U @ Vt


def look_at(C, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """World-to-camera rotation of a camera at ``C`` looking at ``target`` with image-up near ``up``."""
    C = np.asarray(C, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - C
    z /= np.linalg.norm(z)
    up = np.asarray(up, dtype=np.float64)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:  # looking straight along up: pick any image-x
        x = np.cross(z, [0.0, 1.0, 0.0] if abs(z[1]) < 0.9 else [1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z])
