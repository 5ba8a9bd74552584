"""Tune the voxel size of the ICP clouds on the VALIDATION split, for the ICP baseline and the polish of spore_icp.

    python bench/tune_voxel.py [--frames 15] [--seed 7] [--voxels 0.0025,0.003,0.004,0.005]
                               [--out bench/results/tune_voxel.json]

The observed target of every object (and the visible source) is thinned on a voxel grid before ICP
(``IcpSettings.voxel_m``, ``RefineParams.polish_voxel_m``). Thinner clouds make the target preparation (outlier
removal, normals) and every nearest-neighbour search cheaper; too thin and the plane covariances lose the surface.
Both backends get the same sweep on frames of a seed the benchmark does not use (bench/refine.py: 2022), so the
ICP baseline is offered every speed-up the polish takes. Columns: ADD / AD AUC, AD recall at 0.02 d, and the process
CPU time per frame (all threads; the wall time is also given but depends on the machine's load).
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

BENCH = Path(__file__).resolve().parent
sys.path.insert(0, str(BENCH))
import refine as bench_refine  # noqa: E402  (bench/refine.py: frames, evaluation, machine string)

from spore_core.metrics import YCBV_AD_SYMMETRIC_IDS  # noqa: E402
from tune_icp import VALIDATION_SEED  # noqa: E402  (the split bench/tune_icp.py tunes the ICP baseline on)

#: backend -> the name of its voxel setting (IcpSettings / RefineParams)
VOXEL_SETTING = {"icp": "voxel_m", "spore_icp": "polish_voxel_m"}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=15)
    parser.add_argument("--seed", type=int, default=VALIDATION_SEED)
    parser.add_argument("--voxels", default="0.0025,0.003,0.004,0.005")
    parser.add_argument("--backends", default="icp,spore_icp")
    parser.add_argument("--out", type=Path, default=BENCH / "results" / "tune_voxel.json")
    args = parser.parse_args(argv)
    if args.seed == bench_refine.DEFAULT_SEED:
        parser.error(f"--seed {args.seed} is the benchmark's held-out seed; tune on another split")
    voxels = [float(v) for v in args.voxels.split(",")]
    backends = [b.strip() for b in args.backends.split(",")]
    registry, frames = bench_refine.benchmark_frames("ycbv", args.frames, args.seed)
    rows = []
    for name in backends:
        for voxel in voxels:
            refiner = bench_refine.backend(name, **{VOXEL_SETTING[name]: voxel})()
            c0 = time.process_time()
            row = bench_refine.evaluate_method(refiner, frames, registry, YCBV_AD_SYMMETRIC_IDS, plausibility=False)
            row = {"backend": name, "voxel_m": voxel, **row,
                   "cpu_ms_per_frame": 1e3 * (time.process_time() - c0) / len(frames), "load": os.getloadavg()[0]}
            rows.append(row)
            print(f"{name:10s} voxel {voxel:.4f}: ADD {row['add_auc']:.2f} AD {row['ad_auc']:.2f} "
                  f"r0.02d {row['ad_recall_002d']:.1f} cpu {row['cpu_ms_per_frame']:.0f} ms "
                  f"wall {row['ms_per_frame']:.0f} ms (load {row['load']:.1f})", flush=True)
    result = {"machine": bench_refine.machine_description(), "seed": args.seed, "frames": len(frames),
              "objects": int(sum(len(f.object_ids) for f in frames)), "rows": rows}
    bench_refine.write_result(args.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
