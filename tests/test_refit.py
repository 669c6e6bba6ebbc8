"""Re-fitting a nudged sign to its boxes, and reading a placed sign back as an inventory sign."""

from __future__ import annotations

import json

import numpy as np
import pytest

from roadsign_addon.core import templates as catalogue
from roadsign_addon.core.errors import InputError
from roadsign_addon.core.outline_fit import fitting_outline, plate_outline_world, predicted_boxes
from roadsign_addon.core.placed_inventory import placed_sign
from roadsign_addon.core.poses import read_poses
from roadsign_addon.core.refit import refit_sign, sign_boxes
from roadsign_addon.core.sign_transform import sign_matrices


@pytest.fixture(scope="module")
def truth(ci_scene):
    poses = read_poses(ci_scene / "cameras.xml")
    data = json.loads((ci_scene / "ground_truth.json").read_text())
    return poses, data


def exact_views(poses, sign, origin):
    """The photos that see the sign's plate whole, and the boxes its outline projects to there."""
    centre = np.array(sign["center"]) - origin
    normal = np.array(sign["normal"])
    outline = plate_outline_world(fitting_outline(sign["class"]), centre, normal, sign["size_m"])
    names, boxes = [], []
    for cam in poses.cameras:
        box = predicted_boxes([cam], outline)[0]
        if np.isfinite(box).all() and box[0] > 0 and box[1] > 0 and box[2] < cam.width - 1 \
                and box[3] < cam.height - 1 and (cam.C - centre) @ normal > 0:
            names.append(cam.name.split("/")[-1])  # detections name photos by their file name
            boxes.append(box)
    return centre, normal, names, np.array(boxes)


@pytest.mark.parametrize("k", [2, 7])
def test_refit_from_a_nudge_recovers_the_plate_from_exact_boxes(truth, k):
    poses, data = truth
    sign = data["signs"][k]
    centre, normal, names, boxes = exact_views(poses, sign, poses.georef.origin)
    assert len(names) >= 3
    yaw = np.degrees(np.arctan2(normal[1], normal[0]))
    cameras = {c.name: c for c in poses.cameras}
    fit = refit_sign(sign["class"], cameras, names, boxes, centre + 0.35 * normal + [0.1, -0.1, 0.2], yaw + 6.0)
    np.testing.assert_allclose(fit.center, centre, atol=0.01)  # from 0.4 m off; the prior pulls a little
    # Small boxes say little about the yaw, so the reviewer's yaw (the prior) still counts;
    # the boxes take it most of the way back.
    assert abs(fit.yaw_deg - yaw) < 0.4 * 6.0
    assert fit.size_estimate_m == pytest.approx(sign["size_m"], abs=2e-3) and fit.size_m == sign["size_m"]
    assert fit.rms_px < 0.25 and fit.views == tuple(names)


def test_two_views_keep_the_nudged_yaw(truth):
    poses, data = truth
    sign = data["signs"][7]
    centre, normal, names, boxes = exact_views(poses, sign, poses.georef.origin)
    yaw = np.degrees(np.arctan2(normal[1], normal[0]))
    fit = refit_sign(sign["class"], {c.name: c for c in poses.cameras}, names[:2], boxes[:2],
                     centre + 0.2 * normal, yaw + 3.0)
    assert fit.yaw_deg == pytest.approx(yaw + 3.0, abs=1e-9)
    assert np.linalg.norm(fit.center - centre) < 0.1


def test_refit_refuses_photos_without_cameras_and_single_views(truth):
    poses, data = truth
    cameras = {c.name: c for c in poses.cameras}
    with pytest.raises(InputError, match="no camera for the photo nowhere.jpg"):
        refit_sign("warning", cameras, ["004_north.jpg", "nowhere.jpg"], np.ones((2, 4)), [0, 0, 2], 0.0,
                   pose_file="cameras.xml")
    with pytest.raises(InputError, match="at least 2 photos, it has 1"):
        refit_sign("warning", cameras, ["004_north.jpg"], [[1, 2, 3, 4]], [0, 0, 2], 0.0)
    with pytest.raises(InputError, match="not one of"):
        refit_sign("stop", cameras, [], np.zeros((0, 4)), [0, 0, 2], 0.0)


def test_sign_boxes_pair_photos_with_boxes_and_drop_unusable_ones():
    photos, boxes = sign_boxes(["a.jpg", "b.jpg", "c.jpg"], [1, 2, 3, 4, *[np.nan] * 4, 5, 6, 5, 8], "sign")
    assert photos == ["a.jpg"] and boxes.tolist() == [[1, 2, 3, 4]]  # NaN and zero-width dropped
    with pytest.raises(InputError, match="2 photos but 6 box numbers"):
        sign_boxes(["a.jpg", "b.jpg"], range(6), 'object "S1"')


def props(**changes):
    p = {"roadsign_id": "S1", "class": "warning", "template": "warning-090-slippery_road",
         "roadsign_placed_template": "warning-090-slippery_road", "texture": "warning-slippery_road",
         "size_m": 0.9, "score": 0.8, "views": ["a.jpg", "b.jpg"], "residual_m": 0.01, "quality": ["few_points"],
         "source": ["a.jpg", "b.jpg"], "source_boxes": [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0],
         "pole_length_m": 2.4}
    p.update(changes)
    return p


def test_placed_sign_reads_the_matrix_and_the_review_state():
    M = sign_matrices([1.0, 2.0, 3.0], [0.0, 1.0, 0.0])[0]
    sign = placed_sign(props(roadsign_edited=True, roadsign_reviewed=True, template="warning-070-pedestrians"), M)
    np.testing.assert_allclose(sign.center, [1, 2, 3])
    np.testing.assert_allclose(sign.normal, [0, 1, 0], atol=1e-12)
    assert sign.yaw_deg == pytest.approx(90.0)
    np.testing.assert_allclose(sign.pole_base, [1, 2, 0.6])
    assert sign.quality == ["few_points", "reviewed", "hand_edited", "swapped"]
    assert sign.source == [{"photo": "a.jpg", "box": [1, 2, 3, 4]}, {"photo": "b.jpg", "box": [5, 6, 7, 8]}]
    assert (sign.id, sign.template, catalogue.template(sign.template).sign_class) == \
        ("S1", "warning-070-pedestrians", "warning")


def test_placed_sign_names_a_missing_or_malformed_property():
    M = np.eye(4)
    p = props()
    del p["size_m"]
    with pytest.raises(InputError, match='object "S1" property "size_m": missing'):
        placed_sign(p, M, 'object "S1"', "city.blend")
    with pytest.raises(InputError, match='property "score": expected a finite number'):
        placed_sign(props(score=float("nan")), M)
    with pytest.raises(InputError, match='property "source_boxes": expected 4 numbers'):
        placed_sign(props(source_boxes=[1.0, 2.0]), M)
