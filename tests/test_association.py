"""Cross-view association on constructed flights: no sign split, no two signs merged."""

import numpy as np

from roadsign_addon.core.association import AssociationSettings, Detection, associate
from roadsign_addon.core.camera import Camera, look_at
from roadsign_addon.core.ground import FlatGround


def oblique_flight():
    """A 5x5 grid of stations 20 m apart, each with a nadir and four 45-degree heads, 60 m up."""
    cams = {}
    K = [[2200.0, 0, 1000.0], [0, 2200.0, 750.0], [0, 0, 1]]
    for sx in (-40.0, -20.0, 0.0, 20.0, 40.0):
        for sy in (-40.0, -20.0, 0.0, 20.0, 40.0):
            C = np.array([sx, sy, 60.0])
            heads = {"n": C + [0.01, 0.01, -60.0]}
            for k, (dx, dy) in enumerate([(0, 1), (1, 0), (0, -1), (-1, 0)]):
                heads[f"o{k}"] = C + [60.0 * dx, 60.0 * dy, -60.0]
            for head, target in heads.items():
                name = f"{head}_{sx:+.0f}_{sy:+.0f}.jpg"
                cams[name] = Camera(name, 2000, 1500, K, [], look_at(C, target, up=(0, 1, 0.1)), C)
    return cams


def plate_corners(centre, normal, half=0.35):
    normal = np.asarray(normal, float) / np.linalg.norm(normal)
    u = np.cross([0, 0, 1.0], normal)
    u /= np.linalg.norm(u)
    return np.array([centre + s * half * u + t * half * np.array([0, 0, 1.0]) for s in (-1, 1) for t in (-1, 1)])


def detections_for(cams, signs, jitter_px=2.0, drop=0.0, seed=0):
    rng = np.random.default_rng(seed)
    dets, truth = [], []
    for name, cam in cams.items():
        for s_i, (centre, normal, cls) in enumerate(signs):
            centre = np.asarray(centre, float)
            if np.dot(cam.C - centre, normal) <= 0:
                continue  # the back of the plate: no detector sees a sign from behind
            corners = plate_corners(centre, normal)
            if not cam.sees(corners).all():
                continue
            if rng.random() < drop:
                continue
            uv = cam.project(corners)
            box = np.concatenate([uv.min(0), uv.max(0)]) + rng.uniform(-jitter_px, jitter_px, 4)
            if min(box[2] - box[0], box[3] - box[1]) < 6:
                continue  # a plate seen edge-on: no detector reports it
            dets.append(Detection(name, tuple(box), cls, 0.9))
            truth.append(s_i)
    return dets, np.array(truth)


def check_one_to_one(tracks, truth, n_signs):
    for t in tracks:
        labels = set(truth[t.detections].tolist())
        assert len(labels) == 1, f"a track merges signs {labels}"
    per_sign = [sum(1 for t in tracks if truth[t.detections[0]] == s) for s in range(n_signs)]
    return per_sign


def test_two_plates_on_one_pole_and_signs_facing_across_a_street():
    cams = oblique_flight()
    signs = [
        ([3.0, 4.0, 2.2], [0.0, -1.0, 0.0], "mandatory"),
        ([3.0, 4.0, 3.2], [0.0, -1.0, 0.0], "mandatory"),   # 1 m above, same pole, same class
        ([-8.0, 2.0, 2.2], [1.0, 0.0, 0.0], "warning"),
        ([2.0, 2.0, 2.2], [-1.0, 0.0, 0.0], "warning"),     # faces the one above across 10 m
        ([10.0, -12.0, 2.2], [0.6, 0.8, 0.0], "prohibitory"),
    ]
    dets, truth = detections_for(cams, signs)
    tracks, loose = associate(cams, dets, AssociationSettings(), ground=FlatGround(0.0))
    per_sign = check_one_to_one(tracks, truth, len(signs))
    assert per_sign == [1] * len(signs), per_sign
    assigned = sum(len(t.detections) for t in tracks)
    assert assigned / len(dets) >= 0.98
    for t in tracks:
        centre = np.asarray(signs[truth[t.detections[0]]][0])
        assert np.linalg.norm(t.X - centre) < 0.15


def test_recall_and_precision_with_dropped_boxes_over_many_signs():
    cams = oblique_flight()
    rng = np.random.default_rng(3)
    signs = []
    for k in range(25):
        yaw = rng.uniform(0, 2 * np.pi)
        signs.append(([rng.uniform(-25, 25), rng.uniform(-25, 25), 2.2],
                      [np.cos(yaw), np.sin(yaw), 0.0], ["warning", "prohibitory", "mandatory"][k % 3]))
    dets, truth = detections_for(cams, signs, drop=0.05, seed=4)
    tracks, loose = associate(cams, dets)
    per_sign = check_one_to_one(tracks, truth, len(signs))
    seen_twice = [s for s in range(len(signs)) if len({dets[i].photo for i in np.flatnonzero(truth == s)}) >= 2]
    assert all(per_sign[s] == 1 for s in seen_twice), per_sign
    # Every box of a sign seen at least twice joins its track; boxes of signs seen once stay loose.
    boxes_of_multi_view = np.isin(truth, seen_twice).sum()
    assert sum(len(t.detections) for t in tracks) / boxes_of_multi_view >= 0.98
    # A box left loose from a sign seen elsewhere is one seen almost edge-on (> 80 degrees off).
    for i in loose:
        if truth[i] in seen_twice:
            centre, normal, _ = signs[truth[i]]
            d = cams[dets[i].photo].C - np.asarray(centre)
            off = np.degrees(np.arccos(np.dot(d[:2] / np.linalg.norm(d[:2]), np.asarray(normal)[:2])))
            assert off > 80.0


def test_a_sign_seen_once_is_left_unassociated():
    cams = oblique_flight()
    name = next(iter(cams))
    dets = [Detection(name, (100, 100, 130, 130), "warning", 0.8)]
    tracks, loose = associate(cams, dets)
    assert tracks == [] and loose == [0]
    assert associate(cams, []) == ([], [])


def test_classes_are_never_mixed():
    cams = oblique_flight()
    signs = [([3.0, 4.0, 2.2], [0.0, -1.0, 0.0], "mandatory")]
    dets, truth = detections_for(cams, signs)
    # Relabel half the boxes: they describe the same place but a different class.
    dets = [Detection(d.photo, d.box, "warning" if i % 2 else d.sign_class, d.score) for i, d in enumerate(dets)]
    tracks, loose = associate(cams, dets)
    # One track per class, each holding every box of its class: same place, never one sign.
    by_class = {dets[t.detections[0]].sign_class: sorted(t.detections) for t in tracks}
    assert len(tracks) == 2 and loose == []
    for cls, members in by_class.items():
        assert members == [i for i, d in enumerate(dets) if d.sign_class == cls]
