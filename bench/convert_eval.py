"""Benchmark dataset conversion and evaluation from bags: seconds per frame and bag size per frame.

    python bench/convert_eval.py [--frames N] [--seed S] [--backend icp] [--out FILE]

Generated frames (640 x 480, from ``--seed``) are written in the YCB-Video layout and in BOP format in a
temporary folder, then converted (`spore_ros.tools.convert`, read-back verification included) and evaluated
(`spore_ros.tools.evaluation`, "init" and ``--backend``). Prints a table, writes JSON (default
bench/results/convert_eval.json).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script from a source checkout
    sys.path.insert(0, str(ROOT))

from bench.results_io import write_result  # noqa: E402

DEFAULT_OUT = ROOT / "bench" / "results" / "convert_eval.json"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=6)
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--backend", default="icp", choices=("icp", "spore", "init"))
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = ap.parse_args(argv)

    from spore_core.datasets.bop_io import write_bop_scene
    from spore_core.datasets.ycbv_io import write_posecnn_result, write_ycbv_frame
    from spore_core.objects.ycbv_models import ycbv_registry
    from spore_core.synthesis.scene_gen import generate_frames
    from spore_ros.tools.bop_convert import convert_bop
    from spore_ros.tools.eval_report import report
    from spore_ros.tools.evaluation import evaluate_bags
    from spore_ros.tools.ycbv_convert import convert_ycbv

    registry = ycbv_registry()
    frames = generate_frames(registry, args.frames, args.seed)
    rows: dict[str, dict[str, float]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        for i, f in enumerate(frames):
            write_ycbv_frame(root / "data" / "0001", f"{i + 1:06d}", f)
            write_posecnn_result(root / "posecnn" / "0001" / f"{i + 1:06d}.mat", f.object_ids, f.init_poses)
        write_bop_scene(root / "bop" / "000001", frames)
        for name, convert in (
            (
                "ycbv (posecnn)",
                lambda: convert_ycbv(
                    root / "data", root / "out_y", registry=registry, posecnn_dir=root / "posecnn", progress=False
                ),
            ),
            ("bop (perturbed)", lambda: convert_bop(root / "bop", root / "out_b", registry=registry, progress=False)),
        ):
            t = time.perf_counter()
            rep = convert()
            dt = time.perf_counter() - t
            size = sum(Path(s.bag).stat().st_size for s in rep.scenes if s.bag)
            rows[name] = {"frames": rep.frames, "s_per_frame": dt / rep.frames, "mb_per_frame": size / 1e6 / rep.frames}
        t = time.perf_counter()
        run = evaluate_bags(sorted((root / "out_y").glob("*.mcap")), registry, args.backend)
        eval_s = time.perf_counter() - t
        ev = report(run, registry)
    print(f"{'conversion':<18} {'frames':>6} {'s/frame':>8} {'MB/frame':>9}")
    for name, r in rows.items():
        print(f"{name:<18} {r['frames']:6d} {r['s_per_frame']:8.3f} {r['mb_per_frame']:9.2f}")
    print(f"\n{'eval method':<12} {'ADD':>6} {'AD':>6} {'ADI':>6} {'ms/frame':>9}")
    for name, m in ev["methods"].items():
        print(
            f"{name:<12} {m['add_auc']:6.1f} {m['ad_auc']:6.1f} {m['adi_auc']:6.1f} "
            f"{m['latency_ms']['total']['mean']:9.1f}"
        )
    print(f"eval wall time {eval_s:.1f} s for {ev['frames']} frames x {len(ev['methods'])} methods")
    out = {
        "frames": args.frames,
        "seed": args.seed,
        "backend": args.backend,
        "conversion": rows,
        "eval_wall_s": eval_s,
        "eval": {
            n: {k: m[k] for k in ("add_auc", "ad_auc", "adi_auc", "latency_ms")} for n, m in ev["methods"].items()
        },
    }
    write_result(args.out, out, __file__, argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
