"""``roadsign bench detector``: tiles per second of each detector variant against torchvision's stock Faster R-CNN.

Every variant of :func:`roadsign_addon.detector.model.build_detector` and the baseline (torchvision's
``FasterRCNN`` as shipped, on the same GroupNorm ResNet-FPN, ``min_size = max_size = tile``)
is timed in one run on the same tiles, warm-up first, then the timed repeats taken round-robin
over the models so a slow spell of the machine hits them all alike. The paper's full model
(``bl_ga``) should cost at most :data:`FULL_MODEL_BUDGET` times the baseline.

By default the weights are random and the tiles noise. That is fair to every model but the
guided-anchoring ones, whose cost depends on how many feature-map cells their location branch
lets through: an untrained branch lets through an arbitrary share. ``--weights VARIANT=CKPT``
times a variant with trained weights instead, and ``--tiles-from PHOTOS`` times real tiles cut
from a folder of photos on the detector's own grid. The stock model keeps random weights: its
work does not depend on them (a fixed number of proposals per tile goes to its second stage).

``--memory`` also runs a whole 7952x5304 photo and a 1024x1024 one through
:func:`roadsign_addon.detector.inference.detect_photos`, each in a fresh process (the peak RSS is a high-water
mark per process), to show that what grows with the photo is the decoded photo itself and not
the network's working memory: tiles, not the photo, go through the network.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from roadsign_addon.core.errors import InputError

VARIANT_ORDER = ("faster", "ga", "bl", "bl_ga")
BASELINE = "stock"
FULL_MODEL = "bl_ga"
FULL_MODEL_BUDGET = 1.3        # the full model may take at most this many times the stock model's time
NUM_CLASSES = 4                # three sign classes + background
BIG_PHOTO = (7952, 5304)       # the paper's camera (width, height)
SMALL_PHOTO = (1024, 1024)
# Boxes per tile in the training-step timing: a handful of sign-sized boxes, as in real tiles.
TRAIN_BOXES_PER_TILE = 4


def stock_detector(depth: int, tile: int):
    """torchvision's Faster R-CNN as shipped (its anchors, samplers and losses) on our ResNet-FPN."""
    from torchvision.models.detection import FasterRCNN

    from roadsign_addon.detector.backbone import resnet_fpn_backbone

    return FasterRCNN(resnet_fpn_backbone(depth, norm="gn"), num_classes=NUM_CLASSES,
                      min_size=tile, max_size=tile)


def build_models(depth: int, tile: int, seed: int) -> dict:
    """``{name: model}``: the baseline then every variant, each built from the same seed."""
    import torch

    from roadsign_addon.detector.model import build_detector

    models = {}
    for name in (BASELINE,) + VARIANT_ORDER:
        torch.manual_seed(seed)
        models[name] = (stock_detector(depth, tile) if name == BASELINE
                        else build_detector(name, depth, tile=tile, num_classes=NUM_CLASSES))
    return models


def random_tiles(batch: int, tile: int, seed: int, device) -> list:
    """``batch`` tiles ``Tensor[3, tile, tile]`` in [0, 1], the same for every model."""
    import torch

    g = torch.Generator().manual_seed(seed)
    return [torch.rand(3, tile, tile, generator=g).to(device) for _ in range(batch)]


def photo_tiles(folder, count: int, tile: int, device) -> list:
    """``count`` tiles ``Tensor[3, tile, tile]`` in [0, 1] cut from the photos in ``folder`` on the
    detector's grid (no overlap), taken evenly over all the grid's tiles in photo-name order:
    what detection feeds the network, empty sky and roofs as often as signs."""
    import torch

    from roadsign_addon.core.localize import load_photo

    from roadsign_addon.detector.inference import photo_files, tile_grid

    cells = []
    for path in photo_files(folder):
        height, width = load_photo(path).shape[:2]
        if width >= tile and height >= tile:
            cells += [(path, x0, y0) for x0, y0, _, _ in tile_grid(width, height, tile, 0)]
    if not cells:
        raise InputError(folder, None, f"no photo of at least {tile}x{tile} px to cut tiles from")
    picked = sorted({int(i) for i in np.linspace(0, len(cells) - 1, min(count, len(cells))).round()})
    tiles, cached = [], {}
    for i in picked:
        path, x0, y0 = cells[i]
        if path not in cached:
            cached = {path: load_photo(path)}
        crop = np.ascontiguousarray(cached[path][y0:y0 + tile, x0:x0 + tile])
        tiles.append(torch.from_numpy(crop).permute(2, 0, 1).float().div_(255.0).to(device))
    return tiles


