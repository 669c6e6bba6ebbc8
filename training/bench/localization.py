"""``roadsign bench localization``: localisation accuracy and speed on a synthetic scene's truth.

The detector is stood in for by the ground-truth boxes, jittered by up to +-2 px and with 5 %
of them dropped, so this measures localisation alone. Ours and the paper's plain variant run
side by side on the same boxes, and SIFT on whole photos is timed against SIFT in the boxes.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from roadsign_addon.core.association import Detection
from roadsign_addon.core.localize import LocateSettings, load_photo, locate_signs
from roadsign_addon.core.matching import epipolar_mask, extract_features, ratio_matches
from roadsign_addon.core.poses import photo_path, read_poses

from .scoring import MATCH_RADIUS_M, clearly_visible, sign_errors



def stand_in_detections(truth: dict, poses, jitter_px: float, drop: float, seed: int):
    """GT boxes jittered and thinned like a detector's output; returns (detections, gt sign ids)."""
    rng = np.random.default_rng(seed)
    dets, ids = [], []
    for photo in truth["photos"]:
        cam = poses.camera(photo["file"])
        for b in photo["boxes"]:
            if not clearly_visible(b):
                continue
            if rng.random() < drop:
                continue
            box = np.array(b["box"]) + rng.uniform(-jitter_px, jitter_px, 4)
            box = np.clip(box, -0.5, [cam.width - 0.5, cam.height - 0.5] * 2)
            dets.append(Detection(cam.name, tuple(float(v) for v in box), b["class"], 1.0))
            ids.append(b["sign"])
    return dets, np.array(ids)


def score(inventory, truth: dict, dets, gt_ids, georef) -> dict:
    """Errors of located signs against the truth, and association precision / recall."""
    box_id = {(d.photo, d.box): int(i) for d, i in zip(dets, gt_ids)}
    correct_assoc = assigned = 0
    owner: dict[int, int] = {}
    for k, s in enumerate(inventory.signs):
        members = [box_id[(src["photo"], tuple(src["box"]))] for src in s.source]
        majority = max(set(members), key=members.count)
        # A track counts once per GT sign; a second track of the same sign is a split.
        if majority not in owner:
            owner[majority] = k
            correct_assoc += members.count(majority)
        assigned += len(members)
    multi = [i for i in set(gt_ids.tolist()) if len({d.photo for d, g in zip(dets, gt_ids) if g == i}) >= 2]
    boxes_of_multi = int(np.isin(gt_ids, multi).sum())
    errors = sign_errors(inventory.signs, truth, georef, MATCH_RADIUS_M, findable=multi)
    return {
        "signs_located": len(inventory.signs),
        "signs_matched": errors["signs_matched"],
        "signs_locatable": len(multi),
        "centre_error_cm": errors["centre_error_cm"],
        "orientation_error_deg": errors["orientation_error_deg"],
        "size_accuracy": errors["size_accuracy"],
        "texture_accuracy": errors["texture_accuracy"],
        "association_precision": correct_assoc / assigned if assigned else None,
        "association_recall": correct_assoc / boxes_of_multi if boxes_of_multi else None,
        "low_support": sum("low_support" in s.quality for s in inventory.signs),
    }


def _timed_locate(poses, photos, dets, settings, ground):
    from dataclasses import replace

    start = time.perf_counter()
    inv = locate_signs(poses, photos, dets, replace(settings, ground=ground))
    return inv, time.perf_counter() - start


