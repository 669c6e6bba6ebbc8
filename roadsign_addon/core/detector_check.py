"""Check Detector: start the worker, read its handshake, time one tile.

A :class:`DetectorCheck` moves one stage at a time (``step()`` never blocks for long), so the
add-on runs it from a timer; :func:`check_detector` runs it to the end (background mode,
``roadsign`` scripts, tests). Its result says what a user needs to trust the setting: which
device, which model and classes, and how long a tile of the size Detect & Embed uses takes.
Every failure is a WorkerError naming the interpreter or the weights, never a traceback.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from .worker_client import DetectorWorker, WorkerError

CHECK_NAME = "check.json"   # the last check's result, in the detector's home folder


@dataclass(frozen=True)
class CheckResult:
    python: str
    checkpoint: str
    device: str
    model: dict                 # the hello's "model": builder, kwargs, classes, checkpoint
    tile_px: int
    tile_seconds: float         # one tile, request sent to done (the model loaded already)
    start_seconds: float        # process start to handshake (importing torch, loading weights)
    detections: int
    cluster: dict | None = None  # the hello's "cluster" where the worker drives a Ray cluster

    def summary(self) -> str:
        kwargs = self.model.get("kwargs", {})
        model = "-".join(str(kwargs[k]) for k in ("variant", "depth") if k in kwargs) or self.model.get("builder", "?")
        c = self.cluster
        where = (f"Ray cluster at {c.get('address')}: {c.get('actors')} actors on {'/'.join(c.get('devices', []))}, "
                 f"{c.get('nodes')} nodes, {c.get('cpus')} CPUs, {c.get('gpus')} GPUs" if c else self.device)
        return (f"{where}, {model}, classes {', '.join(self.model.get('classes', []))}; "
                f"one {self.tile_px} px tile in {self.tile_seconds:.2f} s (started in {self.start_seconds:.1f} s)")

    def to_json(self) -> dict:
        return {"python": self.python, "checkpoint": self.checkpoint, "device": self.device, "model": self.model,
                "tile_px": self.tile_px, "tile_seconds": self.tile_seconds, "start_seconds": self.start_seconds,
                "detections": self.detections, "cluster": self.cluster, "summary": self.summary(),
                "checked": time.strftime("%Y-%m-%dT%H:%M:%S")}


def _test_tile(folder: Path, side: int) -> Path:
    """A photo of ``side`` px, a grey ramp: the time of a tile does not depend on what it shows."""
    import cv2
    import numpy as np

    ramp = np.linspace(60, 200, side, dtype=np.float32).astype(np.uint8)
    image = np.repeat(np.broadcast_to(ramp[None, :], (side, side))[..., None], 3, axis=2)
    path = folder / "check-tile.png"
    if not cv2.imwrite(str(path), image):
        raise WorkerError(path, None, "cannot write the check's test tile")
    return path


class DetectorCheck:
    """One check in stages: ``step()`` returns True once finished (``result`` or ``error`` set)."""

    def __init__(self, python: str, checkpoint: str, device: str = "auto", tile: int = 1024,
                 ray: str | None = None, ray_threads: int | None = None):
        """``ray``: the Ray cluster the worker drives (``ray_cluster``'s addresses), checked too."""
        self.python, self.checkpoint, self.device, self.tile = python, checkpoint, device, tile
        self.ray, self.ray_threads = ray or None, ray_threads
        self.result: CheckResult | None = None
        self.error: WorkerError | None = None
        self.stage = "starting the detector"
        self._tmp = tempfile.TemporaryDirectory(prefix="roadsign-check-")
        self._started = time.monotonic()
        self._hello_at = 0.0
        self._sent_at = 0.0
        self._request = None
        self._detections = 0
        self._worker: DetectorWorker | None = None

    def step(self, wait: float = 0.1) -> bool:
        if self.result is not None or self.error is not None:
            return True
        try:
            return self._advance(wait)
        except WorkerError as error:
            self.error = error
            self.close()
            return True

    def _advance(self, wait: float) -> bool:
        if self._worker is None:
            self._worker = DetectorWorker(self.python, self.checkpoint, self.device, self.ray, self.ray_threads)
            return False
        if self._request is None:
            if not self._worker.ready(wait):
                return False
            self._hello_at = time.monotonic()
            self.stage = f"detecting one {self.tile} px tile on {self._worker.info.get('device')}"
            photo = _test_tile(Path(self._tmp.name), self.tile)
            self._sent_at = time.monotonic()
            self._request = self._worker.detect([photo], {"tile": self.tile})
            return False
        for event in self._request.poll(wait):
            if event["type"] == "result":
                self._detections += len(event.get("detections", []))
            elif event["type"] == "error":
                raise WorkerError(self.python, None, f"the detector failed on the test tile: {event.get('message')}")
            elif event["type"] == "done":
                info = self._worker.info
                self.result = CheckResult(self.python, self.checkpoint, info.get("device", "?"), info.get("model") or {},
                                          self.tile, time.monotonic() - self._sent_at,
                                          self._hello_at - self._started, self._detections, info.get("cluster"))
                self.close()
                return True
        return False

    def close(self) -> None:
        if self._worker is not None:
            self._worker.close()
        self._tmp.cleanup()


def check_detector(python: str, checkpoint: str, device: str = "auto", tile: int = 1024,
                   timeout: float = 600.0, ray: str | None = None, ray_threads: int | None = None) -> CheckResult:
    """Run a check to its end; a WorkerError when the detector does not work."""
    check = DetectorCheck(python, checkpoint, device, tile, ray, ray_threads)
    end = time.monotonic() + timeout
    while not check.step(0.5):
        if time.monotonic() > end:
            check.close()
            raise WorkerError(python, None, f"the detector check did not finish within {timeout:.0f} s")
    if check.error is not None:
        raise check.error
    return check.result


def _checked_what(python: str, checkpoint: str, extension_version: str, ray: str = "") -> dict:
    """What a check's result holds for: the interpreter, the weights file as it is now (a new
    release ships new weights at the same path), the extension's version and the Ray cluster
    (none: "")."""
    try:
        stat = os.stat(checkpoint)
        weights = [stat.st_size, stat.st_mtime_ns]
    except OSError:
        weights = None
    return {"python": python, "checkpoint": checkpoint, "weights_file": weights, "extension_version": extension_version,
            "ray": ray or ""}


def save_check(home: str | os.PathLike, result: CheckResult, extension_version: str, ray: str = "") -> None:
    from .files import write_text_atomic

    Path(home).mkdir(parents=True, exist_ok=True)
    record = {**result.to_json(), **_checked_what(result.python, result.checkpoint, extension_version, ray)}
    write_text_atomic(Path(home) / CHECK_NAME, json.dumps(record, indent=1))


def last_check(home: str | os.PathLike, python: str, checkpoint: str, extension_version: str,
               ray: str = "") -> dict | None:
    """The saved result of the last check, if it was of this interpreter, these weights, this
    version of the extension (after an upgrade, the detector is to be checked again) and this
    Ray cluster."""
    try:
        saved = json.loads((Path(home) / CHECK_NAME).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(saved, dict):
        return None
    now = _checked_what(python, checkpoint, extension_version, ray)
    return saved if all(saved.get(k) == v for k, v in now.items()) else None
