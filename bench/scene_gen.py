"""Time synthetic frame generation (settling, rendering, noise) and write bench/results/scene_gen.json.

    python bench/scene_gen.py [--frames 10] [--seed 2022] [--objects ycbv] [--threads 1]

One-off costs (building the registry, collision shapes and ray-casting scenes) are timed separately from the
per-frame cost; the per-frame table splits physics settling from rendering + noise.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from results_io import write_result  # bench/results_io.py, beside this script

BENCH = Path(__file__).resolve().parent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--seed", type=int, default=2022)
    ap.add_argument("--objects", default="ycbv", choices=("ycbv", "random", "mixed"))
    ap.add_argument("--threads", type=int, default=1, help="Open3D ray-casting threads (0 = all cores)")
    args = ap.parse_args()

    from spore_core.scene import render
    from spore_core.synthesis import scene_gen
    from spore_core.synthesis.collision import collision_parts

    render.DEFAULT_NTHREADS = args.threads  # benchmark on the stated core count
    t0 = time.perf_counter()
    reg = scene_gen.registry_for(args.objects, seed=args.seed)
    for i in reg:
        collision_parts(reg[i])
        render.raycaster_for(reg[i])
    setup_s = time.perf_counter() - t0
    rows = []
    for i in range(args.frames):
        rng = np.random.default_rng([args.seed, i])
        srng = np.random.default_rng(int(rng.integers(0, 2**63 - 1)))
        ids = [int(x) for x in srng.choice(list(reg), size=int(srng.integers(3, 9)), replace=False)]
        t = time.perf_counter()
        scene = scene_gen.settle_objects([reg[k] for k in ids], srng)
        t_settle = time.perf_counter() - t
        t = time.perf_counter()
        f = scene_gen.render_view(scene, scene_gen.sample_camera(srng, (0.5, 1.3), (20.0, 70.0)), srng)
        t_render = time.perf_counter() - t
        t = time.perf_counter()
        scene_gen.generate_frame(reg, np.random.default_rng([args.seed, i]))
        t_full = time.perf_counter() - t
        rows.append(
            {
                "frame": i,
                "objects": len(scene.models),
                "annotated": len(f.object_ids),
                "settle_s": t_settle,
                "render_noise_s": t_render,
                "generate_frame_s": t_full,
            }
        )
    print(f"setup (registry + collision shapes + ray casters): {setup_s:.2f} s")
    print(f"{'frame':>5} {'objects':>7} {'annot':>5} {'settle s':>9} {'render s':>9} {'frame s':>8}")
    for r in rows:
        print(
            f"{r['frame']:>5} {r['objects']:>7} {r['annotated']:>5} {r['settle_s']:>9.3f} "
            f"{r['render_noise_s']:>9.3f} {r['generate_frame_s']:>8.3f}"
        )
    full = np.array([r["generate_frame_s"] for r in rows])
    print(f"generate_frame: mean {full.mean():.3f} s, median {np.median(full):.3f} s, max {full.max():.3f} s")
    result = {
        "objects": args.objects,
        "seed": args.seed,
        "threads": args.threads,
        "setup_s": setup_s,
        "mean_frame_s": float(full.mean()),
        "median_frame_s": float(np.median(full)),
        "rows": rows,
    }
    write_result(BENCH / "results" / "scene_gen.json", result, __file__)


if __name__ == "__main__":
    main()
