"""Headless Detect & Embed: ``blender -b city.blend --python-exit-code 1 --python <this file> -- --images DIR
--cameras FILE [--tiles DIR] [--checkpoint CKPT] [--python PY] [--resume] --out OUT.blend
--inventory OUT.geojson|.json|.csv`` (or ``--inventory-in INV.json`` to place an inventory made before).

The same job as the sidebar button (``core.embed`` then ``blender.placement``), with progress
lines on stdout. The inventory is written before placing; OUT.blend is saved under a temporary
name beside OUT and renamed only once saved whole, so a failure leaves no OUT.blend. Any failure
exits non-zero (2: bad input, 1: anything else, with its traceback); ``OUT.summary.json`` says what
the run did either way.
``roadsign embed`` runs this through the bpy module, where ``--blend`` opens the city file first.

Run as a script this file finds its own package (a checkout's ``roadsign_addon``, or the
installed extension, already imported by Blender as ``bl_ext.<repo>.roadsign``) from where it
lies, so the same file works in both places.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import sys
from pathlib import Path

INVENTORY_SUFFIXES = (".geojson", ".json", ".csv")


def add_style_argument(parser: argparse.ArgumentParser) -> None:
    from .core.templates import DEFAULT_STYLE, STYLES

    parser.add_argument("--style", default=DEFAULT_STYLE, choices=tuple(STYLES),
                        help="the city's road sign style, whose plates, sizes and artwork the signs take: "
                             + "; ".join(f"{k}: {v.title}" for k, v in STYLES.items()) + f" (default {DEFAULT_STYLE})")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--images", metavar="DIR", help="the photos folder")
    parser.add_argument("--cameras", metavar="FILE", help="pose file, any supported format")
    parser.add_argument("--block", metavar="N|NAME", help="the block of a BlocksExchange file holding several")
    parser.add_argument("--tiles", metavar="DIR", help="city mesh tiles (metadata.xml + Data/Tile_*/*.obj, "
                                                       "or tileset.json) for the ground under the signs")
    parser.add_argument("--checkpoint", metavar="CKPT", help="detector weights (default: the project's)")
    parser.add_argument("--python", metavar="PY", help="interpreter with torch for the detector "
                                                      "(default: the project's .venv)")
    parser.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"))
    parser.add_argument("--score-threshold", type=float, default=0.5)
    from .core.detector_tiling import LARGEST_TILE_PX, SMALLEST_TILE_PX

    parser.add_argument("--tile", type=int, default=1024,
                        help=f"detector tile side (px; {SMALLEST_TILE_PX} to {LARGEST_TILE_PX}: the balanced "
                             "pyramid's memory grows as its fourth power)")
    parser.add_argument("--paper", action="store_true", help="the paper's plain localisation method")
    add_style_argument(parser)
    parser.add_argument("--place-doubtful", action="store_true",
                        help="also place doubtful signs (flagged boxes_disagree / weak_detections; "
                             "the inventory holds them either way)")
    parser.add_argument("--append-templates", action="store_true",
                        help="copy the sign templates into OUT.blend instead of linking them, so that it opens "
                             "without the extension (render farms)")
    from .core import detection_store

    detection_store.add_arguments(parser)
    from . import ray_cluster

    ray_cluster.add_arguments(parser, "detect", detects=True)
    parser.add_argument("--max-unreadable", type=float, default=0.1, metavar="SHARE",
                        help="photos that cannot be read are skipped; the run fails past this share (default 0.1)")
    parser.add_argument("--area", metavar="X_MIN,Y_MIN,X_MAX,Y_MAX", type=_area,
                        help="detect only the photos that see this rectangle and keep the signs inside it "
                             "(CRS coordinates of the city file, else of the pose file)")
    parser.add_argument("--apply-cut", action="store_true",
                        help="also write the cut for real, for tools without modifiers: each production's tiles (OBJ or 3D Tiles) "
                             "without the melted signs' faces, into PRODUCTION-cut beside it (the originals are "
                             "never written)")
    parser.add_argument("--inventory-in", metavar="INV.json",
                        help="place this inventory instead of detecting (no --images / --cameras needed)")
    parser.add_argument("--blend", metavar="city.blend", help="open this file first (the bpy module; "
                                                              "under blender -b give it to Blender)")
    parser.add_argument("--out", required=True, metavar="OUT.blend", help="where the embedded city is saved")
    parser.add_argument("--inventory", required=True, metavar="OUT.geojson",
                        help="the sign inventory: .geojson, .json (INV.json) or .csv; written before placing")
    parser.add_argument("--wgs84", action="store_true",
                        help="GeoJSON in WGS 84 longitude / latitude (RFC 7946) instead of the project CRS")


def _area(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 4:
        raise argparse.ArgumentTypeError(f"expected four numbers X_MIN,Y_MIN,X_MAX,Y_MAX, got {text!r}")
    return values


def run(args) -> int:
    """Do the job; raises InputError on bad input (the caller prints it and exits non-zero)."""
    embed(args)
    return 0


def summary_path(out: Path) -> Path:
    """The JSON summary written beside ``OUT.blend``: ``OUT.summary.json``."""
    return out.with_name(f"{out.stem}.summary.json")


def embed(args):
    """Detect & Embed as ``run`` does it; returns (the inventory written, the part of it placed:
    without the doubtful signs unless ``--place-doubtful``).

    The inventory is written first, so that a placement or a save that fails keeps the hours of
    detection; the summary (``summary_path``) is written last, whatever happened."""
    import time

    out, inventory_path = Path(args.out).resolve(), Path(args.inventory).resolve()
    summary = {"status": "failed", "out": os.fspath(out), "inventory": os.fspath(inventory_path), "seconds": {}}
    started = time.monotonic()
    try:
        result = _embed(args, out, inventory_path, summary)
        summary["status"] = "ok"
        return result
    except (InterruptedError, KeyboardInterrupt):
        summary["status"] = "cancelled"
        raise
    except BaseException as e:
        summary["error"] = f"{type(e).__name__}: {e}"
        raise
    finally:
        summary["seconds"]["total"] = round(time.monotonic() - started, 3)
        if out.parent.is_dir():
            from .core.files import write_text_atomic

            write_text_atomic(summary_path(out), json.dumps(summary, indent=1))


def _embed(args, out: Path, inventory_path: Path, summary: dict):
    import bpy

    from .blender.detect_embed import detections_folder, detector_paths
    from .blender.placement import place_signs
    from .blender.scene_georef import scene_georeference
    from .blender.scene_ground import scene_ground
    from .core.embed import EmbedJob, EmbedSettings
    from .core.errors import InputError
    from .core.inventory import read_inventory

    if out.suffix.lower() != ".blend":
        raise InputError(out, None, "--out must name a .blend file")
    if inventory_path.suffix.lower() not in INVENTORY_SUFFIXES:
        raise InputError(inventory_path, None, f"--inventory must end in {', '.join(INVENTORY_SUFFIXES)}")
    for folder in (out.parent, inventory_path.parent):
        if not folder.is_dir():
            raise InputError(folder, None, "output folder does not exist")
    if args.wgs84 and inventory_path.suffix.lower() != ".geojson":
        raise InputError(inventory_path, None, "--wgs84 is for a .geojson inventory")
    if args.inventory_in is None and not (args.images and args.cameras):
        raise InputError(None, "--images / --cameras", "both are needed to detect (or --inventory-in to place "
                                                      "an inventory made before)")
    if args.inventory_in is None:
        from .blender.template_library import require_style_templates
        from .core.templates import TEMPLATES_BLEND

        require_style_templates(TEMPLATES_BLEND, args.style)
    if args.blend:
        if not Path(args.blend).is_file():
            raise InputError(args.blend, None, "no such .blend file")
        bpy.ops.wm.open_mainfile(filepath=str(args.blend))
    scene = bpy.context.scene
    if args.apply_cut:
        from .blender.sign_cutters import check_cut_tiles

        check_cut_tiles(scene, args.tiles)
    scene_georef = scene_georeference(scene)
    if args.inventory_in is not None:
        inventory = read_inventory(args.inventory_in)
        notes = []
        summary["inventory_in"] = os.fspath(Path(args.inventory_in).resolve())
    else:
        python, checkpoint = detector_paths(bpy.context, args.python or "", args.checkpoint or "")
        if not python:
            raise InputError(None, "--python", "no detector interpreter: none is set up for this Blender user "
                                               "(Set Up Detector in the add-on preferences) and none given; give "
                                               "--python PYTHON, an interpreter with torch")
        ray_address, locate_cells, ground = args.ray, None, scene_ground(scene)
        if args.ray and ground is None and importlib.util.find_spec("ray") is not None:
            # This process joins the cluster too, to locate the ground cells as its tasks. (Under
            # blender -b there is no Ray, and the ground of a scene's own meshes is Blender's:
            # both locate here, the worker still detects on the cluster.)
            from .cell_tasks import locate_cells_on_ray
            from .ray_cluster import connect, worker_address

            ray_address, locate_cells = worker_address(args.ray, connect(args.ray)), locate_cells_on_ray
        settings = EmbedSettings(score_threshold=args.score_threshold, tile=args.tile, device=args.device,
                                 method="paper" if args.paper else "refined", place_doubtful=args.place_doubtful,
                                 max_unreadable=args.max_unreadable, style=args.style)
        job = EmbedJob(args.images, args.cameras, python, checkpoint, args.tiles, settings,
                       scene_georef=scene_georef, block=args.block, area=args.area,
                       scene_ground=ground,
                       store_dir=args.detections_dir or detections_folder(), reuse=args.resume,
                       ray=ray_address, ray_threads=args.ray_threads, locate_cells=locate_cells)
        shown = [None]

        def progress(fraction, message):
            line = f"roadsign embed: {100 * fraction:3.0f}% {message}"
            if line != shown[0]:
                print(line, flush=True)
                shown[0] = line
            return True

        try:
            inventory = job.run(progress)
        finally:
            summary.update(photos=job.counts, unreadable=job.unreadable, seconds=dict(job.seconds),
                           detections_dir=os.fspath(job.store_dir) if job.store_dir else None,
                           cluster=job.cluster)
        notes = job.notes
    if scene_georef is not None and not scene_georef.same_frame(inventory.georef):
        # Written in the city file's own frame, the inventory lines up with the tiles in any GIS.
        inventory = inventory.reframed(scene_georef, bpy.data.filepath or None, f'scene "{scene.name}" georeference')
    placed = inventory.placeable(args.place_doubtful)

    write = {".geojson": lambda p: inventory.write_geojson(p, wgs84=args.wgs84), ".json": inventory.write,
             ".csv": inventory.write_csv}[inventory_path.suffix.lower()]
    write(inventory_path)
    summary.update(signs=len(inventory.signs), unlocated=len(inventory.unlocated), crs=inventory.georef.crs)
    print(f"roadsign embed: {len(inventory.signs)} signs -> {inventory_path}", flush=True)

    def report(kinds, message):
        print(f"roadsign embed: {message}", flush=True)

    report_of_placing = place_signs(scene, placed, report=report,
                                    templates="append" if args.append_templates else "link")
    summary["placed"] = len(placed.signs)
    summary["placement"] = report_of_placing.summary()
    for note in notes:
        print(f"roadsign embed: note: {note}", flush=True)
    summary["notes"] = list(notes)
    partial = out.with_name(f"{out.stem}.part-{os.getpid()}.blend")
    try:
        # Saved beside OUT, so the templates library's relative path is right after the rename.
        bpy.ops.wm.save_as_mainfile(filepath=str(partial), relative_remap=True)
        if not partial.is_file():
            raise InputError(out, None, "Blender did not write the file")
        os.replace(partial, out)
    except (OSError, RuntimeError) as e:
        raise InputError(out, None, f"cannot be saved ({str(e).strip() or type(e).__name__}); the inventory "
                                    f"is in {inventory_path}") from None
    finally:
        for leftover in (partial, Path(str(partial) + "1")):
            if leftover.exists():
                leftover.unlink()
    print(f"roadsign embed: {len(placed.signs)} of {len(inventory.signs)} signs placed -> {out}; "
          f"all in {inventory_path}", flush=True)
    if args.apply_cut:    # after the save: a cut that fails to be written keeps OUT.blend
        summary["cut_tiles"] = _write_cut_tiles(scene, args.tiles)
    return inventory, placed


def _write_cut_tiles(scene, production) -> list[dict]:
    """``--apply-cut``: the cut written into copies of the tile files (the scene's, else those of
    ``production``, the --tiles folder); what it did, per file."""
    from .blender.sign_cutters import write_cut_tiles

    def progress(fraction, message):
        print(f"roadsign embed: {100 * fraction:3.0f}% {message}", flush=True)
        return True

    try:
        done = write_cut_tiles(scene, progress, production)
    except OSError as e:
        raise InputError(e.filename, None, f"the cut tiles cannot be written ({e.strerror or e}); OUT.blend "
                                           "is saved, the production untouched") from None
    if not done:
        print("roadsign embed: --apply-cut: no tile of the scene has the Road Sign Cut modifier and a file it was "
              "imported from, and no --tiles production; nothing written", flush=True)
    cut = [c for c in done if c.written is not None]
    roots = sorted({os.fspath(c.production) for c in cut})
    print(f"roadsign embed: the cut written into {len(cut)} of {len(done)} tile files "
          f"({sum(c.removed for c in cut)} faces, {sum(c.removed_area for c in cut):.1f} m² removed) -> "
          + (", ".join(roots) or "-"), flush=True)
    return [{"source": os.fspath(c.source), "written": os.fspath(c.written) if c.written else None,
             "faces_removed": c.removed, "faces_kept": c.kept, "area_removed_m2": round(c.removed_area, 3)}
            for c in done]


def main(argv: list[str] | None = None) -> int:
    """The script's entry: 0 when done, 2 for bad input, 130 when cancelled, 1 with the traceback
    for anything else (so ``blender -b --python-exit-code 1`` fails the pipeline step)."""
    import traceback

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
    except (InterruptedError, KeyboardInterrupt):
        print("roadsign embed: cancelled", file=sys.stderr, flush=True)
        return 130
    except Exception:
        traceback.print_exc()
        print("roadsign embed: failed (a bug: the traceback above says where)", file=sys.stderr, flush=True)
        return 1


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
