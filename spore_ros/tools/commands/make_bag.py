"""`spore make-bag`: write generated YCB-Video-like frames (with ground truth) to an MCAP bag."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from spore_core.frame import label_ids
from spore_ros.tools.commands import add_sequence_arguments, non_negative_int, positive_int

HELP = "write generated YCB-Video-like frames with ground truth to an MCAP bag (spore replay's input)"

#: first stamp of generated bags (2023-11-14T22:13:20Z): a realistic epoch time, not 0, so that tools that
#: treat 0 as "unset" behave
BASE_STAMP_NS = 1_700_000_000 * 1_000_000_000
FRAME_PERIOD_NS = 100_000_000  # 10 Hz


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path("bags/demo.mcap"), help="output .mcap file")
    parser.add_argument("--frames", type=positive_int, default=4, help="number of frames (>= 1)")
    parser.add_argument("--seed", type=non_negative_int, default=0, help="scene generator seed")
    parser.add_argument("--max-objects", type=positive_int, default=6, help="at most this many objects per frame")
    add_sequence_arguments(
        parser,
        "a tracking sequence: a camera orbiting one settled scene at 15 Hz, masks and "
        "initial poses only every --detect-every-th frame (default --out bags/sequence.mcap)",
        detect_every=6,
        event="remove",
    )
    parser.add_argument("--scale", type=float, default=0.5, help="--sequence: image scale (0.5 = 320 x 240)")


def make_frames(n_frames: int, seed: int, max_objects: int = 6) -> list:
    """Generated frames with increasing stamps, poses restricted to the ids present in each mask."""
    from spore_core.objects.ycbv_models import ycbv_registry
    from spore_core.synthesis.scene_gen import generate_frames

    frames = generate_frames(ycbv_registry(), n_frames, seed, n_objects=(3, max(3, max_objects)))
    for i, f in enumerate(frames):
        f.stamp_ns = BASE_STAMP_NS + i * FRAME_PERIOD_NS
        present = set(label_ids(f.labels).tolist())
        keep = np.array([int(o) in present for o in f.object_ids])
        if not keep.all():  # an object whose pixels all vanished would make the mask and the poses disagree
            f.object_ids, f.init_poses = f.object_ids[keep], f.init_poses[keep]
            f.gt_poses = None if f.gt_poses is None else f.gt_poses[keep]
            f.visib_fract = None if f.visib_fract is None else f.visib_fract[keep]
        f.meta = {"scene_id": f"generated-{seed}", "image_id": i, "init_source": f.meta.get("init_source", "")}
    return frames


def make_sequence(args: argparse.Namespace) -> tuple[list, dict[str, str]]:
    """The frames of ``--sequence`` (spore_core.synthesis.sequence) and the bag metadata naming its event."""
    from spore_core.objects.ycbv_models import ycbv_registry
    from spore_core.synthesis.sequence import SequenceConfig, generate_sequence

    cfg = SequenceConfig(
        n_frames=args.frames,
        detect_every=args.detect_every,
        event=args.event,
        scale=args.scale,
        n_objects=(3, max(3, args.max_objects)),
    )
    seq = generate_sequence(ycbv_registry(), args.seed, cfg, base_stamp_ns=BASE_STAMP_NS)
    extra = {
        "sequence": "true",
        "rate_hz": str(seq.rate_hz),
        "detect_every": str(args.detect_every),
        "event": seq.event,
        "event_frame": str(seq.event_frame),
        "event_id": str(seq.event_id),
    }
    return seq.frames, extra


def run(args: argparse.Namespace) -> int:
    from spore_ros.tools.bag_io import BagError
    from spore_ros.tools.bag_writer import write_frames

    if args.frames < 1 or (args.sequence and args.frames < 2):
        print(f"spore make-bag: --frames must be >= {2 if args.sequence else 1}, got {args.frames}", file=sys.stderr)
        return 2
    extra: dict[str, str] = {}
    if args.sequence:
        if args.out == Path("bags/demo.mcap"):
            args.out = Path("bags/sequence.mcap")
        frames, extra = make_sequence(args)
    else:
        frames = make_frames(args.frames, args.seed, args.max_objects)
    init_source = frames[0].meta.get("init_source") or "generated"
    generator = "spore_core.synthesis.sequence" if args.sequence else "spore_core.synthesis.scene_gen"
    try:
        n = write_frames(
            args.out,
            frames,
            dataset="ycbv-generated",
            scene=f"generated-{args.seed}",
            init_source=init_source,
            generator=f"{generator} seed={args.seed}",
            extra_metadata=extra,
        )
    except BagError as err:
        print(f"spore make-bag: {err}", file=sys.stderr)
        return 1
    size_mb = args.out.stat().st_size / 1e6
    ids = sorted({int(i) for f in frames for i in f.object_ids})
    print(
        f"wrote {n} frames ({sum(len(f.object_ids) for f in frames)} objects, ids {ids}) to {args.out} "
        f"({size_mb:.2f} MB)"
    )
    return 0
