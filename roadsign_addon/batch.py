"""Headless Detect & Embed: ``blender -b city.blend --python <this file> -- --images DIR --cameras FILE
[--tiles DIR] [--checkpoint CKPT] [--python PY] --out OUT.blend --inventory OUT.geojson|.json|.csv``.

The same job as the sidebar button (``core.embed`` then ``blender.placement``), with progress
lines on stdout. On any failure the exit status is non-zero and no OUT.blend is written: the file
is saved under a temporary name beside OUT and renamed only once the inventory is written too.
``roadsign embed`` runs this through the bpy module, where ``--blend`` opens the city file first.

Run as a script this file finds its own package (a checkout's ``roadsign_addon``, or the
installed extension, already imported by Blender as ``bl_ext.<repo>.roadsign``) from where it
lies, so the same file works in both places.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

INVENTORY_SUFFIXES = (".geojson", ".json", ".csv")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--images", required=True, metavar="DIR", help="the photos folder")
    parser.add_argument("--cameras", required=True, metavar="FILE", help="pose file, any supported format")
    parser.add_argument("--tiles", metavar="DIR", help="city mesh tiles (metadata.xml + Data/Tile_*/*.obj, "
                                                       "or tileset.json) for the ground under the signs")
    parser.add_argument("--checkpoint", metavar="CKPT", help="detector weights (default: the project's)")
    parser.add_argument("--python", metavar="PY", help="interpreter with torch for the detector "
                                                      "(default: the project's .venv)")
    parser.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"))
    parser.add_argument("--score-threshold", type=float, default=0.5)
    parser.add_argument("--tile", type=int, default=1024, help="detector tile side (px)")
    parser.add_argument("--paper", action="store_true", help="the paper's plain localisation method")
    parser.add_argument("--place-doubtful", action="store_true",
                        help="also place doubtful signs (flagged boxes_disagree / weak_detections; "
                             "the inventory holds them either way)")
    parser.add_argument("--blend", metavar="city.blend", help="open this file first (the bpy module; "
                                                              "under blender -b give it to Blender)")
    parser.add_argument("--out", required=True, metavar="OUT.blend", help="where the embedded city is saved")
    parser.add_argument("--inventory", required=True, metavar="OUT.geojson",
                        help="the sign inventory: .geojson, .json (INV.json) or .csv")


def run(args) -> int:
    """Do the job; raises InputError on bad input (the caller prints it and exits non-zero)."""
    embed(args)
    return 0


def embed(args):
    """Detect & Embed as ``run`` does it; returns (the inventory written, the part of it placed:
    without the doubtful signs unless ``--place-doubtful``)."""
    import bpy

    from .blender.detect_embed import detector_paths
    from .blender.placement import place_signs
    from .core.embed import EmbedJob, EmbedSettings
    from .core.errors import InputError

    out, inventory_path = Path(args.out).resolve(), Path(args.inventory).resolve()
    if out.suffix.lower() != ".blend":
        raise InputError(out, None, "--out must name a .blend file")
    if inventory_path.suffix.lower() not in INVENTORY_SUFFIXES:
        raise InputError(inventory_path, None, f"--inventory must end in {', '.join(INVENTORY_SUFFIXES)}")
    for folder in (out.parent, inventory_path.parent):
        if not folder.is_dir():
            raise InputError(folder, None, "output folder does not exist")
    if args.blend:
        if not Path(args.blend).is_file():
            raise InputError(args.blend, None, "no such .blend file")
        bpy.ops.wm.open_mainfile(filepath=str(args.blend))
    python, checkpoint = detector_paths(bpy.context, args.python or "", args.checkpoint or "")
    settings = EmbedSettings(score_threshold=args.score_threshold, tile=args.tile,
                             overlap=min(128, args.tile // 4), device=args.device,
                             method="paper" if args.paper else "refined", place_doubtful=args.place_doubtful)
    job = EmbedJob(args.images, args.cameras, python, checkpoint, args.tiles, settings)
    shown = [None]

    def progress(fraction, message):
        line = f"roadsign embed: {100 * fraction:3.0f}% {message}"
        if line != shown[0]:
            print(line, flush=True)
            shown[0] = line
        return True

    inventory = job.run(progress)

    def report(kinds, message):
        print(f"roadsign embed: {message}", flush=True)

    placed = job.to_place()
    place_signs(bpy.context.scene, placed, report=report)
    for note in job.notes:
        print(f"roadsign embed: note: {note}", flush=True)
    partial = out.with_name(f"{out.stem}.part-{os.getpid()}.blend")
    try:
        # Saved beside OUT, so the templates library's relative path is right after the rename.
        bpy.ops.wm.save_as_mainfile(filepath=str(partial), relative_remap=True)
        write = {".geojson": inventory.write_geojson, ".json": inventory.write,
                 ".csv": inventory.write_csv}[inventory_path.suffix.lower()]
        write(inventory_path)
        os.replace(partial, out)
    finally:
        for leftover in (partial, Path(str(partial) + "1")):
            if leftover.exists():
                leftover.unlink()
    print(f"roadsign embed: {len(placed.signs)} of {len(inventory.signs)} signs placed -> {out}; "
          f"all in {inventory_path}", flush=True)
    return inventory, placed


def main(argv: list[str] | None = None) -> int:
    from .core.errors import InputError

    parser = argparse.ArgumentParser(prog="batch.py", description="Detect & Embed without the UI")
    add_arguments(parser)
    if argv is None:
        argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else []
    args = parser.parse_args(argv)
    try:
        return run(args)
    except InputError as e:
        print(f"roadsign embed: error: {e}", file=sys.stderr, flush=True)
        return 2
    except InterruptedError:
        print("roadsign embed: cancelled", file=sys.stderr, flush=True)
        return 130


def _own_package():
    """This file's package: the module already imported from this folder, else imported now."""
    import importlib

    here = Path(__file__).resolve().parent
    for module in list(sys.modules.values()):
        init = getattr(module, "__file__", None)
        if init and Path(init).resolve() == here / "__init__.py":
            return module
    sys.path.insert(0, str(here.parent))
    return importlib.import_module(here.name)


if __name__ == "__main__":
    import importlib

    batch = importlib.import_module(_own_package().__name__ + ".batch")
    status = batch.main()
    sys.stdout.flush()
    sys.exit(status)
