"""`spore demo`: replay the bundled YCB-Video-like bag through the refiner and print what happened.

This is what `make demo` runs. It uses the learned backend with its ICP polish (``spore_icp``, the most accurate
in bench/results/refine.json) when shipped weights are present, ICP otherwise,
and writes the refined bag (inputs + every output topic, viewable in Foxglove) to ``out/demo_refined.mcap``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from spore_core.refine.backends import BACKEND_NAMES

HELP = "replay the bundled demo bag through the refiner (learned backend + ICP polish if weights ship, else ICP)"

REPO_BAG = Path(__file__).resolve().parents[3] / "bags" / "demo.mcap"


def _default_backend() -> str:
    import spore_core

    # the path spore_core.agent.refiner.DEFAULT_WEIGHTS names, without importing torch for the check
    weights = Path(spore_core.__file__).resolve().parent / "agent" / "weights" / "spore_default.safetensors"
    return "spore_icp" if weights.is_file() else "icp"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--bag", type=Path, default=REPO_BAG, help="input bag (default: bags/demo.mcap)")
    parser.add_argument("--out", type=Path, default=Path("out/demo_refined.mcap"), help="output bag")
    parser.add_argument(
        "--backend",
        choices=BACKEND_NAMES,
        default=None,
        help="refinement backend (default: spore_icp when the weights ship, else icp)",
    )


def run(args: argparse.Namespace) -> int:
    from spore_ros.tools.commands import replay

    backend = args.backend or _default_backend()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    print(f"spore demo: replaying {args.bag} with backend '{backend}' -> {args.out}")
    replay_args = argparse.ArgumentParser()
    replay.add_arguments(replay_args)  # every replay option at its default but these
    rc = replay.run(
        replay_args.parse_args([str(args.bag), "--out", str(args.out), "--backend", backend, "--device", "cpu"])
    )
    if rc == 0:
        print(f"spore demo: open {args.out} in Foxglove to see depth, masks, refined poses and plausibility markers")
    return rc
