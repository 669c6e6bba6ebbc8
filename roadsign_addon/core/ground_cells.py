"""Localisation by ground cells: a city's detections split by space, each cell located on its
own (a task each, on a cluster or one after another here), the signs gathered once.

A detection's box centre casts a ray, and the sign it shows hangs a few metres above the ground
(``AssociationSettings``' heights), so seen from above the sign lies on that ray's stretch between
those heights. A detection goes to every cell whose square, widened by the halo, that stretch
crosses: every view of a sign then reaches the cell that holds the sign's centre, whatever its
angle, and the halo covers what the rays miss the centre by (plate size, pose error). A sign
belongs to the cell holding its centre, so a sign near a border, located in two cells, is kept
once.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .association import AssociationSettings, Detection

# Beyond the plate heights themselves: the ground under a ray is taken where the ray meets the
# ground height under its camera's look point, and may be off by this much on sloping streets.
GROUND_SLACK_M = 3.0
HALO_M = 5.0
DEFAULT_CELL_M = 200.0     # a cell's side where none is chosen: a few blocks, a few hundred photos
MAX_STRETCH_M = 300.0      # a ray nearly level with the ground: no more of it than this


@dataclass
class GroundCell:
    """One square of the ground, ``[x0, x0 + side) x [y0, y0 + side)`` (local frame), and the
    detections (indices) whose rays cross it or its halo."""

    x0: float
    y0: float
    side: float
    detections: list[int] = field(default_factory=list)

    def holds(self, xy) -> bool:
        x, y = float(xy[0]), float(xy[1])
        return self.x0 <= x < self.x0 + self.side and self.y0 <= y < self.y0 + self.side


def ray_stretches(cameras: dict, detections: list[Detection], ground=None,
                  settings: AssociationSettings = AssociationSettings()) -> np.ndarray:
    """Each detection's ray between the lowest and highest a plate hangs: ``[N, 2, 2]`` (the two
    ends seen from above)."""
    out = np.zeros((len(detections), 2, 2))
    for k, d in enumerate(detections):
        cam = cameras[d.photo]
        origin, direction = (a[0] for a in cam.ray(d.centre[None]))
        z = 0.0
        if ground is not None:      # the ground where the ray meets the plane of height 0, once
            t0 = -origin[2] / direction[2] if direction[2] < -1e-6 else 0.0
            z = float(ground.height_at((origin + t0 * direction)[None, :2])[0])
        lo = z + settings.min_above_ground_m - GROUND_SLACK_M
        hi = z + settings.max_above_ground_m + GROUND_SLACK_M
        if direction[2] < -1e-6:
            ends = [(hi - origin[2]) / direction[2], (lo - origin[2]) / direction[2]]
        else:
            ends = [0.0, MAX_STRETCH_M]
        ends = np.clip(ends, 0.0, None)
        ends[1] = min(ends[1], ends[0] + MAX_STRETCH_M)
        out[k] = [(origin + t * direction)[:2] for t in ends]
    return out


def ground_cells(stretches: np.ndarray, side_m: float, halo_m: float = HALO_M) -> list[GroundCell]:
    """The cells of side ``side_m`` (a grid from the origin) that some stretch ``[N, 2, 2]`` reaches,
    each with the detections whose stretch crosses its square widened by ``halo_m``."""
    cells: dict[tuple[int, int], GroundCell] = {}
    step = min(side_m, halo_m) / 2
    for k, (a, b) in enumerate(stretches):
        n = max(2, int(np.ceil(np.linalg.norm(b - a) / step)) + 1)
        points = a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)
        keys = set()
        for lo_i, lo_j, hi_i, hi_j in zip(*np.floor((points - halo_m) / side_m).T.astype(int),
                                          *np.floor((points + halo_m) / side_m).T.astype(int)):
            keys.update((i, j) for i in range(lo_i, hi_i + 1) for j in range(lo_j, hi_j + 1))
        for key in keys:
            cells.setdefault(key, GroundCell(key[0] * side_m, key[1] * side_m, side_m)).detections.append(k)
    return [cells[key] for key in sorted(cells)]


def locate_by_cells(poses, photos_dir, detections: list[Detection], settings, side_m: float,
                    halo_m: float = HALO_M, locate_cells=None, progress=None):
    """``localize.locate_signs`` one ground cell at a time, the signs gathered once: the same
    inventory as locating all at once where every sign's views reach its cell. Detections in
    photos without a pose reach no cell and are left out.

    ``locate_cells(poses, photos_dir, parts, settings)`` locates each part (a cell's detections)
    and yields ``(part index, Inventory)`` in any order (a cluster's tasks as they finish); by
    default each in turn here. ``progress(done, total, stage)`` returning False cancels.
    """
    from .inventory import Inventory
    from .localize import number_signs

    cameras = {c.name: c for c in poses.cameras}
    known = [i for i, d in enumerate(detections) if d.photo in cameras]
    cells = ground_cells(ray_stretches(cameras, [detections[i] for i in known], settings.ground,
                                       settings.association), side_m, halo_m)
    parts = [[detections[known[i]] for i in cell.detections] for cell in cells]
    located = {}
    for index, part in (locate_cells or locate_each)(poses, photos_dir, parts, settings):
        located[index] = part
        if progress is not None and progress(len(located), len(cells), "locating cells") is False:
            raise InterruptedError("localisation cancelled")
    # Gathered in cell order whatever order the cells finished in, so the numbering is the same.
    signs, unlocated, used = [], {}, set()
    for n, cell in enumerate(cells):
        part = located[n]
        for sign in part.signs:
            if cell.holds(sign.center):
                signs.append(sign)
                used.update((s["photo"], tuple(s["box"])) for s in sign.source)
        for u in part.unlocated:
            unlocated.setdefault((u.photo, tuple(u.box)), u)
    left = [u for key, u in unlocated.items() if key not in used]
    return Inventory(poses.georef, number_signs(signs), left)


def locate_each(poses, photos_dir, parts, settings):
    """``(index, Inventory)`` of each part located in turn, in this process."""
    from .localize import locate_signs

    for index, part in enumerate(parts):
        yield index, locate_signs(poses, photos_dir, part, settings)
