"""Which detections in different photos are the same physical sign.

The paper never says; we decide it geometrically. Every pair of same-class boxes in two photos
whose centres are epipolar-consistent proposes a 3D point; a proposal is *supported* by each
further photo in which it projects inside a same-class box. Proposals are accepted greedily,
best supported first, and each box joins at most one sign, at most one box per photo per
sign: two plates 1 m apart on one pole stay two signs because in every photo they are two
boxes, and the wrong cross pairings they propose find no support in the other photos.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .camera import Camera
from .matching import fundamental_matrices, sampson_distance
from .triangulation import intersect_ray_sets, intersect_rays


@dataclass(frozen=True)
class Detection:
    """One box in one photo: ``box`` ``[x1, y1, x2, y2]`` pixels (OpenCV convention)."""

    photo: str
    box: tuple[float, float, float, float]
    sign_class: str
    score: float

    @property
    def centre(self) -> np.ndarray:
        x1, y1, x2, y2 = self.box
        return np.array([(x1 + x2) / 2, (y1 + y2) / 2])

    @property
    def size_px(self) -> float:
        x1, y1, x2, y2 = self.box
        return float(np.hypot(x2 - x1, y2 - y1))


@dataclass(eq=False)
class SignTrack:
    """The detections of one physical sign across photos, with the point their centres meet at."""

    detections: list[int]          # indices into the detection list
    X: np.ndarray                  # local coordinates of the box-centre ray intersection
    rms_m: float
    flags: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class AssociationSettings:
    """Tolerances of the association, in the units their names say."""

    epipolar_fraction: float = 0.15   # of the box diagonal, for centre-to-centre consistency
    epipolar_min_px: float = 3.0
    box_growth: float = 0.25          # a reprojection may fall this far (of the box size) outside,
    box_growth_min_px: float = 4.0    # and at least this far: edge-on plates give boxes 10 px thin
    min_above_ground_m: float = 0.3   # where the ground is known, a plate hangs between these
    max_above_ground_m: float = 8.0
    min_depth_m: float = 1.0
    # A plate is read from its front only: every view of one sign lies within this arc of
    # azimuths around it. Signs facing each other across a street are seen from opposite
    # sides, and the street-crossing pairings of their boxes fail this test.
    max_face_arc_deg: float = 170.0
    # Tracks of few views are checked as one plate: its outline, fitted to their boxes, must
    # predict them to within this many pixels (or this fraction of the box size).
    verify_max_views: int = 3
    max_outline_rms_px: float = 4.0
    max_outline_rms_fraction: float = 0.15


def face_arc_deg(X: np.ndarray, camera_centres: np.ndarray) -> float:
    """The smallest arc of azimuths (degrees) around ``X [3]`` holding every camera ``[N, 3]``."""
    centres = np.asarray(camera_centres, dtype=np.float64).reshape(1, -1, 3)
    return float(face_arcs_deg(np.asarray(X, dtype=np.float64)[None], centres)[0])


def face_arcs_deg(X: np.ndarray, camera_centres: np.ndarray) -> np.ndarray:
    """``face_arc_deg`` of many points ``X [P, 3]``, each with its cameras ``[P, N, 3]``: ``[P]``."""
    d = camera_centres[..., :2] - X[:, None, :2]
    az = np.sort(np.degrees(np.arctan2(d[..., 1], d[..., 0])), axis=1)
    if az.shape[1] < 2:
        return np.zeros(len(X))
    gaps = np.diff(np.concatenate([az, az[:, :1] + 360.0], axis=1), axis=1)
    return 360.0 - gaps.max(axis=1)


def _plate_rms(sign_class: str, cams: list[Camera], boxes: np.ndarray, X: np.ndarray) -> float:
    """How well (RMS px) a single plate of the class explains these boxes (see ``outline_fit``)."""
    from .outline_fit import fit_plate

    towards = np.mean([c.C for c in cams], axis=0) - X
    return fit_plate(sign_class, cams, boxes, X, towards, fit_yaw=True).rms_px


def associate(cameras: dict[str, Camera], detections: list[Detection],
              settings: AssociationSettings = AssociationSettings(),
              ground=None) -> tuple[list[SignTrack], list[int]]:
    """Group ``detections`` into sign tracks; returns (tracks, indices of unassociated detections).

    ``cameras`` maps photo name to camera (local frame); ``ground`` (``core.ground``), where
    known, bounds the height of a proposal above it. A track has boxes in at least two
    photos; a box that joins none (its sign was seen once, or nothing agrees with it) is
    returned as unassociated so the caller can report it as ``unlocated``.
    """
    n = len(detections)
    if n == 0:
        return [], []
    from .outline_fit import CameraStack

    photos = sorted({d.photo for d in detections})
    photo_index = {p: i for i, p in enumerate(photos)}
    stack = CameraStack([cameras[p] for p in photos])
    det_photo = np.array([photo_index[d.photo] for d in detections])
    det_class = np.array([d.sign_class for d in detections])
    boxes = np.array([d.box for d in detections], dtype=np.float64)
    centres = np.array([d.centre for d in detections])
    diag = np.array([d.size_px for d in detections])
    rays_o = np.zeros((n, 3))
    rays_d = np.zeros((n, 3))
    undist = np.zeros((n, 2))
    for i, d in enumerate(detections):
        cam = cameras[d.photo]
        o, dirs = cam.ray(centres[i][None])
        rays_o[i], rays_d[i] = o[0], dirs[0]
        undist[i] = cam.undistort(centres[i][None])[0]

    # 1. Proposals from epipolar-consistent same-class pairs in different photos, ordered by
    # photo pair, then by detection (the ranking below breaks its ties by this order).
    A, B = np.triu_indices(n, k=1)
    pair = (det_photo[A] != det_photo[B]) & (det_class[A] == det_class[B])
    A, B = A[pair], B[pair]
    swap = det_photo[A] > det_photo[B]
    A, B = np.where(swap, B, A), np.where(swap, A, B)
    by_pair = np.lexsort((B, A, det_photo[B], det_photo[A]))
    A, B = A[by_pair], B[by_pair]
    if len(A) == 0:
        return [], list(range(n))
    photo_pairs, pair_of = np.unique(det_photo[A] * len(photos) + det_photo[B], return_inverse=True)
    F = fundamental_matrices([cameras[photos[k // len(photos)]] for k in photo_pairs],
                             [cameras[photos[k % len(photos)]] for k in photo_pairs])
    d = sampson_distance(F[pair_of], undist[A], undist[B])
    tol = np.maximum(settings.epipolar_min_px, settings.epipolar_fraction * np.minimum(diag[A], diag[B]))
    seeds = np.stack([A, B], axis=1)[d <= tol]                              # [pairs, 2]
    X, _, met = intersect_ray_sets(rays_o[seeds], rays_d[seeds])
    met &= face_arcs_deg(X, rays_o[seeds]) <= settings.max_face_arc_deg
    X, seeds = X[met], seeds[met]
    plausible = np.ones(len(X), bool)
    if ground is not None:
        above = X[:, 2] - ground.height_at(X[:, :2])
        plausible &= (above >= settings.min_above_ground_m) & (above <= settings.max_above_ground_m)
    for k in range(2):
        depth = ((X - rays_o[seeds[:, k]]) * rays_d[seeds[:, k]]).sum(axis=1)
        plausible &= depth >= settings.min_depth_m
    X, seeds = X[plausible], seeds[plausible]
    if len(X) == 0:
        return [], list(range(n))

    # Detections grouped by photo, so the best box of each photo is one reduction per group.
    by_photo = np.argsort(det_photo, kind="stable")                        # [n]
    starts = np.flatnonzero(np.r_[True, np.diff(det_photo[by_photo]) != 0])  # [photos]
    group_photo = det_photo[by_photo][starts]
    gx = np.maximum(settings.box_growth * (boxes[:, 2] - boxes[:, 0]), settings.box_growth_min_px)
    gy = np.maximum(settings.box_growth * (boxes[:, 3] - boxes[:, 1]), settings.box_growth_min_px)
    grown = (boxes + np.stack([-gx, -gy, gx, gy], axis=1))[by_photo]     # [n, 4]

    def support(points: np.ndarray, sign_class: np.ndarray, free: np.ndarray):
        """Per point, the best free same-class box in each photo: [P, photos] det index or -1, and error."""
        uv = stack.project(points)[det_photo[by_photo]].transpose(1, 0, 2)   # [P, n, 2] in its box's photo
        with np.errstate(invalid="ignore"):
            ok = ((uv[..., 0] >= grown[:, 0]) & (uv[..., 0] <= grown[:, 2])
                  & (uv[..., 1] >= grown[:, 1]) & (uv[..., 1] <= grown[:, 3]))
        ok &= (sign_class[:, None] == det_class[by_photo][None]) & free[by_photo][None]
        dist = np.linalg.norm(uv - centres[by_photo][None], axis=2) / diag[by_photo][None]
        dist = np.where(ok, dist, np.inf)                                   # [P, n]
        low = np.minimum.reduceat(dist, starts, axis=1)                     # [P, photos]
        # The first box of each photo at that minimum (ties go to the earlier detection).
        column = np.where(dist == np.repeat(low, np.diff(np.r_[starts, len(by_photo)]), axis=1),
                          np.arange(len(by_photo))[None], len(by_photo))
        first = np.minimum.reduceat(column, starts, axis=1)
        has = np.isfinite(low)
        best = np.full((len(points), len(photos)), -1)
        err = np.full((len(points), len(photos)), np.inf)
        rows, groups = np.nonzero(has)
        best[rows, group_photo[groups]] = by_photo[first[rows, groups]]
        err[rows, group_photo[groups]] = low[rows, groups]
        return best, err

    free = np.ones(n, bool)
    cls = det_class[seeds[:, 0]]
    best, err = support(X, cls, free)
    count = (best >= 0).sum(axis=1)
    mean_err = np.where(best >= 0, err, 0).sum(axis=1) / np.maximum(count, 1)
    order = np.lexsort((mean_err, -count))

    def build(h):
        """The boxes proposal ``h`` gathers among the free ones, and their meeting point."""
        a, b = seeds[h]
        members_h, err_h = support(X[h][None], cls[h:h + 1], free)
        # The seeds first (they belong to their own proposal even at the box edge), then the
        # supporting boxes best first, each only while all views still see one face.
        members = [int(a), int(b)]
        for p_i in np.argsort(err_h[0]):
            m = int(members_h[0, p_i])
            if m < 0 or m in members or any(det_photo[k] == det_photo[m] for k in members):
                continue
            if face_arc_deg(X[h], rays_o[members + [m]]) <= settings.max_face_arc_deg:
                members.append(m)
        hit = intersect_rays(rays_o[members], rays_d[members])
        if hit.reason:
            return None
        # Re-check membership around the refined point: a stray box that only fitted the
        # two-view proposal is released for another sign.
        refined, _ = support(hit.X[None], cls[h:h + 1], free)
        keep = [m for m in members if m in set(refined[0].tolist()) or m in (a, b)]
        if keep != members:
            hit = intersect_rays(rays_o[keep], rays_d[keep])
        return keep, hit

    def plate_rms(h, keep, hit) -> float:
        return _plate_rms(str(cls[h]), [cameras[photos[det_photo[m]]] for m in keep], boxes[keep], hit.X)

    def acceptable(keep, rms) -> bool:
        size = np.median(diag[keep])
        return rms <= max(settings.max_outline_rms_px, settings.max_outline_rms_fraction * size)

    tracks: list[SignTrack] = []
    rejected = np.zeros(len(X), bool)
    k = 0
    while k < len(order):
        h = order[k]
        a, b = seeds[h]
        if rejected[h] or not (free[a] and free[b]) or count[h] < 2:
            k += 1
            continue
        built = build(h)
        if built is None:
            rejected[h] = True
            continue
        keep, hit = built
        rivals = []
        if len(keep) <= settings.verify_max_views:
            shares = ((seeds == a) | (seeds == b)).any(axis=1) & free[seeds].all(axis=1)
            rivals = [int(g) for g in np.flatnonzero((count == count[h]) & ~rejected & shares) if g != h]
        if rivals:
            # Few views leave room for a wrong pairing that is geometrically possible (two
            # plates facing each other across a street); among the rival proposals for the
            # same boxes, the one a single plate explains best wins.
            scored = []
            for g, built_g in [(h, built)] + [(g, build(g)) for g in rivals]:
                if built_g is None or len(built_g[0]) > settings.verify_max_views:
                    continue
                rms = plate_rms(g, *built_g)
                if acceptable(built_g[0], rms):
                    scored.append((rms, g, built_g))
                elif g == h:
                    rejected[h] = True
            if not scored:
                rejected[h] = True
                continue
            _, g, (keep, hit) = min(scored, key=lambda t: t[0])
            if g != h:
                h = g  # take the rival now; proposal h is looked at again on the next pass
            else:
                k += 1
        else:
            k += 1
        if len({det_photo[m] for m in keep}) < 2:
            rejected[h] = True
            continue
        free[keep] = False
        tracks.append(SignTrack(sorted(keep), hit.X, hit.rms_distance_m))
    return tracks, [int(i) for i in np.flatnonzero(free)]