def trained_variants(weights: dict, depth: int, device) -> dict:
    """``{variant: model}`` from ``{variant: checkpoint path}``; each checkpoint must hold that
    variant at ``depth`` (the table compares like with like)."""
    from roadsign_addon.detector.checkpoint import load_detector

    models = {}
    for variant, path in weights.items():
        if variant not in VARIANT_ORDER:
            raise InputError(None, "--weights", f"unknown variant {variant!r}; known: {', '.join(VARIANT_ORDER)}")
        det = load_detector(path, device)
        got = (det.kwargs.get("variant"), det.kwargs.get("depth"))
        if got != (variant, depth):
            raise InputError(path, "config.kwargs", f"holds {got[0]} ResNet-{got[1]}, not {variant} ResNet-{depth} "
                                                    f"as --weights {variant}=... and --depth say")
        models[variant] = det.model
    return models


def random_targets(batch: int, tile: int, seed: int, device) -> list:
    """Training targets for :func:`random_tiles`: sign-sized boxes (16-64 px) with random classes."""
    import torch

    rng = np.random.default_rng(seed)
    targets = []
    for _ in range(batch):
        size = rng.uniform(16, min(64, tile / 2), (TRAIN_BOXES_PER_TILE, 1))
        x1y1 = rng.uniform(0, tile - size, (TRAIN_BOXES_PER_TILE, 2))
        boxes = np.hstack([x1y1, x1y1 + size])                                  # [K, 4] x1y1x2y2
        labels = rng.integers(1, NUM_CLASSES, TRAIN_BOXES_PER_TILE)
        targets.append({"boxes": torch.as_tensor(boxes, dtype=torch.float32, device=device),
                        "labels": torch.as_tensor(labels, dtype=torch.int64, device=device)})
    return targets


def _synchronised(device: str):
    """A function that waits for queued GPU work (a no-op on the CPU), so wall time is the work's time."""
    import torch

    if device.startswith("cuda"):
        return lambda: torch.cuda.synchronize(device)
    return lambda: None


def _inference_step(model, batches):
    import torch

    model.eval()
    with torch.inference_mode():
        for tiles in batches:
            model(tiles)


def _training_step(model, tiles, targets, optimiser):
    model.train()
    losses = model(tiles, targets)
    optimiser.zero_grad(set_to_none=True)
    sum(losses.values()).backward()
    optimiser.step()


def time_round_robin(steps: dict, warmup: int, repeats: int, sync) -> dict:
    """``{name: [seconds] * repeats}`` for ``steps`` ``{name: () -> None}``: ``warmup`` untimed
    calls of each, then ``repeats`` rounds that call each once in turn."""
    for step in steps.values():
        for _ in range(warmup):
            step()
    sync()
    times = {name: [] for name in steps}
    for _ in range(repeats):
        for name, step in steps.items():
            t0 = time.perf_counter()
            step()
            sync()
            times[name].append(time.perf_counter() - t0)
    return times


def _summary(seconds: list, tiles: int, batches: int = 1) -> dict:
    """Timings of calls that each ran ``tiles`` tiles in ``batches`` batches, per batch and per tile."""
    med = float(np.median(seconds))
    return {"s_per_batch_median": med / batches, "s_per_tile": med / tiles, "tiles_per_s": tiles / med,
            "s_per_batch_all": [float(s) / batches for s in seconds]}


