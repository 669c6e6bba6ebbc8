"""Detections kept photo by photo, so a re-run, or a run after a cancel or a crash, detects only
the photos it has not seen.

A photo's detections are kept under a key made of what decides them: the photo's bytes, the
weights file's bytes and the detector settings (tile, overlap, score threshold). A renamed or
moved photo keeps its detections; an edited one, other weights or other settings do not. Layout::

    <folder>/<settings key>/<first 2 hex of the photo key>/<photo key>.json

each file ``{"photo": name, "detections": [DET.json entries]}``, written whole or not at all,
as soon as the worker answers for that photo. Nothing is ever deleted here: the folder is a cache
the user may remove.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

from .errors import InputError
from .files import cache_dir, read_json, write_text_atomic

# Photos are hashed in blocks of this size (a 42 MP JPEG is ~20 MB).
HASH_BLOCK = 1 << 20
KEY_CHARS = 32


def default_folder() -> Path:
    """Where detections are kept when no folder is chosen: the user's cache (an installed add-on
    keeps its own in the extension's user folder)."""
    return cache_dir("detections")


def add_arguments(parser) -> None:
    """``--resume`` and ``--detections-dir``, for the commands that detect."""
    parser.add_argument("--resume", action="store_true",
                        help="reuse the detections kept from earlier runs (same photos, weights and detector "
                             "settings): only photos without them are detected")
    parser.add_argument("--detections-dir", metavar="DIR",
                        help="where each photo's detections are kept as it is answered (default: the user's "
                             "cache folder)")


def detection_options(tile: int, overlap: int, score_threshold: float) -> dict:
    """The detector settings that decide a photo's detections, as the store keys them (the batch
    size does not change them)."""
    return {"tile": int(tile), "overlap": int(overlap), "score_threshold": float(score_threshold)}


def file_key(path: str | os.PathLike) -> str:
    """The SHA-256 of a file's bytes (hex, shortened: a collision of 128 bits is not a concern)."""
    digest = hashlib.sha256()
    try:
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(HASH_BLOCK), b""):
                digest.update(block)
    except OSError as e:
        raise InputError(path, None, f"cannot be read ({e.strerror or e})") from None
    return digest.hexdigest()[:KEY_CHARS]


class DetectionStore:
    """The kept detections of one detector (weights + settings) in ``folder``."""

    def __init__(self, folder: str | os.PathLike, checkpoint: str | os.PathLike, options: dict):
        self.folder = Path(folder)
        settings = {"weights": file_key(checkpoint), "options": {k: options[k] for k in sorted(options)}}
        self.settings_key = hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:KEY_CHARS]

    def path(self, photo_key: str) -> Path:
        return self.folder / self.settings_key / photo_key[:2] / f"{photo_key}.json"

    def get(self, photo_key: str) -> list | None:
        """The kept detections of a photo, or None when it has none kept. A damaged file raises an
        InputError naming it (the caller detects that photo again)."""
        path = self.path(photo_key)
        if not path.is_file():
            return None
        data = read_json(path)
        if not isinstance(data, dict) or not isinstance(data.get("detections"), list):
            raise InputError(path, "detections", "expected a kept photo's detections list")
        return data["detections"]

    def put(self, photo_key: str, photo: str, detections: list) -> None:
        path = self.path(photo_key)
        path.parent.mkdir(parents=True, exist_ok=True)
        write_text_atomic(path, json.dumps({"photo": photo, "detections": detections}))
