"""Running the detector over whole photos: overlapping tiles, batched, merged back into photo pixels.

Photos are far larger than what the detector was trained on (7952x5304 against 1024 px tiles),
so each photo is cut into tiles of ``tile`` px overlapping by ``overlap`` px; the last row and
column are shifted back inside the photo so tiles cover it exactly and all but the smallest
photos give full-size tiles. One photo is decoded at a time (uint8) and tiles become tensors only
a batch at a time, so memory does not grow with the photo.

Box conventions: torchvision's detectors work in continuous coordinates with the image's
top-left CORNER at 0 (``resize_boxes`` scales about the corner, ``clip_boxes_to_image`` clips to
``[0, W]``); DET.json puts 0 at the CENTRE of the top-left pixel. So a tile's box at ``x`` lies at
``x0 + x - 0.5`` in the photo.

Merging: a sign in the overlap is seen by two or four tiles. A box touching a tile edge inside
the photo is a cut-off part of a sign; it is dropped when a box of the same class from another
tile, not cut, covers most of it (that tile saw the sign whole). Then class-wise NMS at IoU 0.5
keeps one box per sign, and class-agnostic NMS at IoU 0.7 the better box where one sign was also
called another class (each class's own NMS never compares the two).

Limits (``core.detector_tiling``): a tile of at most 2048 px, because the balanced pyramid's
non-local block needs 4 (T/16)^4 bytes for a tile of side T; ``roadsign detect`` and the add-on
also ask for an overlap of at least the largest sign, so that every sign lies whole in a tile.
"""

from __future__ import annotations

import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Iterator

import numpy as np

from ..core.detector_tiling import LARGEST_SIGN_PX, LARGEST_TILE_PX, check_tiling
from ..core.errors import InputError
from ..core.poses.photo_names import PHOTO_SUFFIXES
from ..core.templates import SIGN_CLASSES

TORCHVISION_TO_PIXEL_CENTRE = -0.5   # add to a torchvision coordinate to get ours

# progress(tiles done, tiles in the photo, photo file name) -> False to cancel
Progress = Callable[[int, int, str], "bool | None"]


