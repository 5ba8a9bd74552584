"""`spore eval BAG... [--backend spore_icp|spore|icp|init]`: accuracy, plausibility and latency of a refiner on bags.

Prints ADD / AD / ADI AUC (YCB-Video toolbox style, class mean, and per class), AD recalls, plausibility
rates and latency for the initial poses and the backend; writes ``OUT/eval.json``, ``OUT/accuracy_curves.png``
and ``OUT/overlay_<k>.png`` (initial, refined and ground-truth poses over the depth of a few frames), and each
method's poses as a BOP results CSV, ``OUT/results_<method>.csv``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from spore_ros.tools.commands import (
    add_pipeline_arguments,
    add_ray_arguments,
    non_negative_int,
    ray_target,
    tool_params,
    tool_registry,
)

HELP = "evaluate a backend on MCAP bags: AUCs, AD recalls, plausibility, latency; JSON + PNG plots"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bags", type=Path, nargs="+", help=".mcap files, or folders of them (e.g. spore convert --out)")
    parser.add_argument("--out", type=Path, default=Path("out/eval"), help="folder for eval.json and PNGs")
    add_pipeline_arguments(parser)
    parser.add_argument("--max-frames", type=non_negative_int, default=0, help="stop after this many frames (0 = all)")
    parser.add_argument(
        "--overlays", type=non_negative_int, default=3, help="overlay images of the first N frames (0 = none)"
    )
    add_ray_arguments(parser, "bag")


def _bag_files(paths: list[Path]) -> list[Path]:
    out: list[Path] = []
    for p in paths:
        out.extend(sorted(p.glob("*.mcap")) if p.is_dir() else [p])
    return out


def run(args: argparse.Namespace) -> int:
    from spore_core.distributed import DistributedError
    from spore_core.refine.backends import BackendError
    from spore_ros.tools.bag_io import BagError
    from spore_ros.tools.eval_report import format_table, report
    from spore_ros.tools.evaluation import evaluate_bags
    from spore_ros.tools.output_paths import OutputPathError, refuse_input

    params = tool_params("eval", args)
    if params is None:
        return 2
    backend = params.backend
    bags = _bag_files(args.bags)
    if not bags:
        print(f"spore eval: no .mcap files in {[str(p) for p in args.bags]}", file=sys.stderr)
        return 2
    try:  # no output may be one of the bags read
        for name in ("eval.json", "accuracy_curves.png", "results_init.csv", f"results_{backend}.csv"):
            refuse_input(args.out / name, bags, what="output")
    except OutputPathError as err:
        print(f"spore eval: {err}", file=sys.stderr)
        return 2
    registry = tool_registry("eval", args)
    ok, ray = ray_target("eval", args)
    if registry is None or not ok:
        return 2
    try:
        result = evaluate_bags(bags, registry, params, max_frames=args.max_frames, keep_frames=args.overlays, ray=ray)
    except (BagError, BackendError, DistributedError, ValueError) as err:
        print(f"spore eval: {err}", file=sys.stderr)
        return 1
    except KeyError as err:
        print(f"spore eval: object id {err} is not in --objects {args.objects}", file=sys.stderr)
        return 1
    rep = report(result, registry)
    print(format_table(rep))
    rep["backend"] = backend
    rep["bag_errors"] = list(result.errors)
    try:
        json_path = _write_outputs(args, rep, result, registry)
    except OSError as err:  # an OutputError names the path and the reason; a bare OSError its file name
        print(f"spore eval: {err}", file=sys.stderr)
        return 1
    print(f"wrote {json_path} and {len(rep['plots'])} plot(s) to {args.out}")
    if result.errors:  # damaged bags: what was readable is in the report, but the run is not complete
        for msg in result.errors:
            print(f"spore eval: {msg}; the frames before the damage were evaluated", file=sys.stderr)
        return 1
    return 0


def _write_outputs(args: argparse.Namespace, rep: dict, result: Any, registry: Any) -> Path:
    """The plots, the BOP results CSVs and ``eval.json`` in ``--out`` (CSV and JSON atomically); returns the JSON's
    path."""
    import numpy as np

    from spore_ros.tools.eval_plots import plot_accuracy_curves, plot_pose_overlay
    from spore_ros.tools.eval_report import write_results_csv
    from spore_ros.tools.output_paths import OutputError, write_text_atomic

    if args.out.exists() and not args.out.is_dir():
        raise OutputError(f"--out {args.out}: cannot write: is not a directory")
    args.out.mkdir(parents=True, exist_ok=True)
    rep["plots"] = []
    errors = {n: r.all_errors() for n, r in result.methods.items()}
    if any(len(e.add) for e in errors.values()):
        rep["plots"].append(str(plot_accuracy_curves(errors, args.out / "accuracy_curves.png")))
    for k, frame in enumerate(result.frames[: args.overlays]):
        poses = {n: r.poses[k] for n, r in result.methods.items() if k in r.poses}
        if poses:
            title = f"{frame.meta.get('scene_id', '')} / {frame.meta.get('image_id', k)}"
            rep["plots"].append(
                str(plot_pose_overlay(frame, poses, registry, args.out / f"overlay_{k}.png", title=title))
            )
    rep["results_csv"] = {
        n: str(write_results_csv(r, args.out / f"results_{n}.csv")) for n, r in result.methods.items()
    }
    text = json.dumps(rep, indent=1, default=lambda o: o.item() if isinstance(o, np.generic) else str(o))
    return write_text_atomic(args.out / "eval.json", text)
