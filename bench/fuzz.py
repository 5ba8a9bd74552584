"""Fuzz RefinePipeline.process with >= 10 000 hypothesis-generated input sets; print the tally per reason.

Each case is the fuzzed frame (``tests.fuzz_strategies.fuzz_specs``), then a valid recovery frame, on a
long-lived pipeline per backend (as in the node: stamps are judged against the last accepted frame). Counted: reasons
of the fuzzed frames,
exceptions raised out of ``process`` or ``build_outputs`` (must be 0), ``internal_error`` results (must be 0)
and recovery frames not refined (must be 0). Exit status 1 when any of those is non-zero.

    .venv/bin/python bench/fuzz.py                      # 10 000 cases, bench/results/fuzz.json
    .venv/bin/python bench/fuzz.py --cases 200 --out /tmp/fuzz.json   # CI-sized profile
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.results_io import write_result  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=10_000, help="fuzzed input sets (default 10000)")
    ap.add_argument("--backends", default="init,icp", help="comma-separated backends, cycled over cases")
    ap.add_argument("--seed", type=int, default=0, help="hypothesis seed (same seed, same cases)")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "fuzz.json")
    ap.add_argument(
        "--max-minutes",
        type=float,
        default=0.0,
        help="stop early after this many minutes (0 = no limit); the JSON says how many cases ran",
    )
    args = ap.parse_args(argv)
    if args.cases < 1:
        ap.error("--cases must be >= 1")

    from hypothesis import HealthCheck, Phase, given, seed, settings

    from msg_bridge.contract import TOPIC_DIAGNOSTICS
    from msg_bridge.types import RCLPY_TYPES, rosbags_types
    from spore_core.objects.ycbv_models import ycbv_registry
    from spore_core.refine.backends import make_backend
    from spore_core.refiner_api import RejectReason
    from spore_ros.pipeline import PipelineParams, RefinePipeline, build_outputs
    from tests.fuzz_strategies import FuzzSpec, build_case, fuzz_specs, valid_specs

    logging.getLogger("spore_ros.pipeline").setLevel(logging.CRITICAL)  # 10k rejection warnings are the point
    registry = ycbv_registry()
    names = [b.strip() for b in args.backends.split(",") if b.strip()]
    pipes = {
        n: RefinePipeline(registry, make_backend(n, registry), PipelineParams(marker_mode="points")) for n in names
    }
    tally: dict[str, Counter] = {n: Counter() for n in names}
    by_field: dict[str, Counter] = {}
    failures: list[dict[str, str]] = []
    counters = Counter()
    last_ok = dict.fromkeys(names, 1000000000)  # stamp of the last frame each pipeline accepted
    for n, pipe in pipes.items():  # warm-up frame (plane fit and backend imports) and the first accepted stamp
        pipe.process(*build_case(FuzzSpec(), previous_stamp_ns=last_ok[n] - 100_000_000).messages())
    t0 = time.perf_counter()

    @seed(args.seed)
    @settings(
        max_examples=args.cases,
        deadline=None,
        database=None,
        phases=[Phase.generate],
        suppress_health_check=list(HealthCheck),
    )
    @given(spec=fuzz_specs(), good=valid_specs())
    def one(spec, good) -> None:
        if args.max_minutes and time.perf_counter() - t0 > 60.0 * args.max_minutes:
            counters["skipped_over_budget"] += 1
            return
        name = names[counters["cases"] % len(names)]
        pipe = pipes[name]
        counters["cases"] += 1
        if counters["cases"] % 1000 == 0:
            print(f"  {counters['cases']} cases, {time.perf_counter() - t0:.0f} s", flush=True)
        types = RCLPY_TYPES if spec.flavour == "rclpy" else rosbags_types()
        try:
            # long-lived pipeline as in the node: the previous case's recovery frame is this case's "last
            # accepted" frame, so stamps going backwards are judged against a real history
            case = build_case(spec, previous_stamp_ns=last_ok[name])
            res = pipe.process(*case.messages())
            out = build_outputs(res, types)
            reason = "ok" if res.ok else str(res.reason)
            if not (res.ok or isinstance(res.reason, RejectReason)):
                counters["unknown_reason"] += 1
            if TOPIC_DIAGNOSTICS not in out:
                counters["no_diagnostics"] += 1
            if case.refused:
                counters["refused_by_message_class"] += 1
            tally[name][reason] += 1
            broken = spec.broken() or ["none"]
            for b in broken:
                by_field.setdefault(b.split("=")[0], Counter())[reason] += 1
            if reason == "internal_error":
                failures.append({"spec": repr(spec), "detail": res.detail})
            if res.ok:
                last_ok[name] = case.stamp_ns
            recovery = build_case(good, previous_stamp_ns=max(last_ok[name], case.stamp_ns, 0))
            if pipe.process(*recovery.messages()).ok:
                last_ok[name] = recovery.stamp_ns
            else:
                counters["recovery_failed"] += 1
                failures.append({"spec": repr(spec), "detail": "recovery frame not refined"})
        except Exception as err:  # noqa: BLE001 - exactly what must never happen in the node
            counters["raised"] += 1
            failures.append({"spec": repr(spec), "detail": f"{type(err).__name__}: {err}"})

    one()
    wall = time.perf_counter() - t0
    reasons = sorted({r for c in tally.values() for r in c}, key=lambda r: (r != "ok", r))
    print(
        f"fuzz: {counters['cases']} cases, {wall:.1f} s ({wall / max(counters['cases'], 1) * 1000:.1f} ms/case), "
        f"seed {args.seed}"
    )
    print(f"{'reason':<22}" + "".join(f"{n:>10}" for n in names) + f"{'total':>10}")
    for r in reasons:
        row = [tally[n][r] for n in names]
        print(f"{r:<22}" + "".join(f"{v:>10}" for v in row) + f"{sum(row):>10}")
    bad = {k: counters[k] for k in ("raised", "recovery_failed", "unknown_reason", "no_diagnostics")}
    bad["internal_error"] = sum(tally[n]["internal_error"] for n in names)
    print("must be zero: " + ", ".join(f"{k} {v}" for k, v in bad.items()))
    print(f"corruptions the message class refused (rclpy field checks): {counters['refused_by_message_class']}")
    result = {
        "cases": counters["cases"],
        "cases_requested": args.cases,
        "seed": args.seed,
        "wall_s": round(wall, 2),
        "backends": names,
        "tally": {n: dict(tally[n]) for n in names},
        "by_broken_field": {k: dict(v) for k, v in sorted(by_field.items())},
        "must_be_zero": bad,
        "refused_by_message_class": counters["refused_by_message_class"],
        "failures": failures[:50],
    }
    write_result(args.out, result, __file__, argv)
    return 1 if any(bad.values()) else 0


if __name__ == "__main__":
    sys.exit(main())