def epipolar_gain(poses, photos, dets, gt_ids, truth, georef, max_pairs: int = 60, seed: int = 0) -> dict:
    """Match precision with the ratio test alone and with the epipolar filter, on true geometry.

    A match is correct when both keypoints' rays meet the true plate plane within 3 cm of each
    other and inside the plate: the truth decides, not the filter being measured.
    """
    rng = np.random.default_rng(seed)
    gt = truth["signs"]
    by_sign: dict[int, list[int]] = {}
    for i, g in enumerate(gt_ids):
        by_sign.setdefault(int(g), []).append(i)
    pairs = [(a, b) for idx in by_sign.values() for n, a in enumerate(idx) for b in idx[n + 1:]]
    rng.shuffle(pairs)
    pairs = pairs[:max_pairs]
    cache: dict[str, np.ndarray] = {}
    counts = {"ratio": [0, 0], "ratio+epipolar": [0, 0]}
    for a, b in pairs:
        da, db = dets[a], dets[b]
        for d in (da, db):
            if d.photo not in cache:
                cache[d.photo] = load_photo(photo_path(photos, d.photo)).mean(axis=2).astype(np.uint8)
        ca, cb = poses.camera(da.photo), poses.camera(db.photo)
        fa, fb = extract_features(cache[da.photo], da.box), extract_features(cache[db.photo], db.box)
        m = ratio_matches(fa, fb)
        if len(m) == 0:
            continue
        s = gt[int(gt_ids[a])]
        centre = georef.to_local(np.array(s["center"]))
        normal = np.array(s["normal"])
        ok = _on_plate(ca, fa.uv[m[:, 0]], cb, fb.uv[m[:, 1]], centre, normal, max(s["width_m"], s["height_m"]))
        epi = epipolar_mask(ca, cb, fa.uv[m[:, 0]], fb.uv[m[:, 1]])
        counts["ratio"][0] += int(ok.sum())
        counts["ratio"][1] += len(m)
        counts["ratio+epipolar"][0] += int((ok & epi).sum())
        counts["ratio+epipolar"][1] += int(epi.sum())
    return {k: {"correct": c, "matches": n, "precision": c / n if n else None} for k, (c, n) in counts.items()}


def _on_plate(ca, uva, cb, uvb, centre, normal, extent):
    def hit(cam, uv):
        o, d = cam.ray(uv)
        t = ((centre - o) @ normal) / (d @ normal)
        return o + t[:, None] * d

    pa, pb = hit(ca, uva), hit(cb, uvb)
    return (np.linalg.norm(pa - pb, axis=1) < 0.03) & (np.linalg.norm(pa - centre, axis=1) < 0.6 * extent)


def whole_photo_time(poses, photos, dets, gt_ids, max_pairs: int = 4, repeats: int = 1) -> dict:
    """Seconds per sign when SIFT runs on whole photos and whole photos are matched (amortised).

    Every photo that shows a sign is described once; every pair of photos sharing a sign is
    matched. A few pairs are timed and the rest extrapolated (each costs about the same); the
    timing is taken ``repeats`` times and the medians kept, as for the localisation it is set against.
    """
    import cv2

    photos_used = sorted({d.photo for d in dets})
    sample = photos_used[: max(2, min(len(photos_used), max_pairs + 1))]
    sift = cv2.SIFT_create()
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    describe_runs, match_runs = [], []
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        desc = {}
        for name in sample:
            gray = cv2.imread(str(photo_path(photos, name)), cv2.IMREAD_GRAYSCALE)
            desc[name] = sift.detectAndCompute(gray, None)[1]
        describe_runs.append((time.perf_counter() - t0) / len(sample))
        t0 = time.perf_counter()
        timed = 0
        for a, b in zip(sample, sample[1:]):
            matcher.knnMatch(desc[a], desc[b], k=2)
            timed += 1
        match_runs.append((time.perf_counter() - t0) / max(timed, 1))
    describe_s, match_s = float(np.median(describe_runs)), float(np.median(match_runs))
    pairs = set()
    by_sign: dict[int, set] = {}
    for d, g in zip(dets, gt_ids):
        by_sign.setdefault(int(g), set()).add(d.photo)
    for names in by_sign.values():
        names = sorted(names)
        pairs.update((a, b) for i, a in enumerate(names) for b in names[i + 1:])
    total = describe_s * len(photos_used) + match_s * len(pairs)
    n_signs = len([s for s in by_sign.values() if len(s) >= 2]) or 1
    return {"describe_s_per_photo": describe_s, "match_s_per_pair": match_s, "photos": len(photos_used),
            "pairs": len(pairs), "s_per_sign": total / n_signs}


