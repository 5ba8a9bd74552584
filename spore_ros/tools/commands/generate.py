"""`spore generate`: synthetic YCB-Video-like scenes written in the BOP layout, plus PoseCNN-like init poses.

Output: ``DIR/<scene_id:06d>/`` per scene (see :mod:`spore_core.datasets.bop_io`) and ``DIR/init_posecnn-like.csv``, the
initial poses of every frame as a BOP results CSV (``spore eval`` and the refiners read it as their input).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from spore_ros.tools.commands import (
    add_ray_arguments,
    add_sequence_arguments,
    non_negative_int,
    positive_int,
    ray_target,
)

HELP = "generate synthetic table scenes (pybullet-settled, rendered, noisy) in BOP layout with init poses"

INIT_CSV = "init_posecnn-like.csv"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True, help="output folder (BOP scenes go in DIR/<scene_id>)")
    parser.add_argument("--scenes", type=positive_int, default=1, help="number of scenes (>= 1)")
    parser.add_argument("--seed", type=non_negative_int, default=0, help="seed: same seed -> identical scenes")
    parser.add_argument("--objects", choices=("ycbv", "random", "mixed"), default="ycbv", help="object set")
    parser.add_argument(
        "--frames-per-scene", type=positive_int, default=1, help="camera views of each settled scene (>= 1)"
    )
    parser.add_argument("--no-noise", action="store_true", help="clean depth and masks (init poses still noisy)")
    parser.add_argument("--first-scene-id", type=non_negative_int, default=0, help="id of the first scene folder")
    add_sequence_arguments(
        parser,
        "each scene a tracking sequence: a camera orbiting it at 15 Hz for "
        "--frames-per-scene frames, init poses only every --detect-every-th frame",
        detect_every=10,
        event="none",
    )
    add_ray_arguments(parser, "scene")


@dataclass(frozen=True)
class SceneJob:
    """What every generated scene shares: the output folder, the object registry, the seed and the options
    (``sequence``: tracking sequences with detector frames every ``detect_every``-th frame and ``event``)."""

    out: Path
    registry: Any
    seed: int
    frames_per_scene: int
    noise: bool
    first_scene_id: int
    sequence: bool = False
    detect_every: int = 10
    event: str = "none"


def _scene_frames(job: SceneJob, k: int) -> list:
    """The frames of scene ``k``: views of one settled scene (child seed (seed, k)), or a tracking sequence (seed
    seed * 1000 + k; its event is printed)."""
    if job.sequence:
        from spore_core.synthesis.sequence import SequenceConfig, generate_sequence

        cfg = SequenceConfig(
            n_frames=job.frames_per_scene, detect_every=job.detect_every, event=job.event, noise=job.noise
        )
        seq = generate_sequence(job.registry, int(job.seed) * 1000 + k, cfg)
        if seq.event != "none":
            print(f"scene {k}: object {seq.event_id} {seq.event}d at frame {seq.event_frame}")
        return seq.frames
    from spore_core.synthesis.scene_gen import generate_scene_frames

    rng = np.random.default_rng([int(job.seed), k])  # child seed (seed, k): scene k alone reproduces it
    return generate_scene_frames(job.registry, rng, n_views=job.frames_per_scene, noise=job.noise)


def generate_scene(job: SceneJob, k: int) -> tuple[int, list[tuple[int, np.ndarray, np.ndarray]], int, int]:
    """Generate and write scene ``k`` (folder ``first_scene_id + k``); returns (scene id, its init-pose rows
    (image id, ids (M,), poses (M, 4, 4)) of the detector frames, frames, object instances). The unit of
    ``spore generate``, here or as a Ray task: scene ``k`` depends only on its seed, never on the worker or the
    order."""
    from spore_core.datasets.bop_io import write_bop_scene

    scene_id = job.first_scene_id + k
    frames = _scene_frames(job, k)
    write_bop_scene(job.out / f"{scene_id:06d}", frames)
    rows = [(i, f.object_ids, f.init_poses) for i, f in enumerate(frames) if f.meta.get("detection", True)]
    return scene_id, rows, len(frames), sum(len(f.object_ids) for f in frames)


def run(args: argparse.Namespace) -> int:
    import contextlib

    from tqdm import tqdm

    from spore_core.datasets.bop_io import write_bop_results_csv
    from spore_core.distributed import DistributedError, map_units
    from spore_core.synthesis.scene_gen import registry_for

    if args.scenes < 1 or args.frames_per_scene < 1:
        print("error: --scenes and --frames-per-scene must be >= 1")
        return 2
    if args.sequence and args.frames_per_scene < 2:
        print("error: --sequence needs --frames-per-scene >= 2")
        return 2
    ok, ray = ray_target("generate", args)
    if not ok:
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    job = SceneJob(
        args.out,
        registry_for(args.objects, seed=args.seed),
        args.seed,
        args.frames_per_scene,
        not args.no_noise,
        args.first_scene_id,
        args.sequence,
        args.detect_every,
        args.event,
    )
    csv_path = args.out / INIT_CSV
    n_frames = n_objects = 0
    try:
        with contextlib.closing(map_units(generate_scene, range(args.scenes), job, ray)) as scenes:
            for k, (scene_id, rows, frames, objects) in enumerate(
                tqdm(scenes, total=args.scenes, desc="scenes", unit="scene")
            ):
                write_bop_results_csv(csv_path, rows, scene_id, append=k > 0)  # in scene order, as one pass writes
                n_frames += frames
                n_objects += objects
    except DistributedError as err:
        print(f"spore generate: {err}", file=sys.stderr)
        return 1
    print(
        f"wrote {args.scenes} scene(s), {n_frames} frame(s), {n_objects} object instance(s) "
        f"({args.objects} objects, seed {args.seed}) to {args.out}/<scene_id:06d>/ and init poses to {csv_path}"
    )
    return 0
