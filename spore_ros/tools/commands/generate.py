"""`spore generate`: synthetic YCB-Video-like scenes written in the BOP layout, plus PoseCNN-like init poses.

Output: ``DIR/<scene_id:06d>/`` per scene (see :mod:`spore_core.datasets.bop_io`) and ``DIR/init_posecnn-like.csv``, the
initial poses of every frame as a BOP results CSV (``spore eval`` and the refiners read it as their input).
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

HELP = "generate synthetic table scenes (pybullet-settled, rendered, noisy) in BOP layout with init poses"

INIT_CSV = "init_posecnn-like.csv"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True, help="output folder (BOP scenes go in DIR/<scene_id>)")
    parser.add_argument("--scenes", type=int, default=1, help="number of scenes (>= 1)")
    parser.add_argument("--seed", type=int, default=0, help="seed: same seed -> identical scenes")
    parser.add_argument("--objects", choices=("ycbv", "random", "mixed"), default="ycbv", help="object set")
    parser.add_argument("--frames-per-scene", type=int, default=1,
                        help="camera views of each settled scene (>= 1)")
    parser.add_argument("--no-noise", action="store_true", help="clean depth and masks (init poses still noisy)")
    parser.add_argument("--first-scene-id", type=int, default=0, help="id of the first scene folder")
    parser.add_argument("--sequence", action="store_true",
                        help="each scene a tracking sequence: a camera orbiting it at 15 Hz for --frames-per-scene "
                             "frames, init poses only every --detect-every-th frame (spore_core.synthesis.sequence)")
    parser.add_argument("--detect-every", type=int, default=10, help="--sequence: detector frames every N-th frame")
    parser.add_argument("--event", choices=("none", "move", "remove"), default="none",
                        help="--sequence: one object moved or removed mid-sequence")


def _sequence(registry, args: argparse.Namespace, k: int) -> list:
    """Scene ``k`` as a tracking sequence (seed (seed, k)); its event is printed."""
    from spore_core.synthesis.sequence import SequenceConfig, generate_sequence

    if args.frames_per_scene < 2:
        raise ValueError("--sequence needs --frames-per-scene >= 2")
    cfg = SequenceConfig(n_frames=args.frames_per_scene, detect_every=args.detect_every, event=args.event,
                         noise=not args.no_noise)
    seq = generate_sequence(registry, int(args.seed) * 1000 + k, cfg)
    if seq.event != "none":
        print(f"scene {k}: object {seq.event_id} {seq.event}d at frame {seq.event_frame}")
    return seq.frames


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from spore_core.datasets.bop_io import write_bop_results_csv, write_bop_scene
    from spore_core.synthesis.scene_gen import generate_scene_frames, registry_for

    if args.scenes < 1 or args.frames_per_scene < 1:
        print("error: --scenes and --frames-per-scene must be >= 1")
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    registry = registry_for(args.objects, seed=args.seed)
    csv_path = args.out / INIT_CSV
    n_frames = n_objects = 0
    for k in tqdm(range(args.scenes), desc="scenes", unit="scene"):
        scene_id = args.first_scene_id + k
        if args.sequence:
            frames = _sequence(registry, args, k)
        else:
            rng = np.random.default_rng([int(args.seed), k])  # child seed (seed, k): scene k alone reproduces it
            frames = generate_scene_frames(registry, rng, n_views=args.frames_per_scene, noise=not args.no_noise)
        write_bop_scene(args.out / f"{scene_id:06d}", frames)
        write_bop_results_csv(csv_path, [(i, f.object_ids, f.init_poses) for i, f in enumerate(frames)
                                         if f.meta.get("detection", True)], scene_id, append=k > 0)
        n_frames += len(frames)
        n_objects += sum(len(f.object_ids) for f in frames)
    print(f"wrote {args.scenes} scene(s), {n_frames} frame(s), {n_objects} object instance(s) "
          f"({args.objects} objects, seed {args.seed}) to {args.out}/<scene_id:06d>/ and init poses to {csv_path}")
    return 0
