"""Tune the ICP baseline on a VALIDATION split; write the sweep to bench/results/tune_icp.json.

    python bench/tune_icp.py [--frames 15] [--seed 7] [--fracs 0.02,0.05,0.1] [--schedules "1;4,2,1;8,4,2,1"]
                             [--centroid 0,1] [--visible 1] [--out bench/results/tune_icp.json]

Sweeps the fine correspondence threshold (fraction of the model diameter) x the coarse-to-fine schedule
(multipliers of the fine threshold; "1" = a single threshold) x centroid initialisation x the estimator (and,
optionally, whole-model vs visible-surface source: the first sweep found the visible surface better for every
setting, so it is fixed by default) on frames generated with a seed different from the benchmark's
(bench/refine.py uses 2022). The total ICP iteration budget (``--iterations``, 30 as the paper) is the same for
every setting: a schedule splits it across its stages. Picks the setting with the best ADD AUC, writes it with the
sweep table to ``--out`` (its ``per_estimator`` section holds the best single-threshold setting of each estimator,
the paper's P2Pl-ICP row for point-to-plane) and prints the table and the ``icp`` / ``icp_p2pl`` sections to
paste into config/backends.yaml, the file every tool and the node read. "kept init" counts the objects a setting left
unrefined
(too few observed points, or no stage found correspondences / the fit drifted off all of them).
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
import refine as bench_refine  # noqa: E402  (bench/refine.py: frames, evaluation)
from results_io import write_result  # noqa: E402

from spore_core.frame import Frame  # noqa: E402
from spore_core.icp.refiner import IcpRefiner  # noqa: E402
from spore_core.icp.settings import ESTIMATORS, IcpSettings  # noqa: E402
from spore_core.metrics import YCBV_AD_SYMMETRIC_IDS  # noqa: E402
from spore_core.objects.registry import ObjectRegistry  # noqa: E402
from spore_core.refiner_api import RefineResult  # noqa: E402

DEFAULT_FRACS = (0.02, 0.05, 0.1)
DEFAULT_SCHEDULES = "1;4,2,1;8,4,2,1"
VALIDATION_SEED = 7


class _CountingRefiner:
    """Wraps an :class:`IcpRefiner`, counting the objects it passed through unrefined (any note)."""

    def __init__(self, inner: IcpRefiner) -> None:
        self.inner = inner
        self.kept_init = 0

    def refine(self, frame: Frame, registry: ObjectRegistry) -> RefineResult:
        result = self.inner.refine(frame, registry)
        self.kept_init += int((~result.refined_mask).sum())
        return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=15)
    parser.add_argument("--seed", type=int, default=VALIDATION_SEED)
    parser.add_argument("--objects", default="ycbv")
    parser.add_argument("--fracs", default=",".join(map(str, DEFAULT_FRACS)))
    parser.add_argument("--estimators", default=",".join(ESTIMATORS))
    parser.add_argument("--schedules", default=DEFAULT_SCHEDULES, help="';'-separated, each a ','-separated list")
    parser.add_argument("--centroid", default="0,1", help="centroid initialisation values to try (0/1)")
    parser.add_argument("--visible", default="1", help="visible_only values to try (0/1)")
    parser.add_argument("--iterations", type=int, default=IcpSettings().iterations, help="total per object, all stages")
    parser.add_argument("--out", type=Path, default=BENCH / "results" / "tune_icp.json")
    args = parser.parse_args(argv)
    if args.seed == bench_refine.DEFAULT_SEED:
        parser.error(f"--seed {args.seed} is the benchmark's held-out seed; tune on another split")
    fracs = [float(f) for f in args.fracs.split(",")]
    estimators = [e.strip() for e in args.estimators.split(",")]
    schedules = [tuple(float(m) for m in sch.split(",")) for sch in args.schedules.split(";")]
    centroids = [bool(int(c)) for c in args.centroid.split(",")]
    visibles = [bool(int(v)) for v in args.visible.split(",")]

    registry, frames = bench_refine.benchmark_frames(args.objects, args.frames, args.seed)
    n_obj = sum(len(f.object_ids) for f in frames)
    sym_ids = YCBV_AD_SYMMETRIC_IDS if args.objects == "ycbv" else None
    print(f"validation: {len(frames)} frames, {n_obj} objects ({args.objects}, seed {args.seed})")
    init = bench_refine.evaluate_method(bench_refine.METHODS["init"](), frames, registry, sym_ids, plausibility=False)[
        0
    ]
    print(f"init: ADD AUC {init['add_auc']:.1f}, AD AUC {init['ad_auc']:.1f}, ADI AUC {init['adi_auc']:.1f}")

    sweep = []
    for est, vis, frac, sch, cen in itertools.product(estimators, visibles, fracs, schedules, centroids):
        t0 = time.perf_counter()
        refiner = _CountingRefiner(
            IcpRefiner(
                threshold_frac=frac,
                iterations=args.iterations,
                visible_only=vis,
                estimator=est,
                schedule=sch,
                centroid_init=cen,
            )
        )
        row = bench_refine.evaluate_method(refiner, frames, registry, sym_ids, plausibility=False)[0]
        entry = {
            "estimator": est,
            "visible_only": vis,
            "threshold_frac": frac,
            "schedule": list(sch),
            "centroid_init": cen,
            **{k: round(float(row[k]), 2) for k in ("add_auc", "ad_auc", "adi_auc", "ms_per_object")},
            "kept_init": refiner.kept_init,
        }
        sweep.append(entry)
        print(
            f"  {est:15s} visible_only={vis!s:5s} frac={frac:<5} schedule={','.join(map(str, sch)):12s} "
            f"centroid={cen!s:5s} ADD {entry['add_auc']:5.1f} AD {entry['ad_auc']:5.1f} "
            f"ADI {entry['adi_auc']:5.1f} kept init {refiner.kept_init:3d} ({time.perf_counter() - t0:.0f} s)",
            flush=True,
        )
    best = max(sweep, key=lambda e: e["add_auc"])
    single = [e for e in sweep if e["schedule"] == [1.0] and not e["centroid_init"]]
    per_estimator = {
        est: {k: b[k] for k in ("threshold_frac", "visible_only", "add_auc")}
        for est in estimators
        for b in [max((e for e in single if e["estimator"] == est), key=lambda e: e["add_auc"])]
    }

    lines = [
        "| estimator | visible_only | threshold_frac | schedule | centroid_init | ADD AUC | AD AUC | ADI AUC "
        "| ms/object | kept init |",
        "|---" * 10 + "|",
    ]
    lines += [
        f"| {e['estimator']} | {e['visible_only']} | {e['threshold_frac']} | "
        f"{','.join(map(str, e['schedule']))} | {e['centroid_init']} | {e['add_auc']:.1f} | "
        f"{e['ad_auc']:.1f} | {e['adi_auc']:.1f} | {e['ms_per_object']:.1f} | {e['kept_init']} |"
        for e in sweep
    ]
    print("\n".join(lines))
    config = {
        "threshold_frac": best["threshold_frac"],
        "iterations": args.iterations,
        "visible_only": best["visible_only"],
        "estimator": best["estimator"],
        "schedule": list(best["schedule"]),  # a copy: a shared list would be a yaml anchor
        "centroid_init": best["centroid_init"],
        "per_estimator": per_estimator,
        "validation": {
            "objects": args.objects,
            "seed": args.seed,
            "frames": len(frames),
            "n_objects": n_obj,
            "init_add_auc": round(float(init["add_auc"]), 2),
            "iterations_total": args.iterations,
            "iterations_note": "split across the schedule stages",
        },
        "sweep": sweep,
    }
    write_result(args.out, config, __file__, argv)
    print(f"best: {best}")
    p2pl = per_estimator.get("point_to_plane")
    sections = {
        "icp": {
            k: config[k]
            for k in ("estimator", "threshold_frac", "schedule", "iterations", "visible_only", "centroid_init")
        }
    }
    if p2pl is not None:
        sections["icp_p2pl"] = {
            "estimator": "point_to_plane",
            "threshold_frac": p2pl["threshold_frac"],
            "schedule": [1.0],
            "iterations": args.iterations,
            "visible_only": p2pl["visible_only"],
            "centroid_init": False,
        }
    print("paste into config/backends.yaml:\n" + yaml.safe_dump(sections, sort_keys=False))
    return 0


if __name__ == "__main__":
    sys.exit(main())
