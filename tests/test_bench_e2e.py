"""The end-to-end benchmark on the ci scene, with a detector that knows the answers."""

from __future__ import annotations

import json
import sys

import pytest

from roadsign_addon.cli import main
from tests.truth_detector import save_truth_checkpoint
from training.bench import e2e

pytestmark = pytest.mark.slow


def test_findable_signs_need_a_clear_box_in_two_photos():
    photo = {"width": 100, "height": 100}
    truth = {"photos": [
        {**photo, "file": "a.jpg", "boxes": [{"sign": 0, "box": [0, 0, 20, 20], "visible_fraction": 1.0},
                                             {"sign": 1, "box": [30, 30, 50, 50], "visible_fraction": 1.0},
                                             {"sign": 2, "box": [60, 60, 80, 80], "visible_fraction": 1.0}]},
        {**photo, "file": "b.jpg", "boxes": [{"sign": 0, "box": [5, 5, 25, 25], "visible_fraction": 0.9},
                                             {"sign": 1, "box": [30, 30, 50, 50], "visible_fraction": 0.2},
                                             {"sign": 2, "box": [60, 60, 65, 80], "visible_fraction": 1.0}]}]}
    # Sign 1 is hidden in b, sign 2 a sliver there: only sign 0 is in two photos clearly.
    assert e2e.findable_signs(truth) == [0]


def test_the_benchmark_scores_a_perfect_detector_as_finding_every_sign(ci_scene, tmp_path, capsys):
    ckpt = tmp_path / "truth.pt"
    known = save_truth_checkpoint(ci_scene, ckpt)
    out = tmp_path / "e2e.json"
    assert main(["bench", "e2e", "--scene", str(ci_scene), "--checkpoint", str(ckpt), "--python", sys.executable,
                 "--out", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["signs_findable"] == 8 and r["signs_placed"] == 8
    assert r["recall"] == 1.0 and r["precision"] == 1.0
    assert r["detections"] == sum(len(boxes) for boxes in known.values())   # every box it was given
    assert r["centre_error_cm"]["p95"] < 15.0
    assert r["seconds"]["detect"] > 0 and r["seconds"]["locate"] > 0
    assert r["peak_rss_mb"]["detector_worker"] > 50   # the worker ran torch and has been waited for
    assert all(e2e.targets_met(r).values())
    table = capsys.readouterr().out
    assert "| sign recall (findable) | 100.0% | >= 95 %: met |" in table
