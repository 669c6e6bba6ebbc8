"""The demo end to end, with a detector that knows the answers: files, pictures and the summary."""

from __future__ import annotations

import json
import sys

import cv2
import numpy as np
import pytest

from tests.truth_detector import save_truth_checkpoint

pytestmark = pytest.mark.slow


def test_the_demo_embeds_every_sign_and_renders_before_and_after(ci_scene, tmp_path):
    from training.demo import format_summary, run_demo

    ckpt = tmp_path / "truth.pt"
    save_truth_checkpoint(ci_scene, ckpt)
    summary = run_demo(tmp_path / "demo", str(ckpt), sys.executable, width=192, height=128, samples=2)
    assert summary["signs_true"] == 8 and summary["doubtful_not_placed"] == 0
    assert summary["recall"] == 1.0 and summary["precision"] == 1.0
    assert summary["centre_error_cm"]["p95"] < 15.0 and summary["orientation_error_deg"]["p95"] < 10.0
    # Sizes are always right; the artwork of a 12-30 px plate is harder: at most one of eight wrong.
    assert summary["size_accuracy"] == 1.0 and summary["template_accuracy"] >= 7 / 8
    files = summary["files"]
    doc = json.loads((tmp_path / "demo" / "inventory.geojson").read_text())
    assert len(doc["features"]) == 8
    before, after = cv2.imread(files["before"]), cv2.imread(files["after"])
    assert before.shape == after.shape == (128, 192, 3)
    near_before = cv2.imread(str(tmp_path / "demo" / "before_near.png")).astype(float)
    near_after = cv2.imread(str(tmp_path / "demo" / "after_near.png")).astype(float)
    # The close view shows a pole with plates that was not there before: a patch of the
    # picture changes strongly, the rest stays (the same camera, light and city).
    changed = np.abs(near_after - near_before).max(axis=2) > 40
    assert 0.005 < changed.mean() < 0.2
    side = cv2.imread(files["side_by_side"])
    assert side.shape[1] == 2 * 192 + 8 and side.shape[0] > 2 * 128
    assert json.loads((tmp_path / "demo" / "summary.json").read_text())["signs_matched"] == 8
    text = format_summary(summary)
    assert "recall / precision      100% / 100%" in text
