"""``roadsign bench scale``: detection of one production by a single process and on a local Ray
cluster of 1 and of 2 workers, in one run.

The production is a synthetic scene's photos, ``--large`` of them enlarged to the paper's
7952 x 5304 (42 MP, 54 tiles of 1024 px each) so that the run holds photos of the size a city
has: what a photo costs is its tiles, and an enlarged render has as many as a real photo (its
content only decides where the boxes are). Each setting detects the same photos with the same
weights and threads per worker, and must give the same detections as the single process.

Per setting: photos per second over the detection (the actors' start, torch and the weights,
is timed apart), the ratio to the single process, peak memory per worker (the process's
high-water mark: the single process's own, each actor's as it reports it), and the Ray overhead
per photo: the time workers were not detecting, ``(wall x workers - their detecting time) /
photos``, hand-out and answers included. The seconds per tile of the single process are what
the README's extrapolation to a city rests on.
"""

from __future__ import annotations

import argparse
import hashlib
import time
from pathlib import Path

from .detector_speed import BIG_PHOTO, _peak_rss_mb, _reset_peak_rss

PRODUCTION_FORMAT = 1


def production(scene_dir: Path, photos: int, large: int) -> list[Path]:
    """``photos`` photos of ``scene_dir`` (its first ``large`` enlarged to the paper's size),
    written once into the cache."""
    import cv2

    from roadsign_addon.core.files import cache_dir

    sources = sorted((scene_dir / "photos").glob("*.jpg"))[:photos]
    if len(sources) < photos:
        raise SystemExit(f"{scene_dir} has {len(sources)} photos, fewer than --photos {photos}")
    key = hashlib.sha256(f"{PRODUCTION_FORMAT} {scene_dir} {photos} {large}".encode()).hexdigest()[:12]
    folder = cache_dir("bench-scale", key)
    out = [folder / s.name for s in sources]
    if all(p.is_file() for p in out):
        return out
    folder.mkdir(parents=True, exist_ok=True)
    for k, (src, dst) in enumerate(zip(sources, out)):
        image = cv2.imread(str(src), cv2.IMREAD_COLOR)
        if k < large:
            image = cv2.resize(image, BIG_PHOTO, interpolation=cv2.INTER_CUBIC)
        part = dst.with_suffix(".part.jpg")
        cv2.imwrite(str(part), image, [cv2.IMWRITE_JPEG_QUALITY, 92])
        part.replace(dst)
    return out


def tiles_of(paths, settings) -> int:
    """How many tiles the detector runs over ``paths`` (sizes from the files' headers)."""
    from PIL import Image

    from roadsign_addon.detector.inference import tile_grid

    total = 0
    for p in paths:
        with Image.open(p) as image:
            total += len(tile_grid(*image.size, settings.tile, settings.overlap))
    return total


def single_process(paths, checkpoint, settings, threads: int) -> dict:
    """The path without Ray: one process detecting the photos in turn."""
    import torch

    from roadsign_addon.detector.checkpoint import load_detector
    from roadsign_addon.detector.worker import detect_here

    torch.set_num_threads(threads)
    started = time.perf_counter()
    detector = load_detector(checkpoint, "cpu")
    loaded = time.perf_counter()
    answers = {}

    def take(event):
        if event["type"] != "progress":
            answers[event["path"]] = event.get("detections", event.get("code"))

    _reset_peak_rss()   # the mark then counts the detection, not what ran before it
    detect_here([str(p) for p in paths], settings, detector, take, lambda: False)
    peak = _peak_rss_mb()
    wall = time.perf_counter() - loaded
    return {"setting": "single process", "workers": 1, "start_s": round(loaded - started, 2),
            "detect_s": round(wall, 2), "photos_per_s": len(paths) / wall,
            "peak_memory_mb": [round(peak, 1)], "overhead_s_per_photo": 0.0, "answers": answers}


