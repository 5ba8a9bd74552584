"""Tune one setting of the ICP clouds and schedule on the VALIDATION split, for the ICP baseline and the polish of
spore_icp alike.

    python bench/tune_polish.py --setting voxel [--values 0.0025,0.003,0.004,0.005] [--frames 15] [--seed 7]
                                [--backends icp,spore_icp] [--out bench/results/tune_voxel.json]

Settings (:data:`SETTINGS`: the field of ``IcpSettings`` for ``icp`` and of ``RefineParams`` for ``spore_icp``):

- ``voxel``: the observed target and the visible source are thinned on a voxel grid before ICP. Thinner clouds
  make the target preparation and every nearest-neighbour search cheaper; too thin and the plane covariances lose
  the surface.
- ``outlier_nb``: neighbours of the statistical outlier removal of the observed target (0 = none).
- ``iterations``: ICP iterations, split over the schedule's stages.

Every other setting is the one of ``config/backends.yaml``. Both backends get the same sweep on frames of a seed the
benchmark does not use (bench/refine.py: 2022), so the ICP baseline is offered every speed-up the polish takes.
Columns: ADD / AD AUC, AD recall at 0.02 d, the share of objects with AD > 0.1 d, and the process CPU time per
frame (all threads; the wall time is also given but depends on the machine's load).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

BENCH = Path(__file__).resolve().parent
sys.path.insert(0, str(BENCH))
import refine as bench_refine  # noqa: E402  (bench/refine.py: frames, evaluation)
from results_io import write_result  # noqa: E402
from tune_icp import VALIDATION_SEED  # noqa: E402  (the split bench/tune_icp.py tunes the ICP baseline on)

from spore_core.metrics import YCBV_AD_SYMMETRIC_IDS  # noqa: E402

#: setting -> (its type, backend -> the name of its field in IcpSettings / RefineParams)
SETTINGS = {
    "voxel": (float, {"icp": "voxel_m", "spore_icp": "polish_voxel_m"}),
    "outlier_nb": (int, {"icp": "outlier_nb", "spore_icp": "polish_outlier_nb"}),
    "iterations": (int, {"icp": "iterations", "spore_icp": "polish_iterations"}),
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--setting", choices=sorted(SETTINGS), required=True)
    parser.add_argument("--values", required=True, help="comma-separated values of the setting")
    parser.add_argument("--frames", type=int, default=15)
    parser.add_argument("--seed", type=int, default=VALIDATION_SEED)
    parser.add_argument("--backends", default="icp,spore_icp")
    parser.add_argument("--out", type=Path, help="default bench/results/tune_<setting>.json")
    args = parser.parse_args(argv)
    if args.seed == bench_refine.DEFAULT_SEED:
        parser.error(f"--seed {args.seed} is the benchmark's held-out seed; tune on another split")
    cast, fields = SETTINGS[args.setting]
    values = [cast(v) for v in args.values.split(",")]
    backends = [b.strip() for b in args.backends.split(",")]
    registry, frames = bench_refine.benchmark_frames("ycbv", args.frames, args.seed)
    rows = []
    for name in backends:
        for value in values:
            refiner = bench_refine.backend(name, **{fields[name]: value})()
            refiner.refine(frames[0], registry)  # warm-up (ray-caster BVHs, weights) outside the clock
            c0 = time.process_time()
            row = bench_refine.evaluate_method(refiner, frames, registry, YCBV_AD_SYMMETRIC_IDS, plausibility=False)[0]
            row = {
                "backend": name,
                fields[name]: value,
                **row,
                "cpu_ms_per_frame": 1e3 * (time.process_time() - c0) / len(frames),
                "load": os.getloadavg()[0],
            }
            rows.append(row)
            print(
                f"{name:10s} {fields[name]} {value}: ADD {row['add_auc']:.2f} AD {row['ad_auc']:.2f} "
                f"r0.02d {row['ad_recall_002d']:.1f} share>0.1d {row['share_ad_over_01d']:.1f} "
                f"cpu {row['cpu_ms_per_frame']:.0f} ms wall {row['ms_per_frame']:.0f} ms "
                f"(load {row['load']:.1f})",
                flush=True,
            )
    result = {
        "seed": args.seed,
        "frames": len(frames),
        "objects": int(sum(len(f.object_ids) for f in frames)),
        "setting": args.setting,
        "rows": rows,
    }
    write_result(args.out or BENCH / "results" / f"tune_{args.setting}.json", result, __file__, argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
