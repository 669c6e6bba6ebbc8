"""The Detect & Embed job without Blender: poses, ground, the detector worker, localisation.

``EmbedJob`` does the work in small steps so that a modal operator can advance it from a timer
and keep Blender responsive (``step()`` never blocks for long: the slow parts run in the worker
process or on a thread), while background mode and the command line ``run()`` it to the end.
It reads the user's files and writes nothing anywhere; the result is an ``Inventory`` for
``blender/placement.place_signs``. Any failure is an ``InputError`` naming the file (or the
photo, or the detector setting) at fault, raised from ``step()``; a failed or cancelled job has
stopped its worker.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, replace
from pathlib import Path

from .detector_tiling import LARGEST_SIGN_PX, check_tiling
from .errors import InputError
from .inventory import DOUBTFUL_FLAGS
from .templates import DEFAULT_STYLE, sign_style

# Where the job's progress fraction goes by stage (the detector takes most of the time).
STAGES = {"poses": (0.0, 0.03), "ground": (0.03, 0.08), "worker": (0.08, 0.12),
          "detect": (0.12, 0.85), "locate": (0.85, 1.0)}
LOCATE_METHODS = ("refined", "paper")
# Cameras further than this from the scene's origin do not show the scene's place...
FAR_APART_M = 50_000.0
# ...nor tiles further than this from the cameras' centre.
TILES_FAR_M = 5_000.0
Progress = Callable[[float, str], "bool | None"]
# Worker errors that skip one photo (counted against max_unreadable) rather than fail the run: it
# cannot be read, or (on a cluster) every actor that took it died.
PHOTO_SKIPPED = ("unreadable_photo", "worker_lost")


@dataclass(frozen=True)
class EmbedSettings:
    """What a user may tune: the detector's threshold and tiling, and a little of localisation."""

    score_threshold: float = 0.5     # detections below are ignored
    tile: int = 1024                 # detector tile side (px); smaller uses less memory
    overlap: int = LARGEST_SIGN_PX   # so every sign lies whole in some tile
    device: str = "auto"             # cpu, cuda or auto
    method: str = "refined"          # "paper": ratio test only, box centre of the points, z = ax + by + c
    min_points: int = 12             # fewer matched points: placed from the boxes alone (low_support)
    max_reprojection_px: float = 2.0
    place_doubtful: bool = False     # place doubtful signs too (core.inventory.DOUBTFUL_FLAGS)
    max_unreadable: float = 0.1      # the run fails when a larger share of the photos cannot be read
    style: str = DEFAULT_STYLE       # the city's sign style (core.templates.STYLES)

    def checked(self) -> "EmbedSettings":
        def bad(name, why):
            raise InputError(None, name, f"{getattr(self, name)!r}: {why}")

        if not 0.0 <= float(self.score_threshold) <= 1.0:
            bad("score_threshold", "expected a number in [0, 1]")
        check_tiling(self.tile, self.overlap)
        if self.method not in LOCATE_METHODS:
            bad("method", f"expected one of {', '.join(LOCATE_METHODS)}")
        if int(self.min_points) < 3:
            bad("min_points", "expected at least 3")
        if not float(self.max_reprojection_px) > 0.0:
            bad("max_reprojection_px", "expected a positive number of pixels")
        if not 0.0 <= float(self.max_unreadable) < 1.0:
            bad("max_unreadable", "expected a share in [0, 1)")
        sign_style(self.style)
        return self

    def worker_options(self) -> dict:
        from .detection_store import detection_options

        return detection_options(self.tile, self.overlap, self.score_threshold)

    def locate_settings(self, ground=None):
        from .localize import LocateSettings

        base = LocateSettings.paper() if self.method == "paper" else LocateSettings()
        return replace(base, min_points=int(self.min_points),
                       max_reprojection_px=float(self.max_reprojection_px), ground=ground, style=self.style)


