"""Tune the ICP baseline on a VALIDATION split and write config/icp.yaml.

    python bench/tune_icp.py [--frames 20] [--seed 7] [--fracs 0.02,0.05,...] [--out config/icp.yaml]

Sweeps the correspondence threshold (fraction of the model diameter), whole-model vs visible-surface source and
the estimator on frames generated with a seed different from the benchmark's (bench/refine.py uses 2022), picks
the setting with the best ADD AUC, writes it with the sweep table to ``--out`` (read by
``IcpRefiner.from_config()``) and prints the table and the line to paste into spore_core/icp.py's constants.
"""
from __future__ import annotations

import argparse
import itertools
import sys
import time
from pathlib import Path

import yaml

BENCH = Path(__file__).resolve().parent
sys.path.insert(0, str(BENCH))
import refine as bench_refine  # noqa: E402  (bench/refine.py: frames, evaluation, machine string)

from spore_core.icp import ESTIMATORS, TUNED_ITERATIONS, IcpRefiner  # noqa: E402
from spore_core.metrics import YCBV_AD_SYMMETRIC_IDS  # noqa: E402

DEFAULT_FRACS = (0.02, 0.05, 0.1, 0.15, 0.2, 0.3, 0.5)
VALIDATION_SEED = 7


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--seed", type=int, default=VALIDATION_SEED)
    parser.add_argument("--objects", default="ycbv")
    parser.add_argument("--fracs", default=",".join(map(str, DEFAULT_FRACS)))
    parser.add_argument("--estimators", default=",".join(ESTIMATORS))
    parser.add_argument("--iterations", type=int, default=TUNED_ITERATIONS)
    parser.add_argument("--out", type=Path, default=BENCH.parent / "config" / "icp.yaml")
    args = parser.parse_args(argv)
    if args.seed == bench_refine.DEFAULT_SEED:
        parser.error(f"--seed {args.seed} is the benchmark's held-out seed; tune on another split")
    fracs = [float(f) for f in args.fracs.split(",")]
    estimators = [e.strip() for e in args.estimators.split(",")]

    registry, frames = bench_refine.benchmark_frames(args.objects, args.frames, args.seed)
    n_obj = sum(len(f.object_ids) for f in frames)
    sym_ids = YCBV_AD_SYMMETRIC_IDS if args.objects == "ycbv" else None
    print(f"validation: {len(frames)} frames, {n_obj} objects ({args.objects}, seed {args.seed})")
    init = bench_refine.evaluate_method(bench_refine.InitRefiner(), frames, registry, sym_ids, plausibility=False)
    print(f"init: ADD AUC {init['add_auc']:.1f}, AD AUC {init['ad_auc']:.1f}, ADI AUC {init['adi_auc']:.1f}")

    sweep = []
    for est, vis, frac in itertools.product(estimators, (True, False), fracs):
        t0 = time.perf_counter()
        refiner = IcpRefiner(frac, args.iterations, vis, estimator=est)
        row = bench_refine.evaluate_method(refiner, frames, registry, sym_ids, plausibility=False)
        entry = {"estimator": est, "visible_only": vis, "threshold_frac": frac,
                 **{k: round(float(row[k]), 2) for k in ("add_auc", "ad_auc", "adi_auc", "ms_per_object")}}
        sweep.append(entry)
        print(f"  {est:15s} visible_only={vis!s:5s} frac={frac:<5} ADD {entry['add_auc']:5.1f} "
              f"AD {entry['ad_auc']:5.1f} ADI {entry['adi_auc']:5.1f}  ({time.perf_counter() - t0:.0f} s)")
    best = max(sweep, key=lambda e: e["add_auc"])
    per_estimator = {
        est: {k: b[k] for k in ("threshold_frac", "visible_only", "add_auc")}
        for est in estimators
        for b in [max((e for e in sweep if e["estimator"] == est), key=lambda e: e["add_auc"])]
    }

    lines = ["| estimator | visible_only | threshold_frac | ADD AUC | AD AUC | ADI AUC | ms/object |", "|---" * 7 + "|"]
    lines += [f"| {e['estimator']} | {e['visible_only']} | {e['threshold_frac']} | {e['add_auc']:.1f} | "
              f"{e['ad_auc']:.1f} | {e['adi_auc']:.1f} | {e['ms_per_object']:.1f} |" for e in sweep]
    print("\n".join(lines))
    config = {
        "threshold_frac": best["threshold_frac"],
        "iterations": args.iterations,
        "visible_only": best["visible_only"],
        "estimator": best["estimator"],
        "per_estimator": per_estimator,
        "validation": {"objects": args.objects, "seed": args.seed, "frames": len(frames), "n_objects": n_obj,
                       "init_add_auc": round(float(init["add_auc"]), 2), "machine": bench_refine.machine_description()},
        "sweep": sweep,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    header = "# ICP baseline settings, written by bench/tune_icp.py (best ADD AUC on the validation split).\n"
    args.out.write_text(header + yaml.safe_dump(config, sort_keys=False))
    print(f"best: {best}\nwrote {args.out}")
    print("paste into spore_core/icp.py:\n"
          f"TUNED_THRESHOLD_FRAC = {best['threshold_frac']}\nTUNED_ITERATIONS = {args.iterations}\n"
          f"TUNED_VISIBLE_ONLY = {best['visible_only']}\nTUNED_ESTIMATOR = {best['estimator']!r}\n"
          "TUNED_PER_ESTIMATOR = "
          + repr({e: {k: v[k] for k in ("threshold_frac", "visible_only")} for e, v in per_estimator.items()}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
