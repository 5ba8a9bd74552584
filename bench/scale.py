"""Benchmark `spore eval --ray`: 8 small bags evaluated serially and as Ray tasks on this machine, same run.

    nice -n 10 python bench/scale.py [--bags 8] [--frames 5] [--backend icp_p2pl] [--cpus 2] [--repeats 2]

Generated bags (`spore make-bag` frames, seeds 1..N) are evaluated with :func:`spore_ros.tools.evaluation.evaluate_bags`
serially (torch's default threads, and one thread as each Ray worker has) and with ``ray=RayTarget("local")``
(one task per bag), alternating, ``--repeats`` times each. Ray's wall
time is given with and without the runtime start (``ray.init``, once per run of the tool); the first Ray pass also
pays the workers' imports (torch, Open3D). Checks that the Ray report equals the serial one but for timings.
Prints a table, writes bench/results/scale.json with the machine and its load (``os.getloadavg``).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script from a source checkout
    sys.path.insert(0, str(ROOT))
os.environ.setdefault("RAY_DISABLE_USAGE_STATS", "1")

from bench.results_io import write_result  # noqa: E402

DEFAULT_OUT = ROOT / "bench" / "results" / "scale.json"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bags", type=int, default=8)
    ap.add_argument("--frames", type=int, default=5, help="frames per bag")
    ap.add_argument("--backend", default="icp_p2pl")
    ap.add_argument("--cpus", type=int, default=os.cpu_count() or 2, help="CPUs of the local Ray runtime")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = ap.parse_args(argv)

    from spore_core.distributed import LOCAL_OBJECT_STORE_MB, RayTarget
    from spore_core.objects.ycbv_models import ycbv_registry
    from spore_ros.tools.bag_writer import write_frames
    from spore_ros.tools.commands.make_bag import make_frames
    from spore_ros.tools.eval_report import report
    from spore_ros.tools.evaluation import evaluate_bags, without_timings

    registry = ycbv_registry()
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        bags = []
        for s in range(1, args.bags + 1):
            bags.append(Path(tmp) / f"b{s}.mcap")
            write_frames(
                bags[-1],
                make_frames(args.frames, s),
                dataset="ycbv-generated",
                scene=f"generated-{s}",
                init_source="generated",
            )
        import ray

        t = time.perf_counter()
        ray.init(
            address="local",
            num_cpus=args.cpus,
            include_dashboard=False,
            object_store_memory=LOCAL_OBJECT_STORE_MB << 20,
            log_to_driver=False,
        )
        ray_init_s = time.perf_counter() - t
        target = RayTarget("local", num_cpus=args.cpus)
        import torch

        threads = torch.get_num_threads()
        walls: dict[str, list[float]] = {"serial": [], "serial_1thread": [], "ray": []}
        reports: dict[str, dict] = {}
        try:
            for _ in range(args.repeats):
                for mode in walls:
                    # serial_1thread: torch on one thread, as each Ray worker runs (OMP_NUM_THREADS=1)
                    torch.set_num_threads(1 if mode == "serial_1thread" else threads)
                    t = time.perf_counter()
                    run = evaluate_bags(
                        bags, registry, args.backend, keep_frames=0, ray=target if mode == "ray" else None
                    )
                    walls[mode].append(time.perf_counter() - t)
                    reports[mode] = report(run, registry)
        finally:
            torch.set_num_threads(threads)
            ray.shutdown()
    load_after = os.getloadavg()
    n_frames = reports["serial"]["frames"]
    serial = statistics.median(walls["serial"])
    serial_1t = statistics.median(walls["serial_1thread"])
    ray_warm = statistics.median(walls["ray"][1:] or walls["ray"])
    ray_cold = walls["ray"][0] + ray_init_s
    ms_frame = {n: m["latency_ms"]["total"]["mean"] for n, m in reports["serial"]["methods"].items()}
    rows = {
        f"serial (torch {threads} threads)": {"wall_s": serial, "speedup": 1.0, "vs_1thread": serial_1t / serial},
        "serial (torch 1 thread)": {"wall_s": serial_1t, "speedup": serial / serial_1t, "vs_1thread": 1.0},
        "ray (workers warm)": {"wall_s": ray_warm, "speedup": serial / ray_warm, "vs_1thread": serial_1t / ray_warm},
        "ray (cold: ray.init + worker imports)": {
            "wall_s": ray_cold,
            "speedup": serial / ray_cold,
            "vs_1thread": serial_1t / ray_cold,
        },
    }
    equal = all(without_timings(reports[m]) == without_timings(reports["serial"]) for m in reports)
    print(
        f"eval of {args.bags} bags x {args.frames} frames ({n_frames} frames), backend {args.backend}, "
        f"{os.cpu_count()} cores, load {load_before[0]:.2f} -> {load_after[0]:.2f}"
    )
    print(f"{'mode':<40} {'wall s':>8} {'s/frame':>8} {'speed-up':>9} {'vs 1 thr':>9}")
    for name, r in rows.items():
        print(
            f"{name:<40} {r['wall_s']:8.2f} {r['wall_s'] / n_frames:8.3f} {r['speedup']:8.2f}x {r['vs_1thread']:8.2f}x"
        )
    print(
        f"ray.init {ray_init_s:.2f} s; per-frame pipeline ms (serial): "
        + ", ".join(f"{n} {v:.1f}" for n, v in ms_frame.items())
        + f"; reports equal but timings: {equal}"
    )
    out = {
        "bags": args.bags,
        "frames_per_bag": args.frames,
        "frames": n_frames,
        "backend": args.backend,
        "ray_cpus": args.cpus,
        "repeats": args.repeats,
        "walls_s": walls,
        "ray_init_s": ray_init_s,
        "rows": rows,
        "ms_per_frame_serial": ms_frame,
        "reports_equal_except_timings": equal,
        "load_average_before": load_before,
        "load_average_after": load_after,
    }
    write_result(args.out, out, __file__, argv)
    return 0 if equal else 1


if __name__ == "__main__":
    sys.exit(main())
