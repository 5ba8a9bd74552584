"""Latency of the learned refiner per frame, and where the time goes.

    python bench/latency.py [--frames 5] [--objects 6] [--iterations 10] [--n-points N] [--threads 2]
                            [--device cpu] [--weights PATH] [--out bench/results/latency.json]

Generated frames with exactly ``--objects`` YCB-V stand-ins; each frame is refined once to warm up, then
``--repeats`` timed times. Reports the mean per stage of :func:`spore_core.agent.refiner.refine` (observed normals,
plane, target extraction, policy forward passes, surface distance, scoring, ICP polish, plausibility) plus the
network alone (one batched forward of all objects, per iteration), as a table and as JSON.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from spore_core.agent.refiner import RefineParams, default_policy, refine  # noqa: E402

TARGET_MS = 250.0  # issue 4: 6 objects x 10 iterations with scoring and plausibility on these 2 CPU cores


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--objects", type=int, default=6)
    parser.add_argument("--iterations", type=int, default=10)
    parser.add_argument("--n-points", type=int, default=None, help="points per cloud (default: the weights')")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--weights", default=None, help="safetensors checkpoint (default: the shipped one)")
    parser.add_argument("--seed", type=int, default=77)
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "latency.json")
    args = parser.parse_args(argv)
    if args.frames < 1 or args.repeats < 1 or args.objects < 1:
        parser.error("--frames, --repeats and --objects must be >= 1")
    torch.set_num_threads(args.threads)

    from spore_core.synthesis.scene_gen import generate_frames, registry_for

    registry = registry_for("ycbv", 0)
    frames = generate_frames(registry, args.frames, args.seed, n_objects=(args.objects, args.objects))
    frames = [f for f in frames if len(f.object_ids) == args.objects] or frames
    dev = torch.device(args.device)
    policy = default_policy(dev, args.weights)
    params = RefineParams(iterations=args.iterations, n_points=args.n_points)
    n_points = args.n_points or policy.config.n_points

    stages: dict[str, list[float]] = {}
    totals = []
    for f in frames:
        refine(f, registry, params=params, policy=policy, device=dev)  # warm-up (ray-caster BVHs, allocator)
        for _ in range(args.repeats):
            r = refine(f, registry, params=params, policy=policy, device=dev)
            totals.append(r.timings_ms["total"])
            for k, v in r.timings_ms.items():
                stages.setdefault(k, []).append(v)
    # the network alone: one batched forward (source embedding + heads) for all objects, as per iteration
    with torch.inference_mode():
        x = torch.randn(args.objects, n_points, 7, device=dev)
        feat = policy.embed(x)
        for _ in range(3):
            policy.heads(policy.embed(x), feat)
        if dev.type == "cuda":
            torch.cuda.synchronize()
        t = time.perf_counter()
        reps = 20
        for _ in range(reps):
            policy.heads(policy.embed(x), feat)
        if dev.type == "cuda":
            torch.cuda.synchronize()
        net_ms = 1e3 * (time.perf_counter() - t) / reps

    mean = {k: float(np.mean(v)) for k, v in stages.items()}
    total = float(np.mean(totals))
    print(f"{len(frames)} frames x {args.repeats}, {args.objects} objects, {args.iterations} iterations, "
          f"{n_points} points, {args.threads} threads, device {dev}")
    print("| stage | ms / frame | share |")
    print("|---|---|---|")
    for k, v in sorted(mean.items(), key=lambda kv: -kv[1]):
        if k != "total":
            print(f"| {k} | {v:.1f} | {100 * v / total:.0f} % |")
    print(f"| **total** | **{total:.1f}** | target <= {TARGET_MS:.0f} ms |")
    print(f"network alone: {net_ms:.2f} ms per batched iteration ({net_ms / args.objects:.2f} ms per object-step)")
    from bench.refine import machine_description  # noqa: E402 - the shared machine line

    result = {
        "machine": machine_description(), "device": str(dev), "objects": args.objects,
        "iterations": args.iterations, "n_points": n_points, "threads": args.threads,
        "frames": len(frames), "repeats": args.repeats, "stages_ms": mean, "total_ms": total,
        "total_ms_per_frame_all": totals, "network_ms_per_iteration": net_ms, "target_ms": TARGET_MS,
        "policy": policy.config.to_dict(),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