def run_benchmark(depth: int = 18, tile: int = 512, batch: int = 1, warmup: int = 2, repeats: int = 5,
                  device: str = "cpu", threads: int | None = None, train: bool = False, seed: int = 0,
                  memory: bool = False, memory_photos=(BIG_PHOTO, SMALL_PHOTO), weights: dict | None = None,
                  tiles_from=None, tiles: int = 8) -> dict:
    """Time the baseline and every variant on the same tiles; optionally training steps and the memory check.

    ``weights`` ``{variant: checkpoint}`` replaces those variants' random weights; ``tiles_from``
    (a photo folder) replaces the noise tiles with ``tiles`` tiles of its photos, timed in
    batches of ``batch`` (training steps, if asked for, still use the first batch).

    Returns ``{"setup", "models": {name: {"description", "inference": {...}, ("training": {...})}},
    "full_model", "full_model_budget", "full_model_ratio", "full_model_within_budget", ("memory")}``;
    each timing block holds the median seconds per batch and per tile, tiles per second, every
    repeat, and ``ratio_to_stock`` (time over the stock model's: above 1 is slower).
    """
    import torch

    from roadsign_addon.detector.model import describe
    from roadsign_addon.detector.inference import resolve_device

    if repeats < 1 or warmup < 0 or batch < 1 or tile < 32 or tiles < 1:
        raise ValueError("expected repeats >= 1, warmup >= 0, batch >= 1, tile >= 32 and tiles >= 1")
    device = resolve_device(device)
    if threads is not None:
        torch.set_num_threads(threads)
    weights = dict(weights or {})
    models = {name: m.to(device) for name, m in build_models(depth, tile, seed).items()}
    models.update(trained_variants(weights, depth, device))
    cut = (photo_tiles(tiles_from, tiles, tile, device) if tiles_from is not None
           else random_tiles(batch, tile, seed, device))
    batches = [cut[i:i + batch] for i in range(0, len(cut), batch)]
    sync = _synchronised(device)
    result = {"setup": {"depth": depth, "tile": tile, "batch": batch, "warmup": warmup, "repeats": repeats,
                        "device": device, "threads": torch.get_num_threads(), "seed": seed,
                        "torch": torch.__version__, "tiles": len(cut), "batches": len(batches),
                        "tiles_from": None if tiles_from is None else str(tiles_from),
                        "weights": {name: str(weights.get(name, "random")) for name in models}},
              "models": {name: {"description": ("torchvision FasterRCNN, stock heads "
                                                f"(ResNet-{depth}-FPN, GroupNorm)" if name == BASELINE
                                                else describe(name, depth))} for name in models}}
    blocks = {"inference": {name: (lambda m=m: _inference_step(m, batches)) for name, m in models.items()}}
    if train:
        first = batches[0]
        targets = random_targets(len(first), tile, seed, device)
        optimisers = {name: torch.optim.SGD(m.parameters(), lr=1e-4, momentum=0.9) for name, m in models.items()}
        blocks["training"] = {name: (lambda m=m, o=optimisers[name]: _training_step(m, first, targets, o))
                              for name, m in models.items()}
    for block, steps in blocks.items():
        times = time_round_robin(steps, warmup, repeats, sync)
        tiles_per_call, batches_per_call = (len(cut), len(batches)) if block == "inference" else (len(batches[0]), 1)
        base = float(np.median(times[BASELINE]))
        for name, seconds in times.items():
            s = _summary(seconds, tiles_per_call, batches_per_call)
            s["ratio_to_stock"] = float(np.median(seconds)) / base     # the same work per call for every model
            result["models"][name][block] = s
    for m in models.values():
        m.eval()
    ratio = result["models"][FULL_MODEL]["inference"]["ratio_to_stock"]
    result.update(full_model=FULL_MODEL, full_model_budget=FULL_MODEL_BUDGET, full_model_ratio=ratio,
                  full_model_within_budget=bool(ratio <= FULL_MODEL_BUDGET))
    if memory:
        del models
        result["memory"] = memory_check(memory_photos, depth=depth, tile=tile, batch=batch, threads=threads,
                                        seed=seed)
    return result


# --- memory -----------------------------------------------------------------------------------

def _rss_mb() -> float:
    """This process's resident set now (MB), from /proc; the high-water mark where /proc is absent."""
    try:
        with open("/proc/self/statm") as f:
            pages = int(f.read().split()[1])
        import os

        return pages * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return _peak_rss_mb()


def _peak_rss_mb() -> float:
    """This process's peak resident set (MB): /proc's VmHWM, else ``getrusage``.

    VmHWM belongs to the process's own memory map; ``ru_maxrss`` also keeps the high-water mark
    of the parent a spawned process was forked from, which would hide everything below it.
    """
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 2**10                       # kB
    except (OSError, ValueError, IndexError):
        pass
    import resource
    import sys

    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 2**10   # bytes on macOS, KiB on Linux


