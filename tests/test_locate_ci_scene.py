"""Localisation end to end on the rendered ci scene, against its ground truth."""

import json

import pytest

from roadsign_addon.core.ground import read_mesh_ground
from roadsign_addon.core.localize import LocateSettings, locate_signs
from roadsign_addon.core.poses import read_poses
from training.bench.localization import score, stand_in_detections


@pytest.fixture(scope="module")
def located(ci_scene):
    truth = json.loads((ci_scene / "ground_truth.json").read_text())
    poses = read_poses(ci_scene / "cameras.xml", photos_dir=ci_scene / "photos")
    ground = read_mesh_ground(ci_scene / "mesh", poses.georef)
    dets, ids = stand_in_detections(truth, poses, jitter_px=2.0, drop=0.05, seed=0)
    inv = locate_signs(poses, ci_scene / "photos", dets, LocateSettings(ground=ground))
    return truth, poses, dets, ids, inv


def test_every_locatable_sign_is_found_once(located):
    truth, poses, dets, ids, inv = located
    s = score(inv, truth, dets, ids, poses.georef)
    assert s["signs_matched"] == s["signs_locatable"] == s["signs_located"]
    assert s["association_precision"] == 1.0
    assert s["association_recall"] >= 0.95


def test_errors_stay_within_bounds_at_four_centimetre_pixels(located):
    # The ci photos are 512 px wide at ~4 cm per pixel, twice the bench scene's: bounds are looser.
    truth, poses, dets, ids, inv = located
    s = score(inv, truth, dets, ids, poses.georef)
    assert s["centre_error_cm"]["median"] < 12.0
    assert s["centre_error_cm"]["p95"] < 25.0
    assert s["orientation_error_deg"]["median"] < 6.0
    assert s["size_accuracy"] >= 0.85


def test_poles_stand_on_the_mesh_ground(located):
    truth, poses, dets, ids, inv = located
    for sign in inv.signs:
        assert "assumed_mount_height" not in sign.quality
        assert abs(sign.pole_base[2] - 0.0) < 0.2  # the synthetic streets are at height 0
        assert 1.5 < sign.center[2] - sign.pole_base[2] < 3.6


def test_the_localisation_benchmark_reports_both_variants_and_the_whole_photo_alternative(ci_scene):
    import math

    from training.bench.localization import format_table, run_benchmark

    r = run_benchmark(ci_scene, repeats=2)
    assert r["setup"]["repeats"] == 2
    for name in ("ours", "paper"):
        assert r[name]["signs_located"] > 0 and r[name]["ms_per_sign"] > 0
    # the paper's tilted plane cannot stand as upright as ours
    assert r["ours"]["orientation_error_deg"]["median"] < r["paper"]["orientation_error_deg"]["median"]
    truth = json.loads((ci_scene / "ground_truth.json").read_text())
    dets, _ = stand_in_detections(truth, read_poses(ci_scene / "cameras.xml"), 2.0, 0.05, 0)
    w = r["whole_photo_matching"]
    assert w["describe_s_per_photo"] > 0 and w["match_s_per_pair"] > 0
    assert w["photos"] == len({d.photo for d in dets})      # every photo with a box is described
    assert math.isclose(r["speedup_vs_whole_photo"], w["s_per_sign"] * 1000 / r["ours"]["ms_per_sign"])
    e = r["epipolar_filter"]
    assert e["ratio+epipolar"]["matches"] <= e["ratio"]["matches"]
    table = format_table(r)
    assert f"boxes are {r['speedup_vs_whole_photo']:.0f}x faster" in table and "median of 2 runs" in table
