"""The ``roadsign`` command line: one subcommand per job, each a thin wrapper over a library call."""

from __future__ import annotations

import argparse
import json
import sys

from .core.errors import InputError


def _cameras(args) -> int:
    from .core.poses import read_poses

    poses = read_poses(args.path, photos_dir=args.photos, block=args.block)
    if args.json:
        json.dump(poses.to_json(), sys.stdout, indent=1)
        sys.stdout.write("\n")
        return 0
    print(f"{poses.source}: {poses.format}, {len(poses.cameras)} cameras, "
          f"{len(poses.tie_points)} tie points")
    print(f"CRS: {poses.georef.crs or '(none: local frame)'}")
    print("origin: " + ", ".join(f"{v:.3f}" for v in poses.georef.origin))
    print(f"{'photo':40s} {'size':>11s} {'f (px)':>9s}  centre (CRS)")
    for cam in poses.cameras:
        c = poses.georef.to_crs(cam.C)
        print(f"{cam.name[-40:]:40s} {cam.width:5d}x{cam.height:<5d} {cam.K[0, 0]:9.2f}  "
              f"{c[0]:.3f}, {c[1]:.3f}, {c[2]:.3f}")
    return 0


def _locate(args) -> int:
    from dataclasses import replace

    from tqdm import tqdm

    from .core.detections import read_detections
    from .core.localize import LocateSettings, locate_signs
    from .core.poses import read_poses

    poses = read_poses(args.cameras, photos_dir=args.images, block=args.block)
    detections = read_detections(args.detections, poses)
    settings = replace(LocateSettings.paper() if args.paper else LocateSettings(), style=args.style)
    if args.mesh is not None or args.ground_z is not None:
        from .core.ground import FlatGround, read_mesh_ground
        ground = (read_mesh_ground(args.mesh, poses.georef) if args.mesh is not None
                  else FlatGround(float(args.ground_z) - poses.georef.origin[2]))
        settings = replace(settings, ground=ground)
    bars: dict[str, tqdm] = {}

    def progress(done, total, stage):
        bar = bars.get(stage)
        if bar is None:
            for other in bars.values():
                other.close()
            bar = bars[stage] = tqdm(total=total, desc=stage, unit="item", leave=False)
        bar.n = done
        bar.refresh()
        return True

    if args.cells is not None and not args.cells > 0:
        raise InputError(None, "--cells", f"{args.cells}: expected a cell side in metres, more than 0")
    if args.cells or args.ray:
        from .core.ground_cells import DEFAULT_CELL_M, locate_by_cells

        locate_cells = None
        if args.ray:
            from .cell_tasks import locate_cells_on_ray
            from .ray_cluster import connect

            cluster = connect(args.ray)
            print(f"locating on the Ray cluster at {cluster.address} ({cluster.cpus} CPUs)", file=sys.stderr)
            locate_cells = locate_cells_on_ray
        inventory = locate_by_cells(poses, args.images, detections, settings, args.cells or DEFAULT_CELL_M,
                                    locate_cells=locate_cells, progress=progress)
    else:
        inventory = locate_signs(poses, args.images, detections, settings, progress)
    for bar in bars.values():
        bar.close()
    inventory.write(args.out)
    low = sum("low_support" in s.quality for s in inventory.signs)
    print(f"{len(inventory.signs)} signs located ({low} low_support), {len(inventory.unlocated)} detections "
          f"unlocated -> {args.out}")
    return 0


