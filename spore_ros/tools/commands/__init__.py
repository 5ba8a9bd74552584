"""The ``spore`` sub-commands (one module each) and what several of them share."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any


def add_pipeline_arguments(parser: argparse.ArgumentParser) -> None:
    """``--backend``, ``--hypotheses``, ``--params``, ``--device`` and ``--objects``: how a tool refines, as the
    node would."""
    from spore_core.refine.backends import BACKEND_NAMES

    parser.add_argument(
        "--backend",
        choices=BACKEND_NAMES,
        default=None,
        help="refinement backend (default: refiner.backend of --params, else the node's default)",
    )
    parser.add_argument(
        "--hypotheses",
        type=hypothesis_count,
        default=None,
        metavar="K",
        help="starting poses refined per object, as the node's refiner.hypotheses (default: that of "
        "--params, else 1); K >= 2 names the method <backend>_mh, as bench/refine.py's rows",
    )
    parser.add_argument(
        "--params",
        type=Path,
        default=None,
        help="ROS parameter file of the node, e.g. config/refiner.yaml (unknown names are errors)",
    )
    parser.add_argument("--device", default=None, help="torch device of the learned backends (default cpu)")
    parser.add_argument(
        "--objects",
        default="ycbv",
        help="object registry: 'ycbv' (stand-ins), a YCB-V models/ folder, BOP models or .yaml",
    )


def hypothesis_count(text: str) -> int:
    """``--hypotheses K``: an integer in [1, MAX_HYPOTHESES] (:mod:`spore_core.refine.hypotheses`), else an
    argparse error naming the range."""
    from spore_core.refine.hypotheses import MAX_HYPOTHESES

    try:
        k = int(text)
    except ValueError:
        k = 0  # refused below, with the range
    if not 1 <= k <= MAX_HYPOTHESES:
        raise argparse.ArgumentTypeError(f"expected an integer in [1, {MAX_HYPOTHESES}], got {text!r}")
    return k


def _int_at_least(text: str, low: int) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= {low}, got {text!r}") from None
    if n < low:
        raise argparse.ArgumentTypeError(f"expected an integer >= {low}, got {text!r}")
    return n


def non_negative_int(text: str) -> int:
    """An argparse type: an integer >= 0 (counts where 0 means none or all), else an argparse error."""
    return _int_at_least(text, 0)


def positive_int(text: str) -> int:
    """An argparse type: an integer >= 1, else an argparse error."""
    return _int_at_least(text, 1)


#: ``--event`` choices: :data:`spore_core.synthesis.sequence.EVENTS` (not imported here: it loads pybullet)
SEQUENCE_EVENTS = ("none", "move", "remove")


def add_sequence_arguments(parser: argparse.ArgumentParser, what: str, detect_every: int, event: str) -> None:
    """``--sequence`` (help ``what``), ``--detect-every`` and ``--event``: tracking sequences
    (:mod:`spore_core.synthesis.sequence`) instead of independent frames."""
    parser.add_argument("--sequence", action="store_true", help=what)
    parser.add_argument(
        "--detect-every", type=positive_int, default=detect_every, help="--sequence: detector frames every N-th frame"
    )
    parser.add_argument(
        "--event", choices=SEQUENCE_EVENTS, default=event, help="--sequence: one object moved or removed mid-sequence"
    )


def tool_params(tool: str, args: argparse.Namespace) -> Any:
    """The node parameters of ``args`` (:func:`spore_ros.params.tool_params`), or None after printing why not."""
    from spore_ros.params import tool_params as read

    try:
        return read(args.params, args.backend, args.device, args.hypotheses)
    except (OSError, ValueError) as err:
        print(f"spore {tool}: cannot use --params {args.params}: {err}", file=sys.stderr)
        return None


def tool_registry(tool: str, args: argparse.Namespace) -> Any:
    """The object registry of ``--objects``, or None after printing why not."""
    from spore_core.objects.model_io import load_registry

    try:
        return load_registry(args.objects)
    except ValueError as err:
        print(f"spore {tool}: --objects {args.objects}: {err}", file=sys.stderr)
        return None


def add_ray_arguments(parser: argparse.ArgumentParser, unit: str) -> None:
    """``--ray [auto|local|ADDRESS]`` and ``--ray-cpus``: run the units of a tool (``unit``: "bag", "scene") as
    Ray tasks (:mod:`spore_core.distributed`); without ``--ray`` they run here, one after the other."""
    parser.add_argument(
        "--ray",
        nargs="?",
        const="auto",
        default=None,
        metavar="auto|local|ADDRESS",
        help=f"one Ray task per {unit}, merged in order (same output as without): 'auto' (the "
        "default of a bare --ray) joins the running cluster (ray start / RAY_ADDRESS) or starts "
        "one on this machine, 'local' starts one here, ADDRESS (host:6379) joins that cluster",
    )
    parser.add_argument(
        "--ray-cpus",
        type=positive_int,
        default=None,
        help="CPUs of a Ray runtime started here (default: all of this machine's)",
    )


def ray_target(tool: str, args: argparse.Namespace) -> Any:
    """(ok, the :class:`spore_core.distributed.RayTarget` of ``--ray`` or None); ok False after printing why."""
    from spore_core.distributed import RayTarget

    if args.ray is None:
        return True, None
    try:
        return True, RayTarget(address=args.ray, num_cpus=args.ray_cpus)
    except ValueError as err:
        print(f"spore {tool}: --ray {args.ray}: {err}", file=sys.stderr)
        return False, None