def on_ray(paths, checkpoint, settings, threads: int, workers: int) -> dict:
    """A local Ray cluster of ``workers`` actors of ``threads`` threads each."""
    import ray

    from roadsign_addon.detector.fan_out import ClusterDetector
    from roadsign_addon.ray_cluster import connect

    ray.shutdown()
    ray.init(num_cpus=workers * threads, include_dashboard=False, log_to_driver=False, configure_logging=False)
    try:
        started = time.perf_counter()
        fanned = ClusterDetector(connect("auto"), checkpoint, "cpu", threads=threads)
        fanned.start()
        ready = time.perf_counter()
        answers, busy, peaks = {}, 0.0, {}
        for event in fanned.detect([str(p) for p in paths], settings):
            if event["type"] == "progress":
                continue
            answers[event["path"]] = event.get("detections", event.get("code"))
            busy += event.get("seconds", 0.0)
            actor = event.get("actor", {}).get("pid")
            peaks[actor] = max(peaks.get(actor, 0.0), event.get("peak_rss_mb", 0.0))
        wall = time.perf_counter() - ready
        fanned.close()
    finally:
        ray.shutdown()
    return {"setting": f"Ray, {workers} worker{'s' if workers > 1 else ''}", "workers": workers,
            "start_s": round(ready - started, 2), "detect_s": round(wall, 2), "photos_per_s": len(paths) / wall,
            "peak_memory_mb": sorted(round(v, 1) for v in peaks.values()),
            "overhead_s_per_photo": max(0.0, (wall * workers - busy) / len(paths)), "answers": answers}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scene", default="ci", help="the synthetic scene whose photos make the production (default ci)")
    parser.add_argument("--photos", type=int, default=12, help="photos in the production (default 12)")
    parser.add_argument("--large", type=int, default=2,
                        help=f"of which enlarged to {BIG_PHOTO[0]}x{BIG_PHOTO[1]} (default 2)")
    parser.add_argument("--checkpoint", default=None, metavar="CKPT", help="detector weights (default: the shipped ones)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads per worker (default 1)")
    parser.add_argument("--tile", type=int, default=1024, help="detector tile (default 1024)")
    parser.add_argument("--out", default="bench-scale.json", metavar="JSON")


def run(args: argparse.Namespace) -> int:
    from roadsign_addon.detector.checkpoint import given_or_default_checkpoint
    from roadsign_addon.detector.inference import TileSettings
    from training.synth_city.scene import synth_scene

    from .report import report

    checkpoint = given_or_default_checkpoint(args.checkpoint)
    settings = TileSettings(tile=args.tile).checked()
    paths = production(Path(synth_scene(args.scene, 0)), args.photos, args.large)
    tiles = tiles_of(paths, settings)
    runs = [single_process(paths, checkpoint, settings, args.threads)]
    for workers in (1, 2):
        runs.append(on_ray(paths, checkpoint, settings, args.threads, workers))
    base = runs[0]
    rows = []
    for r in runs:
        r["same_detections"] = r["answers"] == base["answers"]
        r["ratio"] = r["photos_per_s"] / base["photos_per_s"]
        rows.append(f"{r['setting']:<22} {r['workers']:>7} {r['start_s']:>8.1f} {r['detect_s']:>9.1f} "
                    f"{r['photos_per_s']:>9.3f} {r['ratio']:>6.2f} "
                    f"{'/'.join(f'{m:.0f}' for m in r['peak_memory_mb']):>14} {r['overhead_s_per_photo']:>11.2f} "
                    f"{'yes' if r['same_detections'] else 'NO':>5}")
    for r in runs:
        del r["answers"]
    per_tile = base["detect_s"] / tiles
    result = {"photos": len(paths), "large_photos": args.large, "tiles": tiles, "threads_per_worker": args.threads,
              "checkpoint": str(checkpoint), "tile": settings.tile, "seconds_per_tile_single": per_tile,
              "runs": runs}
    header = (f"{len(paths)} photos ({args.large} of {BIG_PHOTO[0]}x{BIG_PHOTO[1]}), {tiles} tiles of "
              f"{settings.tile} px, {args.threads} thread(s) per worker; {per_tile:.2f} s per tile in one process\n"
              f"{'setting':<22} {'workers':>7} {'start s':>8} {'detect s':>9} {'photo/s':>9} {'ratio':>6} "
              f"{'peak MB/worker':>13} {'overhead s':>12} {'same':>5}")
    return report(result, "\n".join([header, *rows]), args.out)