class EmbedJob:
    """Detect & Embed's work up to the inventory. ``step()`` until ``done``, or ``run()``.

    ``fraction`` (0..1) and ``message`` say where it is; ``inventory`` is the result;
    ``notes`` are things the user should know that are not errors.
    """

    def __init__(self, photos_dir, pose_file, python: str, checkpoint: str, tiles_dir=None,
                 settings: EmbedSettings = EmbedSettings(), scene_georef=None, block=None,
                 only_photos=None, store_dir=None, reuse: bool = True, area=None, scene_ground=None,
                 ray: str | None = None, ray_threads: int | None = None, locate_cells=None):
        """``scene_georef``: the frame the result will be placed into (checked against the pose
        file's before any detection); ``block``: the BlocksExchange block to read; ``only_photos``:
        the pose names to detect (all when None); ``store_dir``: where detections are kept photo by
        photo (``core.detection_store``), ``reuse``: whether kept ones stand in for detecting;
        ``area``: ``(x_min, y_min, x_max, y_max)`` in the scene's CRS (the pose file's without a
        scene): only photos that see it are detected, only signs inside it are kept;
        ``scene_ground``: the ground of the meshes already in the scene (``height_at(xy)`` in the
        scene's local frame), used instead of reading ``tiles_dir``; ``ray``: the Ray cluster
        the worker fans the photos out to (``ray_cluster``'s addresses), ``ray_threads`` the CPU
        threads of each of its actors; ``locate_cells``: where this process can reach that cluster
        too, how ground cells are located there (``ground_cells.locate_by_cells``' argument): the
        signs are then located cell by cell as its tasks."""
        self.photos_dir = Path(photos_dir) if photos_dir else None
        self.pose_file = Path(pose_file) if pose_file else None
        self.tiles_dir = Path(tiles_dir) if tiles_dir else None
        self.python, self.checkpoint = python, checkpoint
        self.settings = settings
        self.scene_georef, self.block = scene_georef, block
        self.only_photos = None if only_photos is None else list(only_photos)
        self.store_dir, self.reuse = (Path(store_dir) if store_dir else None), reuse
        self.area = None if area is None else tuple(float(v) for v in area)
        if self.area is not None and not (len(self.area) == 4 and self.area[2] > self.area[0]
                                          and self.area[3] > self.area[1]):
            raise InputError(None, "area", f"{list(self.area)}: expected x_min, y_min, x_max, y_max with min < max")
        self.scene_ground = scene_ground
        self.ray, self.ray_threads = (ray or None), ray_threads
        self.cluster: dict | None = None   # the Ray cluster the worker drove (its hello's "cluster")
        self.locate_cells = locate_cells
        self._area_corners = None   # the area in the pose file's frame, once the poses are read
        # What the run did, for reports and the headless summary.
        self.counts = {"photos": 0, "detected": 0, "kept": 0, "unreadable": 0, "detections": 0}
        self.unreadable: list[dict] = []
        self.seconds: dict[str, float] = {}
        self._keys: dict[str, str] = {}   # camera name -> photo key in the store
        self.fraction, self.message = 0.0, "starting"
        self.done = False
        self.inventory = None
        self.notes: list[str] = []
        self.poses = None
        self.detections = []
        self.worker = None
        self._request = None
        self._cancelled = threading.Event()
        self._wait_s = 0.0
        self._steps = self._work()

    # --- driving ---

    def step(self, wait_s: float = 0.0) -> bool:
        """Advance a little (waiting up to ``wait_s`` for the worker); True once finished."""
        if self.done:
            return True
        if self._cancelled.is_set():
            raise InterruptedError("Detect & Embed cancelled")
        self._wait_s = wait_s
        try:
            next(self._steps)
        except StopIteration:
            self.done = True
        except BaseException:
            self._stop_worker()
            raise
        return self.done

    def run(self, progress: Progress | None = None):
        """Run to the end, blocking; ``progress(fraction, message)`` returning False cancels."""
        while not self.step(wait_s=0.2):
            if progress is not None and progress(self.fraction, self.message) is False:
                self.cancel()
                raise InterruptedError("Detect & Embed cancelled")
        if progress is not None:
            progress(1.0, self.message)
        return self.inventory

    def cancel(self) -> None:
        """Stop at once: the worker is shut down; the job cannot be resumed."""
        self._cancelled.set()
        if self._request is not None:
            self._request.cancel()
        self._stop_worker()
        self._steps.close()

    def _stop_worker(self) -> None:
        if self.worker is not None:
            self.worker.close()

    def _at(self, stage: str, within: float, message: str) -> None:
        lo, hi = STAGES[stage]
        self.fraction = lo + (hi - lo) * min(max(within, 0.0), 1.0)
        self.message = message

    # --- the work, one yield per step ---

    def _work(self):
        from .poses import read_poses
        from .poses.photo_names import photo_folder

        if self.photos_dir is None:
            raise InputError(None, "Photos", "no photos folder is set")
        if self.pose_file is None:
            raise InputError(None, "Pose File", "no pose file is set")
        self.settings.checked()
        started = time.monotonic()
        self._at("poses", 0.0, f"reading {self.pose_file.name}")
        yield
        self.poses = yield from self._in_thread(lambda: read_poses(self.pose_file, block=self.block))
        cameras = self._chosen(self.poses.cameras)
        files = yield from self._in_thread(
            lambda: photo_folder(self.photos_dir).photos([c.name for c in cameras], self.poses.source))
        self._check_scene_frame(cameras)
        self.counts["photos"] = len(cameras)
        ground = None
        if self.scene_ground is not None:
            from .crs import reframe
            from .ground import ReframedGround

            frame = self.scene_georef or self.poses.georef
            ground = ReframedGround(self.scene_ground, reframe(self.poses.georef, frame),
                                    reframe(frame, self.poses.georef))
        elif self.tiles_dir is not None:
            self._at("ground", 0.0, f"reading the ground from {self.tiles_dir.name}")
            yield
            ground = yield from self._in_thread(lambda: self._ground(cameras))
        if self.area is not None:
            cameras = self._seeing_the_area(cameras, ground)
            self.counts["photos"] = len(cameras)
        self.seconds["read"] = time.monotonic() - started

        started = time.monotonic()
        todo, store = cameras, None
        if self.store_dir is not None:
            self._at("worker", 0.0, "looking for kept detections")
            yield
            if self.reuse:
                todo, store = yield from self._in_thread(lambda: self._kept(cameras, files))
            else:   # nothing to look up: each photo is hashed when its answer is kept
                store = yield from self._in_thread(self._store)
        if todo:
            yield from self._detect(todo, files, store)
        self._check_unreadable()
        self.seconds["detect"] = time.monotonic() - started

        started = time.monotonic()
        # In pose-file order whatever came first (kept or detected), so a resumed run locates
        # exactly what an uninterrupted one does.
        order = {c.name: k for k, c in enumerate(cameras)}
        self.detections.sort(key=lambda d: order[d.photo])
        self._at("locate", 0.0, f"locating {len(self.detections)} detections")
        yield
        from .localize import locate_signs

        settings = self.settings.locate_settings(ground)

        def progress(done, total, stage):
            self._at("locate", done / max(total, 1), f"{stage} {done}/{total}")
            return not self._cancelled.is_set()

        if self.locate_cells is None:
            self.inventory = yield from self._in_thread(
                lambda: locate_signs(self.poses, self.photos_dir, self.detections, settings, progress))
        else:
            from .ground_cells import DEFAULT_CELL_M, locate_by_cells

            self.inventory = yield from self._in_thread(
                lambda: locate_by_cells(self.poses, self.photos_dir, self.detections, settings, DEFAULT_CELL_M,
                                        locate_cells=self.locate_cells, progress=progress))
        self.seconds["locate"] = time.monotonic() - started
        if self.area is not None:
            self._keep_inside_the_area()
        self._at("locate", 1.0, f"{len(self.inventory.signs)} signs located from "
                                f"{len(self.detections)} detections")
        doubtful = sum(s.doubtful for s in self.inventory.signs)
        if doubtful and not self.settings.place_doubtful:
            self.notes.append(f"{doubtful} doubtful sign(s) not placed (kept in the inventory, flagged "
                              f"{' or '.join(DOUBTFUL_FLAGS)}); to place them, turn on Place Doubtful Signs "
                              "(headless: --place-doubtful)")

    def _chosen(self, cameras):
        """The cameras of the run: all, or those ``only_photos`` names (each must be a pose's)."""
        if self.only_photos is None:
            return list(cameras)
        by_name = {c.name: c for c in cameras}
        unknown = [n for n in self.only_photos if n not in by_name]
        if unknown:
            raise InputError(self.pose_file, None, f"{len(unknown)} chosen photo(s) are not in the pose file: "
                             + ", ".join(unknown[:5]))
        if not self.only_photos:
            raise InputError(None, "Selected Cameras Only", "no camera is chosen")
        return [by_name[n] for n in dict.fromkeys(self.only_photos)]

    def _check_scene_frame(self, cameras) -> None:
        """Refuse, before any detection, a pose file whose frame cannot reach the scene's, or whose
        cameras lie too far from the scene's origin to show the same place."""
        if self.scene_georef is None:
            return
        import numpy as np

        from .crs import check_metric, crs_name, reframe

        check_metric(self.scene_georef.crs, None, "the scene's georeference")
        move = reframe(self.poses.georef, self.scene_georef, self.pose_file, "georeference")
        centre = move.points(np.mean([c.C for c in cameras], axis=0))
        far = float(np.hypot(centre[0], centre[1]))
        if np.any(self.scene_georef.origin[:2]) and far > FAR_APART_M:
            raise InputError(self.pose_file, "georeference",
                             f"the cameras lie {far / 1000:.1f} km from the scene's origin "
                             f"({crs_name(self.scene_georef.crs)}, "
                             + ", ".join(f"{v:.1f}" for v in self.scene_georef.origin)
                             + "): the pose file and the scene do not show one place")

    def _area_local(self):
        """The area's corners ``[4, 2]`` in the pose file's local frame (worked out once)."""
        if self._area_corners is None:
            self._area_corners = self._area_in_pose_frame()
        return self._area_corners

    def _area_in_pose_frame(self):
        import numpy as np

        from .crs import reframe

        x0, y0, x1, y1 = self.area
        frame = self.scene_georef or self.poses.georef
        corners = np.array([[x0, y0, 0.0], [x1, y0, 0.0], [x1, y1, 0.0], [x0, y1, 0.0]])
        return reframe(frame, self.poses.georef, None, "area").points(frame.to_local(corners))[:, :2]

    def _seeing_the_area(self, cameras, ground):
        """The cameras whose photos see some of the area (a grid over it, on the ground)."""
        import numpy as np

        corners = self._area_local()
        lo, hi = corners.min(axis=0), corners.max(axis=0)
        u = np.linspace(0.0, 1.0, 9)
        xy = (lo + (hi - lo) * np.stack(np.meshgrid(u, u), -1).reshape(-1, 2))
        if ground is not None:
            z = ground.height_at(xy)
        elif len(self.poses.tie_points):
            z = np.full(len(xy), float(np.median(self.poses.tie_points.xyz[:, 2])))
        else:
            z = np.full(len(xy), -float(self.poses.georef.origin[2]))   # CRS height 0
        points = np.column_stack([xy, z])
        seeing = [c for c in cameras if c.sees(points).any()]
        if not seeing:
            raise InputError(None, "area", f"no photo of {self.pose_file.name} sees the area "
                                           f"{', '.join(f'{v:.1f}' for v in self.area)}")
        return seeing

    def _keep_inside_the_area(self) -> None:
        """Drop the located signs whose centres lie outside the area (seen from its edge photos)."""
        import numpy as np

        from .inventory import Inventory

        corners = self._area_local()                      # [4, 2], counter-clockwise
        edges = np.roll(corners, -1, axis=0) - corners
        inside = []
        for sign in self.inventory.signs:
            to_point = sign.center[:2] - corners
            inside.append(bool(np.all(edges[:, 0] * to_point[:, 1] - edges[:, 1] * to_point[:, 0] >= 0.0)))
        outside = len(inside) - sum(inside)
        if outside:
            self.notes.append(f"{outside} sign(s) located outside the area were left out")
        self.inventory = Inventory(self.inventory.georef, [s for s, keep in zip(self.inventory.signs, inside) if keep],
                                   self.inventory.unlocated)

    def _store(self):
        from .detection_store import DetectionStore

        return DetectionStore(self.store_dir, self.checkpoint, self.settings.worker_options())

    def _kept(self, cameras, files):
        """``(cameras still to detect, the store)``: photos whose detections are kept are added
        from the store; photos that cannot even be read for their key are counted unreadable."""
        from .detection_store import file_key

        store = self._store()
        self._keys, todo = {}, []
        for cam in cameras:
            if self._cancelled.is_set():
                raise InterruptedError("Detect & Embed cancelled")
            path = files[cam.name]
            try:
                self._keys[cam.name] = key = file_key(path)
            except InputError as e:
                self._skip(cam.name, path, e.message)
                continue
            try:
                kept = store.get(key)
                if kept is not None:
                    self._add_detections(cam, {"photo": cam.name, "detections": kept}, store.path(key))
            except InputError as e:
                self.notes.append(f"kept detections of {cam.name} are damaged and were detected again ({e})")
                kept = None
            if kept is None:
                todo.append(cam)
            else:
                self.counts["kept"] += 1
        return todo, store

    def _detect(self, cameras, files, store):
        """Run the worker over ``cameras``' photos, keeping each photo's answer as it comes."""
        self._at("worker", 0.5, "starting the detector")
        yield
        from .worker_client import DetectorWorker

        self.worker = DetectorWorker(self.python, self.checkpoint, self.settings.device, self.ray, self.ray_threads)
        while not self.worker.ready(self._wait_s):
            yield
        self.cluster = self.worker.info.get("cluster")
        paths = [files[c.name] for c in cameras]
        by_path = {os.fspath(p): c for p, c in zip(paths, cameras)}
        self._request = self.worker.detect(paths, self.settings.worker_options())
        where = (f" on the Ray cluster at {self.cluster['address']} ({self.cluster['actors']} detectors)"
                 if self.cluster else "")
        self._at("detect", 0.0, f"detecting signs in {len(paths)} photos{where}")
        yield
        answered = 0
        while not self._request.finished:
            for event in self._request.poll(self._wait_s):
                kind = event["type"]
                if kind == "progress":
                    within = event["done"] / max(event["total"], 1)
                    self._at("detect", (answered + within) / len(paths),
                             f"detecting: photo {answered + 1} of {len(paths)} ({event['photo']})")
                elif kind == "result":
                    cam = by_path[event["path"]]
                    self._add_detections(cam, event, self.checkpoint)
                    if store is not None:
                        self._keep(store, cam.name, files[cam.name], event["detections"], event.get("photo_key"))
                    self.counts["detected"] += 1
                    answered += 1
                elif kind == "error" and event.get("code") in PHOTO_SKIPPED and event.get("path") in by_path:
                    self._skip(by_path[event["path"]].name, event["path"], event.get("message", ""),
                               read=event["code"] == "unreadable_photo")
                    answered += 1
                elif kind == "error":
                    raise InputError(event.get("path"), None, _photo_error(event))
                elif kind == "cancelled":
                    raise InterruptedError("Detect & Embed cancelled")
            yield
        self.worker.close()
        self.worker = None

    def _keep(self, store, name: str, path, detections, key: str | None = None) -> None:
        """Keep a photo's answer in the store (its key from the look-up, or the one a cluster's
        actor hashed, else hashed now)."""
        from .detection_store import file_key

        key = self._keys.get(name) or key
        if key is None:
            try:
                key = self._keys[name] = file_key(path)
            except InputError:   # gone since it was detected: nothing to key it by
                return
        store.put(key, name, detections)

    def _skip(self, name: str, path, why: str, read: bool = True) -> None:
        """Skip a photo that cannot be read (or, ``read`` False, detected: its actors died)."""
        self.counts["unreadable"] += 1
        self.unreadable.append({"photo": name, "path": os.fspath(path), "reason": why, "read": read})

    def _check_unreadable(self) -> None:
        """Unreadable photos are skipped and named; too many of them fail the run."""
        n, total = self.counts["unreadable"], max(self.counts["photos"], 1)
        if not n:
            return
        names = ", ".join(u["photo"] for u in self.unreadable[:5]) + (f" and {n - 5} more" if n > 5 else "")
        what = "read" if all(u["read"] for u in self.unreadable) else "read or detected"
        if n / total > self.settings.max_unreadable:
            raise InputError(self.photos_dir, None, f"{n} of {total} photos cannot be {what} ({names}), more "
                             f"than the {100 * self.settings.max_unreadable:.0f} % a run may skip; first: "
                             f"{self.unreadable[0]['reason']}")
        self.notes.append(f"{n} of {total} photos could not be {what} and were skipped: {names}")

    def to_place(self):
        """The inventory Detect & Embed places: without the doubtful signs unless the settings
        ask for them."""
        return self.inventory.placeable(self.settings.place_doubtful)

    def _in_thread(self, work):
        """Run ``work()`` on a thread, yielding until it is done; its result or its error."""
        future: Future = Future()

        def target():
            try:
                future.set_result(work())
            except BaseException as e:
                future.set_exception(e)

        threading.Thread(target=target, daemon=True, name="roadsign-embed").start()
        while not future.done():
            if self._wait_s:
                _wait(future, self._wait_s)
            yield
        return future.result()

    def _ground(self, cameras):
        import numpy as np

        from .gltf_mesh import UnsupportedGltf
        from .ground import read_mesh_ground

        try:
            ground = read_mesh_ground(self.tiles_dir, self.poses.georef)
        except UnsupportedGltf as e:
            # Blender still imports such tiles for show; only the ground is done without.
            self.notes.append(f"{e}; poles stand at the standard mounting height")
            return None
        lo, hi = ground.extent()   # from the tile index: no tile is read for it
        centre = np.mean([c.C[:2] for c in cameras], axis=0)
        gap = float(np.linalg.norm(np.maximum(0.0, np.maximum(lo - centre, centre - hi))))
        if gap > TILES_FAR_M:
            raise InputError(self.tiles_dir, None, f"the tiles lie {gap / 1000:.1f} km from the cameras of "
                             f"{self.pose_file.name}: they do not cover the photographed place")
        return ground

    def _add_detections(self, camera, event, source) -> None:
        """A photo's detections, checked against its camera; ``source`` is named in an error."""
        from .association import Detection
        from .detections import check_detection

        found = [Detection(camera.name, *check_detection(source, f"{event['photo']}[{i}]", det,
                                                         camera.width, camera.height))
                 for i, det in enumerate(event["detections"])]
        self.detections.extend(found)
        self.counts["detections"] += len(found)


def _wait(future: Future, seconds: float) -> None:
    try:
        future.exception(timeout=seconds)
    except Exception:   # a timeout, or the work's own error, which result() raises later
        pass


def _photo_error(event: dict) -> str:
    code = event.get("code")
    message = event.get("message", "")
    if code == "unreadable_photo":
        return "the detector cannot read this photo (missing, unreadable or not an image)"
    if code == "bad_cluster":
        return message
    if code == "out_of_memory":
        return f"the detector ran out of memory on this photo; try a smaller tile ({message})"
    return f"the detector failed on this photo: {message}"