def _reset_peak_rss() -> None:
    """Lower the peak-RSS mark to the resident set now where Linux allows it (clear_refs 5)."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        pass


def memory_probe(photo: str, width: int, height: int, depth: int, tile: int, batch: int,
                 threads: int | None, seed: int) -> dict:
    """Run in a fresh process: peak-RSS growth (MB) of detecting the one photo ``photo``.

    The model is built and run once on a tile first, so the growth is what the photo adds: its
    decoding and the tiles, not torch's start-up. ``numpy_peak_mb`` is the peak of numpy's
    arrays under tracemalloc (the decoded photo and its colour conversion).
    """
    import tracemalloc

    import torch

    from roadsign_addon.detector.model import build_detector
    from roadsign_addon.detector.inference import TileSettings, detect_photos

    if threads is not None:
        torch.set_num_threads(threads)
    torch.manual_seed(seed)
    model = build_detector("faster", depth, tile=tile, num_classes=NUM_CLASSES).eval()
    # detect's default overlap, kept below a quarter of the tile for the small tiles of tests
    overlap = min(TileSettings().overlap, tile // 4)
    # detect's default score threshold: at evaluate's 0.05 a random-weight model reports ~70 boxes
    # a tile, and merging them across tiles (pairwise cut x whole matrices) would be what is measured
    settings = TileSettings(tile=tile, overlap=overlap, batch_size=batch).checked()
    with torch.inference_mode():
        model(random_tiles(batch, tile, seed, "cpu"))
    _reset_peak_rss()
    rss_before, peak_before = _rss_mb(), _peak_rss_mb()
    tracemalloc.start()
    t0 = time.perf_counter()
    tiles = []
    for _, dets in detect_photos(model, [photo], settings=settings,
                                 progress=lambda done, total, name: tiles.append(total)):
        pass
    seconds = time.perf_counter() - t0
    numpy_peak = tracemalloc.get_traced_memory()[1] / 2**20
    tracemalloc.stop()
    peak = _peak_rss_mb()
    growth = peak - max(rss_before, peak_before)
    return {"width": width, "height": height, "tiles": tiles[-1], "seconds": seconds,
            "photo_mb": width * height * 3 / 2**20, "rss_before_mb": rss_before, "peak_rss_mb": peak,
            "peak_growth_mb": max(growth, 0.0), "numpy_peak_mb": numpy_peak,
            "growth_beyond_numpy_mb": max(growth - numpy_peak, 0.0), "detections": len(dets)}


def memory_check(photos=(BIG_PHOTO, SMALL_PHOTO), depth: int = 18, tile: int = 512, batch: int = 1,
                 threads: int | None = None, seed: int = 0) -> dict:
    """Peak-RSS growth of tiled detection on each photo size ``(width, height)``, each in its own
    process, and whether it is :func:`memory_bounded`."""
    import multiprocessing
    import tempfile
    from concurrent.futures import ProcessPoolExecutor

    import cv2

    runs = []
    rng = np.random.default_rng(seed)
    with tempfile.TemporaryDirectory(prefix="roadsign-bench-") as tmp:
        for width, height in photos:
            path = Path(tmp) / f"photo_{width}x{height}.jpg"
            # Low-frequency noise upsampled: compresses like a photo, decodes to the full size.
            coarse = rng.integers(0, 256, (max(height // 16, 1), max(width // 16, 1), 3), dtype=np.uint8)
            cv2.imwrite(str(path), cv2.resize(coarse, (width, height), interpolation=cv2.INTER_LINEAR))
            del coarse
            with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
                runs.append(pool.submit(memory_probe, str(path), width, height, depth, tile, batch,
                                        threads, seed).result())
            path.unlink()
    return {"model": f"faster ResNet-{depth}-FPN", "tile": tile, "batch": batch, "runs": runs,
            "bounded": memory_bounded(runs)}


def memory_bounded(runs: list[dict]) -> bool:
    """Whether the largest photo's peak growth beyond its numpy arrays (the network's share)
    stays within twice the smallest photo's plus 64 MB, though it has many times the tiles."""
    big = max(runs, key=lambda r: r["width"] * r["height"])
    small = min(runs, key=lambda r: r["width"] * r["height"])
    return bool(big["growth_beyond_numpy_mb"] <= 2 * small["growth_beyond_numpy_mb"] + 64)


# --- report -----------------------------------------------------------------------------------

