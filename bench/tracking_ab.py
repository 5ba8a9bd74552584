"""Two tracking settings side by side on the same messages, frame by frame, alternating which goes first.

    nice -n 10 python bench/tracking_ab.py --base '{"polish": {"normals_margin_px": 48}}' [--variant '{...}']
        [--sequences N] [--seed S] [--out FILE]

This machine's speed swings by up to 2x within minutes, so two runs of ``bench/tracking.py`` one after the other
cannot resolve a 10 % change. Here both arms run the ``track`` method of ``bench/tracking.py`` (its sequences,
messages, ADD AUC and loss figures) in one process: every frame goes through both arms' pipelines, in alternating
order, so both see the same phases of the machine. An arm is the node's defaults changed by a JSON object:

- ``"params"``: node parameter values (``{"tracking.polish_iterations": 2}``);
- ``"polish"``: :class:`spore_core.agent.refiner.RefineParams` fields of the backend between detections (what
  ``spore_ros.pipeline.TRACKING_POLISH`` sets: ``{"polish_target_stride": 1}``);
- ``"tracker"``: :class:`spore_core.tracking.state.TrackingParams` fields (``{"mask_stride": 3}``).

Writes ``{"arms": {"base": {...}, "variant": {...}}, "ratio_ms_mean": ..., "ratio_ms_median": ...}``: per arm its
settings, ADD AUC over all frames and per sequence, the loss figures of ``bench/tracking.py`` ("loss"), and the
pipeline's ms per tracked frame (mean, median); the ratios are variant / base.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script from a source checkout
    sys.path.insert(0, str(ROOT))

from bench.tracking import LossTally, add_errors, make_pipeline_for, report, sequence_messages, step  # noqa: E402
from spore_core.metrics import auc  # noqa: E402
from spore_core.synthesis.sequence import EVENTS, SequenceConfig, generate_sequence  # noqa: E402

DEFAULT_OUT = ROOT / "bench" / "results" / "tracking_ab.json"
ARM_KEYS = ("params", "polish", "tracker")


def make_arm(registry, spec: dict, backend: str):
    """The ``track`` pipeline of ``bench/tracking.py`` with ``spec`` ({"params", "polish", "tracker"}) applied."""
    unknown = set(spec) - set(ARM_KEYS)
    if unknown:
        raise ValueError(f"unknown arm keys {sorted(unknown)}; expected {ARM_KEYS}")
    pipe = make_pipeline_for(
        registry, backend, True, "", **{k.replace(".", "__"): v for k, v in spec.get("params", {}).items()}
    )
    if spec.get("polish"):
        pipe.stage.tracking_refiner.params = replace(pipe.stage.tracking_refiner.params, **spec["polish"])
    if spec.get("tracker"):
        pipe.stage.tracker.params = replace(pipe.stage.tracker.params, **spec["tracker"])
    return pipe


def run(
    registry,
    types,
    arms: dict[str, dict],
    sequences: int,
    seed: int,
    backend: str,
    frames: int = 30,
    detect_every: int = 10,
    objects: int = 6,
    log=print,
) -> dict:
    """Both arms over ``sequences`` generated sequences (``bench/tracking.py``'s, of ``frames`` frames with
    detections every ``detect_every``-th, ``objects`` objects) in lockstep -> the result dict of the module
    docstring."""
    pipes = {name: make_arm(registry, spec, backend) for name, spec in arms.items()}
    names = list(pipes)
    errors = {n: [] for n in names}
    ms = {n: [] for n in names}
    losses = {n: LossTally() for n in names}
    t0 = time.perf_counter()
    for k in range(sequences):
        cfg = SequenceConfig(
            n_frames=frames, detect_every=detect_every, event=EVENTS[k % 3], n_objects=(objects, objects)
        )
        seq = generate_sequence(registry, seed + k, cfg)
        msgs = sequence_messages(seq, types)
        runs = {n: {"frames": []} for n in names}
        held = {n: {} for n in names}
        for p in pipes.values():
            p.reset()
        for j, m in enumerate(msgs):
            for n in names if (j + k) % 2 == 0 else names[::-1]:
                runs[n]["frames"].append(step(pipes[n], m, held[n]))
        for n in names:
            errors[n].append(add_errors(seq, runs[n], registry))
            ms[n] += [pf["ms"] for pf in runs[n]["frames"] if not pf["detection"] and pf["ok"]]
            losses[n].add(seq, runs[n], registry)
        log(
            f"seq {k} ({seq.event}): "
            + "  ".join(f"{n} {auc(errors[n][-1]):5.1f}" for n in names)
            + f" [{time.perf_counter() - t0:.0f} s]"
        )
    out = {"arms": {}}
    for n in names:
        out["arms"][n] = {
            "settings": arms[n],
            "add_auc": auc(np.concatenate(errors[n])),
            "add_auc_per_sequence": [auc(e) for e in errors[n]],
            "loss": losses[n].figures(),
            "ms_per_tracked_frame": float(np.mean(ms[n])),
            "ms_per_tracked_frame_p50": float(np.median(ms[n])),
        }
    a, b = (out["arms"][n] for n in names)
    out["ratio_ms_mean"] = b["ms_per_tracked_frame"] / a["ms_per_tracked_frame"]
    out["ratio_ms_median"] = b["ms_per_tracked_frame_p50"] / a["ms_per_tracked_frame_p50"]
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", type=json.loads, default={}, help="JSON arm: the node's defaults changed by it")
    ap.add_argument("--variant", type=json.loads, default={}, help="JSON arm compared with --base")
    ap.add_argument("--sequences", type=int, default=6, help="sequences (a third each: none, move, remove)")
    ap.add_argument("--seed", type=int, default=1600)
    ap.add_argument("--backend", default="spore_icp")
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = ap.parse_args(argv)
    if args.base == args.variant:
        ap.error("--base and --variant are the same setting")

    import torch

    torch.set_num_threads(args.threads)
    from msg_bridge.types import rosbags_types
    from spore_core.objects.ycbv_models import ycbv_registry

    result = run(
        ycbv_registry(),
        rosbags_types(),
        {"base": args.base, "variant": args.variant},
        args.sequences,
        args.seed,
        args.backend,
    )
    result["settings"] = {
        "sequences": args.sequences,
        "seed": args.seed,
        "backend": args.backend,
        "threads": args.threads,
    }
    report(result, args.out, __file__, argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
