"""`spore convert ycbv|bop SRC --out DIR`: dataset recordings to MCAP bags (one per scene, resumable).

See :mod:`spore_ros.tools.convert` for the bag contents, the manifest and how initial poses are chosen.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from spore_ros.tools.commands import add_ray_arguments, non_negative_int, positive_int, ray_target

HELP = "convert YCB-Video (original layout) or BOP scenes to MCAP bags, one per scene, resumable"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("format", choices=("ycbv", "bop"), help="source layout")
    parser.add_argument(
        "src",
        type=Path,
        help="ycbv: the data/ folder (<seq>/<frame>-depth.png or flat); bop: a scene folder or a "
        "split folder of scenes (e.g. ycbv/test)",
    )
    parser.add_argument("--out", type=Path, required=True, help="output folder (<scene>.mcap + manifest.json)")
    parser.add_argument(
        "--objects",
        default="ycbv",
        help="object registry (ids and models for perturbed inits): 'ycbv' (stand-ins), a YCB-V "
        "models/ folder, a BOP models folder or a .yaml (default ycbv)",
    )
    parser.add_argument(
        "--posecnn",
        type=Path,
        default=None,
        help="ycbv: PoseCNN results folder (.mat per frame, e.g. results_PoseCNN_RSS2018)",
    )
    parser.add_argument(
        "--keyframes",
        type=Path,
        default=None,
        help="ycbv: keyframe list (<seq>/<frame> per line, e.g. image_sets/keyframe.txt): only "
        "these frames, and PoseCNN results numbered by its lines",
    )
    parser.add_argument("--results", type=Path, default=None, help="BOP results CSV with the initial poses")
    parser.add_argument(
        "--missing-init",
        choices=("keep", "skip", "error"),
        default="keep",
        help="an object the results (--posecnn / --results) have no pose for: keep it in its "
        "frame as clutter (default: its mask pixels labelled 32768 + id, an obstacle the "
        "refiner does not refine and eval does not score), skip it (dropped from its frame, "
        "its mask pixels made background) or stop with an error; counted in the manifest",
    )
    parser.add_argument(
        "--min-score",
        type=float,
        default=None,
        help="ignore results instances scoring below this (of several instances of an object the "
        "highest-scoring one is kept)",
    )
    parser.add_argument(
        "--seed",
        type=non_negative_int,
        default=0,
        help="seed of the PoseCNN-like perturbation of ground truth (when no results are given)",
    )
    parser.add_argument(
        "--max-frames-per-bag",
        type=positive_int,
        default=None,
        help="split longer scenes into <scene>_part<k>.mcap (default 200; bounds memory)",
    )
    parser.add_argument("--skip-bad", action="store_true", help="skip and count bad frames instead of stopping")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_ray_arguments(parser, "bag (part of a scene)")


def _usage_error(args: argparse.Namespace) -> str | None:
    """Why the options cannot be used (exit 2): ycbv-only options with bop, a manifest that is an input file."""
    from spore_ros.tools.convert_manifest import MANIFEST
    from spore_ros.tools.output_paths import OutputPathError, refuse_input

    if args.format == "bop" and (args.posecnn or args.keyframes):
        return "--posecnn and --keyframes apply to the ycbv layout only"
    try:  # the manifest may not replace an input file
        refuse_input(args.out / MANIFEST, [args.keyframes, args.results], what="output")
    except OutputPathError as err:
        return str(err)
    return None


def run(args: argparse.Namespace) -> int:
    from spore_core.distributed import DistributedError
    from spore_core.objects.model_io import load_registry
    from spore_ros.tools.bag_io import BagError
    from spore_ros.tools.bop_convert import convert_bop
    from spore_ros.tools.convert_report import ConvertError
    from spore_ros.tools.output_paths import OutputPathError
    from spore_ros.tools.ycbv_convert import convert_ycbv

    if (why := _usage_error(args)) is not None:
        print(f"spore convert: {why}", file=sys.stderr)
        return 2
    from spore_core.datasets.pose_files import MAX_ROTATION_DEVIATION
    from spore_ros.tools.convert import MAX_FRAMES_PER_BAG

    per_bag = MAX_FRAMES_PER_BAG if args.max_frames_per_bag is None else args.max_frames_per_bag
    try:
        registry = load_registry(args.objects)
    except ValueError as err:
        print(f"spore convert: --objects {args.objects}: {err}", file=sys.stderr)
        return 2
    ok, ray = ray_target("convert", args)
    if not ok:
        return 2
    try:
        common = dict(
            registry=registry,
            results_csv=args.results,
            seed=args.seed,
            skip_bad=args.skip_bad,
            progress=not args.no_progress,
            max_frames_per_bag=per_bag,
            missing_init=args.missing_init,
            min_score=args.min_score,
            ray=ray,
        )
        if args.format == "ycbv":
            rep = convert_ycbv(args.src, args.out, posecnn_dir=args.posecnn, keyframes=args.keyframes, **common)
        else:
            rep = convert_bop(args.src, args.out, **common)
    except OutputPathError as err:  # a name from the data that would leave --out
        print(f"spore convert: {err}", file=sys.stderr)
        return 2
    except (ConvertError, BagError, DistributedError, ValueError, OSError) as err:
        print(f"spore convert: {err}", file=sys.stderr)
        return 1
    for s in rep.scenes:
        state = "already complete" if s.resumed else ("written" if s.bag else "nothing to write")
        extra = f", {len(s.skipped)} skipped" if s.skipped else ""
        extra += f", {s.dropped_objects} unseen objects dropped" if s.dropped_objects else ""
        kept = "kept as clutter" if args.missing_init == "keep" else "dropped"
        extra += f", {s.objects_without_init} objects without initial pose {kept}" if s.objects_without_init else ""
        extra += f", {s.rejected_estimates} results rows dropped at reading" if s.rejected_estimates else ""
        print(f"  {s.name}: {s.frames} frames{extra} ({state}) {s.bag}")
        for msg in s.skipped[:5]:
            print(f"    skipped: {msg}")
    print(
        f"{rep.frames} frames in {len(rep.scenes)} bag(s) ({rep.resumed} already done), {rep.skipped} skipped; "
        f"largest rotation deviation from SO(3) {rep.rotation_deviation:.2g} (projected; tolerance "
        f"{MAX_ROTATION_DEVIATION:g}); manifest {rep.manifest}"
    )
    return 0
