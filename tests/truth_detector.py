"""A test detector that knows the answers: it returns a rendered scene's ground-truth boxes.

The flat-colour detector of ``toy_detector`` finds nothing in the shaded, textured ci renders,
and a trained network is not something a unit test can wait for. This one recognises each photo
by a hash of its pixels and answers with the boxes the scene's ground truth gives for it, so
the whole path (checkpoint file, worker process, protocol, localisation, placement) runs for
real with detections a test knows exactly. It sees whole photos only: run it with a tile at
least as large as the photos (a cut tile hashes to nothing and gets no boxes).
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from roadsign_addon.detector.checkpoint import detector_builder, save_detector

BUILDER = "tests.truth_detector:truth_detector"
CLASSES = ("warning", "prohibitory", "mandatory")


def pixel_hash(rgb: np.ndarray) -> str:
    """Hash of an RGB uint8 photo ``[H, W, 3]``, as the detector computes it from its tensor."""
    return hashlib.sha1(np.ascontiguousarray(rgb, np.uint8).tobytes()).hexdigest()


class TruthDetector(nn.Module):
    """model(list[Tensor[3, H, W]] in [0, 1]) -> the boxes stored for that image, torchvision
    coordinates (ours + 0.5)."""

    def __init__(self, answers: dict, seconds_per_tile: float = 0.0, dies_on: tuple = ()):
        super().__init__()
        self.answers = answers
        self.seconds_per_tile = seconds_per_tile
        self.dies_on = set(dies_on)

    def forward(self, images):
        out = []
        for im in images:
            if self.seconds_per_tile:
                time.sleep(self.seconds_per_tile)
            rgb = (im * 255.0).round().to(torch.uint8).permute(1, 2, 0).cpu().numpy()
            if pixel_hash(rgb) in self.dies_on:
                os._exit(3)   # the whole process goes, as a crash or the OOM killer takes it
            rows = np.array(self.answers.get(pixel_hash(rgb), []), np.float64).reshape(-1, 6)
            out.append({"boxes": torch.tensor(rows[:, :4] + 0.5, dtype=torch.float32),
                        "labels": torch.tensor(rows[:, 4], dtype=torch.int64),
                        "scores": torch.tensor(rows[:, 5], dtype=torch.float32)})
        return out


@detector_builder
def truth_detector(answers: dict, seconds_per_tile: float = 0.0, dies_on: tuple = ()) -> TruthDetector:
    return TruthDetector(answers, seconds_per_tile, dies_on)


def save_truth_checkpoint(scene_dir: Path, path: Path, seconds_per_tile: float = 0.0,
                          min_visible: float = 0.5, dies_on: tuple = ()) -> dict:
    """A checkpoint answering with ``scene_dir``'s ground-truth boxes (signs at least
    ``min_visible`` unoccluded, score 0.9); returns ``{photo name: [(class, box)]}`` it knows.
    ``dies_on``: photo file names whose sight ends the detecting process at once."""
    import cv2

    truth = json.loads((Path(scene_dir) / "ground_truth.json").read_text())
    answers, known, deadly = {}, {}, []
    for photo in truth["photos"]:
        bgr = cv2.imread(str(Path(scene_dir) / photo["file"]), cv2.IMREAD_COLOR)
        rows = [[*b["box"], CLASSES.index(b["class"]) + 1, 0.9] for b in photo["boxes"]
                if b["visible_fraction"] >= min_visible]
        key = pixel_hash(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
        answers[key] = rows
        if Path(photo["file"]).name in dies_on:
            deadly.append(key)
        known[Path(photo["file"]).name] = [(CLASSES[int(r[4]) - 1], r[:4]) for r in rows]
    save_detector(path, truth_detector(answers, seconds_per_tile, tuple(deadly)), BUILDER,
                  {"answers": answers, "seconds_per_tile": seconds_per_tile, "dies_on": deadly})
    return known