def by_cells(poses, photos, dets, settings, ground, side_m: float, whole, locate_cells=None) -> dict:
    """Localisation by ground cells of ``side_m`` against the ``whole`` inventory located at once:
    how many signs come out the same (centre, normal, template, boxes), and the time.
    ``locate_cells``: how the cells are located (``locate_by_cells``; a cluster's tasks)."""
    from dataclasses import replace

    from roadsign_addon.core.ground_cells import ground_cells, locate_by_cells, ray_stretches

    settings = replace(settings, ground=ground)
    cameras = {c.name: c for c in poses.cameras}
    cells = ground_cells(ray_stretches(cameras, [d for d in dets if d.photo in cameras], ground,
                                       settings.association), side_m)
    start = time.perf_counter()
    inv = locate_by_cells(poses, photos, dets, settings, side_m, locate_cells=locate_cells)
    seconds = time.perf_counter() - start

    def key(sign):
        return (sign.template, tuple(np.round(sign.center, 9)), tuple(np.round(sign.normal, 9)),
                tuple(sorted(json.dumps(x, sort_keys=True) for x in sign.source)))

    same = len({key(s) for s in inv.signs} & {key(s) for s in whole.signs})
    return {"side_m": side_m, "cells": len(cells), "detections_per_cell_max": max(len(c.detections) for c in cells),
            "signs": len(inv.signs), "signs_whole": len(whole.signs), "signs_same": same,
            "unlocated_same": sorted((u.photo, tuple(u.box)) for u in inv.unlocated)
            == sorted((u.photo, tuple(u.box)) for u in whole.unlocated), "seconds": seconds}


def run_benchmark(scene: Path, jitter_px: float = 2.0, drop: float = 0.05, seed: int = 0,
                  repeats: int = 3, cells_m: float | None = None, locate_cells=None) -> dict:
    from roadsign_addon.core.ground import read_mesh_ground

    scene = Path(scene)
    truth = json.loads((scene / "ground_truth.json").read_text())
    poses = read_poses(scene / "cameras.xml", photos_dir=scene / "photos")
    photos = scene / "photos"
    ground = read_mesh_ground(scene / "mesh", poses.georef) if (scene / "mesh" / "metadata.xml").exists() else None
    dets, gt_ids = stand_in_detections(truth, poses, jitter_px, drop, seed)
    variants = {"ours": LocateSettings(), "paper": LocateSettings.paper()}
    results = {}
    for name, settings in variants.items():
        times = []
        for _ in range(repeats):
            inv, seconds = _timed_locate(poses, photos, dets, settings, ground)
            times.append(seconds)
        scored = score(inv, truth, dets, gt_ids, poses.georef)
        scored["seconds_total_median"] = float(np.median(times))
        scored["ms_per_sign"] = 1000 * float(np.median(times)) / max(len(inv.signs), 1)
        results[name] = scored
        if name == "ours" and cells_m:
            results["cells"] = by_cells(poses, photos, dets, settings, ground, cells_m, inv, locate_cells)
            results["cells"]["seconds_whole"] = scored["seconds_total_median"]
    whole = whole_photo_time(poses, photos, dets, gt_ids, repeats=repeats)
    results["whole_photo_matching"] = whole
    results["speedup_vs_whole_photo"] = whole["s_per_sign"] * 1000 / results["ours"]["ms_per_sign"]
    results["epipolar_filter"] = epipolar_gain(poses, photos, dets, gt_ids, truth, poses.georef)
    results["setup"] = {"scene": str(scene), "preset": truth.get("preset"), "seed": truth.get("seed"),
                        "photos": len(truth["photos"]), "signs": len(truth["signs"]),
                        "detections": len(dets), "jitter_px": jitter_px, "drop": drop, "repeats": repeats}
    return results