@dataclass(frozen=True)
class TileSettings:
    """How photos are tiled and the tile detections merged."""

    tile: int = 1024                 # tile side (px), at most core.detector_tiling.LARGEST_TILE_PX
    overlap: int = LARGEST_SIGN_PX   # shared strip between neighbouring tiles (px)
    batch_size: int = 4              # tiles per model call
    score_threshold: float = 0.5     # boxes below are dropped (use ~0.05 for AP evaluation)
    nms_iou: float = 0.5             # class-wise NMS across tiles
    cross_class_iou: float = 0.7     # boxes of two classes overlapping this much are one sign (1: keep both)
    edge_margin: float = 2.0         # a box this close to an inner tile edge counts as cut (px)

    def checked(self, largest_sign: int = 0) -> "TileSettings":
        """These settings, or an InputError naming the first one out of range.

        ``largest_sign`` (px): the overlap must be at least this, so that such a sign lies whole
        in some tile; ``roadsign detect`` and the add-on ask for ``LARGEST_SIGN_PX``. The default
        0 leaves the overlap to the caller (small test photos with small tiles; the worker, whose
        client checked its own settings).
        """
        def bad(name, why):
            raise InputError(None, name, f"{getattr(self, name)!r}: {why}")

        check_tiling(self.tile, self.overlap, largest_sign)
        if not isinstance(self.batch_size, int) or isinstance(self.batch_size, bool):
            bad("batch_size", "expected a whole number")
        if self.batch_size < 1:
            bad("batch_size", "expected at least 1")
        for name in ("score_threshold", "nms_iou", "cross_class_iou"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not 0.0 <= v <= 1.0:
                bad(name, "expected a number in [0, 1]")
        if not isinstance(self.edge_margin, (int, float)) or isinstance(self.edge_margin, bool) \
                or not 0.0 <= self.edge_margin:
            bad("edge_margin", "expected a non-negative number of pixels")
        return self


def tile_starts(length: int, tile: int, overlap: int) -> list[int]:
    """First pixel of each tile along one axis: step ``tile - overlap``, the last one flush with
    the far border (one tile of the whole length where the photo is smaller than a tile)."""
    if length <= tile:
        return [0]
    starts = list(range(0, length - tile, tile - overlap))
    return starts + [length - tile]


def tile_grid(width: int, height: int, tile: int, overlap: int) -> list[tuple[int, int, int, int]]:
    """The tiles covering a ``width`` x ``height`` photo, row by row: ``(x0, y0, w, h)``."""
    xs, ys = tile_starts(width, tile, overlap), tile_starts(height, tile, overlap)
    return [(x0, y0, min(tile, width), min(tile, height)) for y0 in ys for x0 in xs]


def model_device(model):
    """The device of the model's first parameter (CPU for a model without any)."""
    import torch

    for p in model.parameters():
        return p.device
    return torch.device("cpu")


def resolve_device(name: str) -> str:
    """``auto`` -> ``cuda`` where a GPU is usable, else ``cpu``; ``cuda`` without one is an error."""
    if name == "cpu":
        return name   # no torch import: a worker that fails early should fail fast
    import torch

    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name not in ("cpu", "cuda") and not name.startswith("cuda:"):
        raise InputError(None, "device", f"{name!r}: expected cpu, cuda or auto")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise InputError(None, "device", "CUDA was asked for but torch sees no usable GPU")
    return name


MERGE_PAIRS_PER_CHUNK = 1 << 20   # cut x whole box pairs compared at once (a few tens of MB)


def merge_tile_boxes(boxes, labels, scores, tiles, cut, nms_iou: float = 0.5, covered: float = 0.5,
                     cross_class_iou: float = 0.7):
    """Indices of the boxes to keep, best score first.

    ``boxes`` [N, 4] photo pixels x1y1x2y2, ``labels`` [N] int, ``scores`` [N], ``tiles`` [N]
    index of the tile each came from, ``cut`` [N] bool touching an inner tile edge (torch
    tensors on the CPU). A cut box goes when an uncut box of its class from another tile covers
    at least ``covered`` of its area; the rest go through class-wise NMS at ``nms_iou``, and
    what is left through class-agnostic NMS at ``cross_class_iou``: of two boxes of different
    classes overlapping that much, the better scoring one stays.
    """
    import torch
    from torchvision.ops import batched_nms, nms

    keep = torch.ones(len(boxes), dtype=torch.bool)
    # Class by class, and the cut boxes in chunks, so the pairwise tables stay small however many
    # boxes a big photo at a low score threshold gives.
    for label in torch.unique(labels[cut]).tolist():
        ci = torch.nonzero(cut & (labels == label)).flatten()
        wi = torch.nonzero(~cut & (labels == label)).flatten()
        if len(wi) == 0:
            continue
        w, w_tiles = boxes[wi], tiles[wi]                                   # [U, 4], [U]
        rows = max(1, MERGE_PAIRS_PER_CHUNK // len(wi))
        for first in range(0, len(ci), rows):
            part = ci[first:first + rows]
            c = boxes[part]                                                 # [C, 4]
            lo = torch.maximum(c[:, None, :2], w[None, :, :2])
            hi = torch.minimum(c[:, None, 2:], w[None, :, 2:])
            inter = (hi - lo).clamp(min=0).prod(dim=2)                      # [C, U]
            area = (c[:, 2:] - c[:, :2]).clamp(min=1e-9).prod(dim=1)        # [C]
            seen_whole = (inter / area[:, None] >= covered) & (tiles[part][:, None] != w_tiles[None, :])
            keep[part] = ~seen_whole.any(dim=1)
    idx = torch.nonzero(keep).flatten()
    idx = idx[batched_nms(boxes[idx], scores[idx], labels[idx], nms_iou)]
    # Where nms_iou is the lower, same-class pairs this close are gone already: this only removes
    # a sign's second class.
    return idx[nms(boxes[idx], scores[idx], cross_class_iou)]              # sorted by score


def _tile_batches(rgb: np.ndarray, grid, batch_size: int, device):
    """Batches of ``(tile indices, list of Tensor[3, h, w] float in [0, 1] on device)``, cut on
    the fly from ``rgb`` [H, W, 3] uint8 so only one batch exists as tensors."""
    import torch

    for first in range(0, len(grid), batch_size):
        idx = list(range(first, min(first + batch_size, len(grid))))
        batch = []
        for i in idx:
            x0, y0, w, h = grid[i]
            t = torch.from_numpy(rgb[y0:y0 + h, x0:x0 + w]).to(device)   # [h, w, 3] uint8
            batch.append(t.permute(2, 0, 1).float().div_(255.0))
        yield idx, batch


def detect_image(model, rgb: np.ndarray, classes=SIGN_CLASSES, settings: TileSettings = TileSettings(),
                 device=None, progress: Progress | None = None, photo: str = "") -> list[dict]:
    """Detections in one decoded photo ``rgb`` [H, W, 3] uint8 RGB, as DET.json entries
    ``{"box": [x1, y1, x2, y2], "class": name, "score": s}`` (our pixels), best score first.

    ``model(list[Tensor[3, h, w]]) -> list[{"boxes" [N, 4], "labels" [N], "scores" [N]}]`` in
    eval mode, label k + 1 naming ``classes[k]``. ``progress(done, total, photo)`` is called
    before the first batch and after each; returning False raises InterruptedError.
    """
    import torch

    settings = settings.checked()
    device = model_device(model) if device is None else torch.device(device)
    height, width = rgb.shape[:2]
    grid = tile_grid(width, height, settings.tile, settings.overlap)

    def tick(done):
        if progress is not None and progress(done, len(grid), photo) is False:
            raise InterruptedError(f"detection cancelled in {photo or 'the photo'}")

    found = {"boxes": [], "labels": [], "scores": [], "tiles": [], "cut": []}
    tick(0)
    with torch.inference_mode():
        for idx, batch in _tile_batches(rgb, grid, settings.batch_size, device):
            outputs = model(batch)
            del batch
            for i, out in zip(idx, outputs):
                x0, y0, w, h = grid[i]
                scores = out["scores"].detach().to("cpu", torch.float64)
                sure = scores >= settings.score_threshold
                b = out["boxes"].detach().to("cpu", torch.float64)[sure]     # [n, 4] tile, torchvision
                m = settings.edge_margin
                cut = (((x0 > 0) & (b[:, 0] <= m)) | ((y0 > 0) & (b[:, 1] <= m))
                       | ((x0 + w < width) & (b[:, 2] >= w - m)) | ((y0 + h < height) & (b[:, 3] >= h - m)))
                shift = torch.tensor([x0, y0, x0, y0], dtype=torch.float64) + TORCHVISION_TO_PIXEL_CENTRE
                found["boxes"].append(b + shift)
                found["labels"].append(out["labels"].detach().to("cpu", torch.int64)[sure])
                found["scores"].append(scores[sure])
                found["tiles"].append(torch.full((len(b),), i, dtype=torch.int64))
                found["cut"].append(cut)
            tick(idx[-1] + 1)
    boxes, labels, scores, tiles, cut = (torch.cat(found[k]) for k in ("boxes", "labels", "scores", "tiles", "cut"))
    if len(labels) and (labels.min() < 1 or labels.max() > len(classes)):
        raise RuntimeError(f"the model gave label {int(labels.max())} but knows only {len(classes)} classes")
    keep = merge_tile_boxes(boxes, labels, scores, tiles, cut, settings.nms_iou,
                            cross_class_iou=settings.cross_class_iou)
    return [{"box": [round(float(v), 3) for v in boxes[k]], "class": classes[int(labels[k]) - 1],
             "score": round(float(scores[k]), 5)} for k in keep.tolist()]


def detect_photo(model, path, classes=SIGN_CLASSES, settings: TileSettings = TileSettings(),
                 device=None, progress: Progress | None = None) -> list[dict]:
    """:func:`detect_image` on the photo file ``path``; an InputError when it cannot be decoded."""
    from ..core.localize import load_photo

    rgb = load_photo(path)
    return detect_image(model, rgb, classes, settings, device, progress, Path(path).name)


def detect_photos(model, paths: Iterable, classes=SIGN_CLASSES, settings: TileSettings = TileSettings(),
                  device=None, progress: Progress | None = None) -> Iterator[tuple[str, list[dict]]]:
    """``(path, DET.json entries)`` for each photo in turn, decoding one photo at a time."""
    settings = settings.checked()
    for path in paths:
        yield os.fspath(path), detect_photo(model, path, classes, settings, device, progress)


def detect_to_json(model, paths: Iterable, out, classes=SIGN_CLASSES, settings: TileSettings = TileSettings(),
                   device=None, progress: Progress | None = None, keys: Iterable[str] | None = None) -> dict:
    """Detect in every photo and write DET.json (written whole or not at all).

    ``keys`` are the photos' DET.json keys, in the order of ``paths`` (their names in a pose
    file); by default each photo's file name. Returns the written document. Every photo gets an
    entry, an empty list where nothing was found.
    """
    from ..core.files import write_text_atomic

    paths = [os.fspath(p) for p in paths]
    keys = [Path(p).name for p in paths] if keys is None else list(keys)
    _check_unique_keys(paths, keys)
    found = detect_photos(model, paths, classes, settings, device, progress)
    images = {key: dets for key, (_, dets) in zip(keys, found)}
    doc = {"images": images}
    write_text_atomic(out, json.dumps(doc, indent=1))
    return doc


def _check_unique_keys(paths: list[str], keys: list[str]) -> None:
    seen: dict[str, str] = {}
    for p, key in zip(paths, keys, strict=True):
        if key in seen:
            raise InputError(p, None, f"two photos are named {key!r} (the other: {seen[key]}); "
                                      "DET.json keys photos by name")
        seen[key] = p


def posed_photos(folder, pose_file, block=None) -> tuple[list[Path], list[str]]:
    """The files under ``folder`` of every photo that ``pose_file`` poses, and their names there
    (pose file order); any missing or ambiguous photo is an InputError naming it."""
    from ..core.poses import check_photos, read_poses

    poses = read_poses(pose_file, block=block)
    files = check_photos(poses, folder)
    names = list(dict.fromkeys(c.name for c in poses.cameras))
    return [files[n] for n in names], names


def photo_files(folder) -> list[Path]:
    """The photos directly inside ``folder`` (by suffix), sorted by name."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(folder, None, "photos folder does not exist")
    photos = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in PHOTO_SUFFIXES)
    if not photos:
        raise InputError(folder, None, f"no photos ({', '.join(PHOTO_SUFFIXES)}) in the folder")
    return photos


def add_arguments(parser) -> None:
    """The options of ``roadsign detect``."""
    d = TileSettings()
    parser.add_argument("--checkpoint", required=True, metavar="CKPT", help="detector checkpoint (.pt)")
    from ..cli import BLOCK_HELP

    parser.add_argument("--images", required=True, metavar="DIR", help="folder of photos")
    parser.add_argument("--cameras", metavar="PATH", help="pose file (any supported format): detect exactly "
                        "its photos, keyed by their names there; default: every photo file of --images")
    parser.add_argument("--block", metavar="INDEX|NAME", help=BLOCK_HELP)
    parser.add_argument("--out", required=True, metavar="DET.json")
    parser.add_argument("--device", default="auto", help="cpu, cuda or auto (default: cuda where available)")
    parser.add_argument("--tile", type=int, default=d.tile,
                        help=f"tile side in px (default {d.tile}, at most {LARGEST_TILE_PX})")
    parser.add_argument("--overlap", type=int, default=d.overlap, help=f"tile overlap in px (default {d.overlap}, "
                        f"at least {LARGEST_SIGN_PX}: the largest sign the detector finds)")
    parser.add_argument("--batch-size", type=int, default=d.batch_size, help=f"tiles per model call "
                                                                             f"(default {d.batch_size})")
    parser.add_argument("--score-threshold", type=float, default=d.score_threshold,
                        help=f"drop boxes scoring less (default {d.score_threshold}; ~0.05 for evaluate)")
    from ..core import detection_store
    from ..ray_cluster import add_arguments as add_ray_arguments

    detection_store.add_arguments(parser)

    add_ray_arguments(parser, "detect", detects=True)



def run(args) -> int:
    """``roadsign detect``: every photo of ``--images`` (or those ``--cameras`` poses) through the
    checkpoint into ``--out``, here or on a Ray cluster (``--ray``), each photo's answer kept as
    it comes (``core.detection_store``)."""
    from tqdm import tqdm

    from ..core import detection_store
    from ..core.files import write_text_atomic
    from .checkpoint import load_detector

    settings = TileSettings(tile=args.tile, overlap=args.overlap, batch_size=args.batch_size,
                            score_threshold=args.score_threshold).checked(LARGEST_SIGN_PX)
    if args.cameras is not None:
        photos, keys = posed_photos(args.images, args.cameras, args.block)
    elif args.block is not None:
        raise InputError(None, "--block", "chooses a block of the --cameras pose file; none is given")
    else:
        photos = photo_files(args.images)
        keys = [p.name for p in photos]
    paths = [os.fspath(p) for p in photos]
    _check_unique_keys(paths, keys)
    # The weights are checked here, on the driver, before any cluster is asked for anything.
    detector = load_detector(args.checkpoint, "cpu" if args.ray else resolve_device(args.device))
    store = detection_store.DetectionStore(args.detections_dir or detection_store.default_folder(), args.checkpoint,
                                           detection_store.detection_options(settings.tile, settings.overlap,
                                                                             settings.score_threshold))
    key_of = dict(zip(paths, keys))
    # Only a resumed run reads every photo first, to look its answer up (on a cluster the actors
    # hash what they detect; here each photo is hashed once it is answered).
    photo_keys = {p: detection_store.file_key(p) for p in paths} if args.resume else {}
    images: dict[str, list] = {}
    if args.resume:
        for p in paths:
            try:
                kept = store.get(photo_keys[p])
            except InputError as e:
                print(f"roadsign detect: {e}; detecting that photo again", file=sys.stderr)
                kept = None
            if kept is not None:
                images[key_of[p]] = kept
    todo = [p for p in paths if key_of[p] not in images]
    failed: list[str] = []
    bar = tqdm(total=len(paths), initial=len(paths) - len(todo), unit="photo", desc="detect")

    def take(event):
        path = event["path"]
        if event["type"] == "progress":
            bar.set_postfix_str(f"{event['photo']} tile {event['done']}/{event['total']}", refresh=True)
            return
        bar.update(1)
        if event["type"] == "result":
            photo_key = event.get("photo_key") or photo_keys.get(path) or detection_store.file_key(path)
            store.put(photo_key, key_of[path], event["detections"])
            images[key_of[path]] = event["detections"]
        else:
            failed.append(f"{path}: {event['message']}")

    try:
        if todo and args.ray:
            from ..ray_cluster import connect
            from .fan_out import ClusterDetector

            fanned = ClusterDetector(connect(args.ray), args.checkpoint, args.device, threads=args.ray_threads)
            try:
                for event in fanned.detect(todo, settings):
                    take(event)
            finally:
                fanned.close()
        elif todo:
            from .worker import detect_here

            detect_here(todo, settings, detector, take, lambda: False)
    finally:
        bar.close()
    if failed:
        raise InputError(args.out, None, f"not written: {len(failed)} of {len(paths)} photos failed, first "
                         f"{failed[0]}; the {len(images)} others are kept: run again with --resume to detect "
                         "only what is missing")
    write_text_atomic(args.out, json.dumps({"images": {key: images[key] for key in keys}}, indent=1))
    n = sum(len(v) for v in images.values())
    kept = len(paths) - len(todo)
    print(f"{n} signs in {len(paths)} photos ({len(todo)} detected, {kept} kept) -> {args.out}")
    return 0