BLOCK_HELP = "which block of a BlocksExchange file holding several: its index (from 0) or its name"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="roadsign",
        description="Find road signs in oblique aerial photos and embed CAD templates in city models.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("cameras", help="read a pose file in any supported format and print its cameras")
    p.add_argument("path", help="BlocksExchange / ContextScene / Metashape XML, a COLMAP model folder, "
                                "or an OpenSfM reconstruction.json")
    p.add_argument("--json", action="store_true", help="print the cameras as JSON (DESIGN.md schema)")
    p.add_argument("--photos", metavar="DIR", help="also check that every posed photo is in DIR")
    p.add_argument("--block", metavar="INDEX|NAME", help=BLOCK_HELP)
    p.set_defaults(func=_cameras)

    from .core.ground_cells import DEFAULT_CELL_M

    p = sub.add_parser("locate", help="2D detections -> 3D sign inventory (INV.json)")
    p.add_argument("--cameras", required=True, metavar="PATH", help="pose file, any supported format")
    p.add_argument("--images", required=True, metavar="DIR", help="the photos folder")
    p.add_argument("--detections", required=True, metavar="DET.json")
    p.add_argument("--block", metavar="INDEX|NAME", help=BLOCK_HELP)
    p.add_argument("--out", required=True, metavar="INV.json")
    p.add_argument("--mesh", metavar="TILES", help="city mesh: an OBJ tile folder (Data/Tile_*/*.obj + "
                                                   "metadata.xml) or a 3D Tiles tileset (tileset.json or its folder)")
    p.add_argument("--ground-z", type=float, metavar="Z", help="flat ground height in CRS units, if no mesh")
    p.add_argument("--paper", action="store_true",
                   help="the paper's plain method (ratio test only, box centre of the points, z = ax + by + c)")
    p.add_argument("--cells", type=float, metavar="SIDE_M",
                   help="locate square ground cells of this side one at a time (a city's photos split by space; "
                        f"the same inventory; with --ray, cells of {DEFAULT_CELL_M:.0f} m unless given)")
    from . import ray_cluster
    ray_cluster.add_arguments(p, "locate the ground cells as tasks;")
    from . import batch
    batch.add_style_argument(p)
    p.set_defaults(func=_locate)

    p = sub.add_parser("embed", help="detect, locate and place the signs into a .blend (bpy module), "
                                     "as batch.py does under blender -b")
    batch.add_arguments(p)
    p.set_defaults(func=batch.run)

    p = sub.add_parser("export", help="the signs placed in a .blend, as they stand, to GeoJSON or CSV "
                                      "(project CRS; bpy module)")
    from .blender import export_inventory
    export_inventory.add_arguments(p)
    p.set_defaults(func=export_inventory.run)

    # Subcommands whose arguments and run() live in a module of ``training``.
    for name, module, help_text in (
            ("train", "train", "train a detector variant (the paper's schedule by default)"),
            ("synth-data", "data.synthesis", "data synthesis: paste rendered CAD signs on scene backgrounds"),
            ("evaluate", "evaluation", "VOC all-point AP@0.5 per class and mAP of detections (JSON)"),
            ("ablation", "ablation", "the paper's Table 2 on our data: train and score every row"),
            ("evaluate-scenes", "heldout", "a checkpoint's AP on held-out synthetic scenes (rendered, cached)"),
            ("mine-negatives", "hard_negatives", "a detector's strongest false detections on training data, "
                                                 "for --data hard:NEG.json")):
        _optional_arguments(f"training.{module}", sub.add_parser(name, help=help_text))
    _optional_arguments(f"{__package__}.detector.inference",
                        sub.add_parser("detect", help="run the detector over whole photos, tiled, into DET.json"))

    p = sub.add_parser("bench", help="benchmarks: each prints a table and writes JSON")
    benches = p.add_subparsers(dest="bench", required=True, metavar="BENCHMARK")
    for name, module, help_text in (
            ("localization", "localization", "localisation accuracy and speed on a synthetic scene's truth"),
            ("placement", "placement", "placing signs in Blender: time and .blend growth"),
            ("review-crops", "review_crops", "a click in the review list: main-thread time until its photo crops show"),
            ("detector", "detector_speed", "tiles per second of each detector variant against the stock model"),
            ("ground", "ground", "the ground under signs over 1,000 OBJ tiles: read where asked against all at once"),
            ("e2e", "e2e", "Detect & Embed with the real detector on a synthetic scene, against its truth"),
            ("scale", "scale", "detection by one process against a local Ray cluster of 1 and 2 workers: photos "
                               "per second, peak memory per worker, Ray's overhead per photo"),
            ("replace", "replace", "the cut under placed signs: share of the melted signs removed, of other faces "
                                   "removed, render and city-scale cost of the modifier"),
            ("generalise", "generalisation", "detectors on a held-out city in every sign style: AP with "
                                             "bootstrap intervals, false detections on sign-free renders")):
        _optional_arguments(f"training.bench.{module}", benches.add_parser(name, help=help_text))

    for name, module, help_text in (
            ("demo", "demo", "the main job end to end on the synthetic demo city: before / after renders, "
                             "out.blend, inventory, errors against the truth"),
            ("synth-scene", "synth_city", "render a synthetic oblique city with ground truth")):
        _optional_arguments(f"training.{module}", sub.add_parser(name, help=help_text))
    return parser


def _optional_arguments(module_name: str, parser: argparse.ArgumentParser) -> None:
    """Let ``module_name`` (a part of ``training``, or the detector runtime) define a
    subcommand's arguments and run it.

    The training package is not shipped inside the Blender extension, and the detector runtime
    needs torch: where either is missing the subcommand exists but says what is.
    """
    import importlib

    try:
        module = importlib.import_module(module_name)
    except ImportError as e:
        missing = str(e)

        def unavailable(args):
            raise InputError(None, args.command, f"not available in this installation ({missing})")

        parser.set_defaults(func=unavailable)
        return
    module.add_arguments(parser)
    parser.set_defaults(func=module.run)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except InputError as e:
        print(f"roadsign {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"roadsign {args.command}: cancelled", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