def format_table(r: dict) -> str:
    """The result as a markdown table, the budget verdict and (when measured) the memory table."""
    s = r["setup"]
    train = any("training" in m for m in r["models"].values())
    head = "| model | tiles/s | ms/tile | time vs stock |"
    rule = "|---|---|---|---|"
    if train:
        head += " train ms/tile | train vs stock |"
        rule += "---|---|"
    lines = [head, rule]
    for name, m in r["models"].items():
        i = m["inference"]
        row = f"| {name}: {m['description']} | {i['tiles_per_s']:.2f} | {1000 * i['s_per_tile']:.0f} | " \
              f"{i['ratio_to_stock']:.2f}x |"
        if train:
            t = m["training"]
            row += f" {1000 * t['s_per_tile']:.0f} | {t['ratio_to_stock']:.2f}x |"
        lines.append(row)
    verdict = "within" if r["full_model_within_budget"] else "OVER"
    lines += ["",
              f"Full model {r['full_model']}: {r['full_model_ratio']:.2f}x the stock model's time, {verdict} "
              f"the {r['full_model_budget']:g}x budget.",
              f"Eval mode, {s['tile']} px tiles, batch {s['batch']}, median of {s['repeats']} after "
              f"{s['warmup']} warm-up, {s['device']} with {s['threads']} threads, torch {s['torch']}."]
    source = (f"{s['tiles']} tiles of the photos in {s['tiles_from']}" if s.get("tiles_from")
              else "random-noise tiles")
    trained = sorted(n for n, w in s.get("weights", {}).items() if w != "random")
    lines.append(f"Tiles: {source}. Weights: " + (f"trained for {', '.join(trained)} "
                                                   f"({'; '.join(s['weights'][n] for n in trained)}), random for the rest."
                                                   if trained else "random for every model."))
    if "memory" in r:
        mem = r["memory"]
        lines += ["", f"Peak memory of tiled detection ({mem['model']}, {mem['tile']} px tiles, batch {mem['batch']}):",
                  "", "| photo | tiles | s | decoded photo MB | peak RSS growth MB | numpy peak MB | "
                      "growth beyond numpy MB |", "|---|---|---|---|---|---|---|"]
        for run in mem["runs"]:
            lines.append(f"| {run['width']}x{run['height']} | {run['tiles']} | {run['seconds']:.1f} | "
                         f"{run['photo_mb']:.0f} | {run['peak_growth_mb']:.0f} | {run['numpy_peak_mb']:.0f} | "
                         f"{run['growth_beyond_numpy_mb']:.0f} |")
        lines.append("Memory beyond the photo's own arrays stays bounded: "
                     + ("yes." if mem["bounded"] else "NO: it grows with the photo."))
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``roadsign bench detector``."""
    parser.add_argument("--depth", type=int, default=18, choices=(18, 50, 101), help="ResNet depth (default 18)")
    parser.add_argument("--tile", type=int, default=512, help="tile side in px (default 512)")
    parser.add_argument("--batch", type=int, default=1, help="tiles per model call (default 1)")
    parser.add_argument("--warmup", type=int, default=2, help="untimed calls per model first (default 2)")
    parser.add_argument("--repeats", type=int, default=5, help="timed calls per model; the median is "
                                                               "reported (default 5)")
    parser.add_argument("--device", default="cpu", help="cpu, cuda or auto (default cpu)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the weights and tiles (default 0)")
    parser.add_argument("--train", action="store_true", help="also time a training step per tile")
    parser.add_argument("--memory", action="store_true",
                        help=f"also measure peak memory of detection on a {BIG_PHOTO[0]}x{BIG_PHOTO[1]} "
                             f"photo against a {SMALL_PHOTO[0]}x{SMALL_PHOTO[1]} one (minutes)")
    parser.add_argument("--weights", action="append", default=[], metavar="VARIANT=CKPT",
                        help="time VARIANT with the trained weights of CKPT instead of random ones "
                             "(repeatable; e.g. bl_ga=runs/ablation/bl_ga/model.pt)")
    parser.add_argument("--tiles-from", default=None, metavar="PHOTOS",
                        help="cut the timed tiles from the photos in this folder instead of noise")
    parser.add_argument("--tiles", type=int, default=8, help="how many tiles to cut with --tiles-from (default 8)")
    parser.add_argument("--out", default="bench-detector.json", metavar="JSON",
                        help="where to write the numbers (default bench-detector.json)")


def run(args: argparse.Namespace) -> int:
    """``roadsign bench detector``: print the table, write the JSON."""
    weights = {}
    for item in args.weights:
        variant, eq, path = item.partition("=")
        if not eq or not variant or not path:
            raise InputError(None, "--weights", f"expected VARIANT=CHECKPOINT, got {item!r}")
        weights[variant] = path
    result = run_benchmark(depth=args.depth, tile=args.tile, batch=args.batch, warmup=args.warmup,
                           repeats=args.repeats, device=args.device, threads=args.threads, train=args.train,
                           seed=args.seed, memory=args.memory, weights=weights, tiles_from=args.tiles_from,
                           tiles=args.tiles)
    print(format_table(result))
    out = args.out or "bench-detector.json"
    Path(out).write_text(json.dumps(result, indent=1), encoding="utf-8")
    print(f"-> {out}")
    return 0


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(p)
    raise SystemExit(run(p.parse_args()))