def format_table(r: dict) -> str:
    def f(v, fmt="{:.1f}"):
        return "-" if v is None else fmt.format(v)

    rows = [("signs located / locatable", lambda x: f"{x['signs_matched']}/{x['signs_locatable']}"),
            ("centre error median (cm)", lambda x: f(x["centre_error_cm"]["median"])),
            ("centre error p95 (cm)", lambda x: f(x["centre_error_cm"]["p95"])),
            ("orientation error median (deg)", lambda x: f(x["orientation_error_deg"]["median"])),
            ("orientation error p95 (deg)", lambda x: f(x["orientation_error_deg"]["p95"])),
            ("template size correct", lambda x: f(x["size_accuracy"], "{:.1%}")),
            ("texture variant correct", lambda x: f(x["texture_accuracy"], "{:.1%}")),
            ("association precision", lambda x: f(x["association_precision"], "{:.1%}")),
            ("association recall", lambda x: f(x["association_recall"], "{:.1%}")),
            ("low_support signs", lambda x: str(x["low_support"])),
            ("time per sign (ms, median run)", lambda x: f(x["ms_per_sign"], "{:.0f}"))]
    lines = ["| metric | ours | paper's plain variant |", "|---|---|---|"]
    for label, get in rows:
        lines.append(f"| {label} | {get(r['ours'])} | {get(r['paper'])} |")
    w = r["whole_photo_matching"]
    e = r["epipolar_filter"]
    lines += ["",
              f"SIFT on whole photos: {w['s_per_sign'] * 1000:.0f} ms per sign ({w['photos']} photos described, "
              f"{w['pairs']} pairs matched); boxes are {r['speedup_vs_whole_photo']:.0f}x faster.",
              f"Match precision in the boxes: ratio test alone {f(e['ratio']['precision'], '{:.1%}')} "
              f"of {e['ratio']['matches']}, with the epipolar filter {f(e['ratio+epipolar']['precision'], '{:.1%}')} "
              f"of {e['ratio+epipolar']['matches']}."]
    c = r.get("cells")
    if c:
        lines.append(f"By ground cells of {c['side_m']:g} m ({c['cells']} cells, up to {c['detections_per_cell_max']} "
                     f"boxes each): {c['signs_same']} of {c['signs_whole']} signs the same as located at once "
                     f"({c['signs']} located), unlocated boxes {'the same' if c['unlocated_same'] else 'different'}; "
                     f"{c['seconds']:.1f} s against {c['seconds_whole']:.1f} s at once.")
    s = r["setup"]
    lines.append(f"Scene {s['preset']} seed {s['seed']}: {s['photos']} photos, {s['signs']} signs, "
                 f"{s['detections']} boxes (GT +-{s['jitter_px']:g} px, {s['drop']:.0%} dropped), "
                 f"median of {s['repeats']} runs.")
    return "\n".join(lines)


def add_arguments(parser) -> None:
    """The options of ``roadsign bench localization``."""
    parser.add_argument("--scene", required=True, metavar="DIR", help="a scene made by synth-scene")
    parser.add_argument("--jitter", type=float, default=2.0, help="box jitter of the stand-in detector (px)")
    parser.add_argument("--drop", type=float, default=0.05, help="fraction of boxes the stand-in detector drops")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeats", type=int, default=3, help="timed runs (the median is reported)")
    parser.add_argument("--cells", type=float, metavar="SIDE_M",
                        help="also locate by ground cells of this side and compare with locating at once")
    from roadsign_addon import ray_cluster

    ray_cluster.add_arguments(parser, "with --cells, locate the cells as tasks;")
    parser.add_argument("--out", default="bench-localization.json", metavar="JSON")


def run(args) -> int:
    from roadsign_addon.core.files import write_text_atomic

    locate_cells = None
    if args.ray:
        from roadsign_addon.cell_tasks import locate_cells_on_ray
        from roadsign_addon.ray_cluster import connect

        connect(args.ray)
        locate_cells = locate_cells_on_ray
    result = run_benchmark(args.scene, args.jitter, args.drop, args.seed, args.repeats, args.cells, locate_cells)
    print(format_table(result))
    write_text_atomic(args.out, json.dumps(result, indent=1))
    print(f"-> {args.out}")
    return 0
