"""Benchmark scene plausibility and rendering-based scoring on generated frames.

    python bench/plausibility.py [--frames N] [--seed S] [--objects-per-frame 6] [--candidates 10] [--out FILE]

On N generated frames of 6 objects (generated at run time from ``--seed``), measures:
- time per frame of plane RANSAC + surface distance + classification of the ground-truth poses;
- time per frame of scoring C candidates x M objects (the ground truth and C - 1 perturbations alternating a
  2 cm shift and a 10 degree turn about the centroid), observed normals included, and the share of objects whose
  ground truth scores higher than every perturbation;
- plausible rates (fitted plane) of the initial, ICP and ground-truth poses, and of the ground truth against
  the true table plane.
Prints a table and writes JSON (default ``bench/results/plausibility.json``). ``ms_*`` times are wall-clock on
this machine and depend on its load, which is recorded; ``cpu_ms_*`` are the process CPU time (all threads,
``time.process_time``) of the same calls, which a shared machine inflates much less.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script from a source checkout
    sys.path.insert(0, str(ROOT))

from bench.results_io import write_result  # noqa: E402
from spore_core.assessment.plausibility import evaluate_poses  # noqa: E402
from spore_core.assessment.scoring import observe, score_candidates  # noqa: E402
from spore_core.geometry import axis_angle_to_matrix  # noqa: E402
from spore_core.objects.ycbv_models import ycbv_registry  # noqa: E402
from spore_core.refine.backends import load_backend_settings, make_backend  # noqa: E402
from spore_core.scene.plane import fit_plane, plane_from_param  # noqa: E402
from spore_core.synthesis.scene_gen import generate_frames  # noqa: E402

DEFAULT_OUT = ROOT / "bench" / "results" / "plausibility.json"


def perturbations(models, poses: np.ndarray, rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, M, 4, 4): even rows shift each object 2 cm in a random direction, odd rows turn it 10 deg about a
    random axis through its centroid."""
    out = np.repeat(poses[None], n, axis=0)
    for c in range(n):
        for j, (m, T) in enumerate(zip(models, poses)):
            if c % 2 == 0:
                d = rng.normal(size=3)
                out[c, j, :3, 3] += 0.02 * d / np.linalg.norm(d)
            else:
                R = axis_angle_to_matrix(rng.normal(size=3), np.deg2rad(10.0))
                ctr = T[:3, :3] @ m.centroid + T[:3, 3]
                out[c, j, :3, :3] = R @ T[:3, :3]
                out[c, j, :3, 3] = R @ (T[:3, 3] - ctr) + ctr
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=50)
    ap.add_argument("--seed", type=int, default=2022)
    ap.add_argument("--objects-per-frame", type=int, default=6)
    ap.add_argument("--candidates", type=int, default=10)
    ap.add_argument("--no-icp", action="store_true", help="skip the ICP row (faster)")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = ap.parse_args(argv)
    if args.frames < 1 or args.candidates < 2 or args.objects_per_frame < 1:
        ap.error("need --frames >= 1, --candidates >= 2, --objects-per-frame >= 1")

    reg = ycbv_registry()
    t0 = time.perf_counter()
    n = args.objects_per_frame
    frames = generate_frames(reg, args.frames, args.seed, n_objects=(n, n))
    gen_s = time.perf_counter() - t0
    icp = (
        None
        if args.no_icp
        else make_backend("icp", reg, settings=load_backend_settings(ROOT / "config" / "backends.yaml")["icp"])
    )
    rng = np.random.default_rng(args.seed)

    counts = {k: [0, 0] for k in ("gt", "gt_true_plane", "init", "icp")}
    statuses: dict[str, int] = {}
    ms_plaus, ms_score, ms_normals, wins, n_obj = [], [], [], 0, 0
    cpu_plaus, cpu_score, cpu_normals = [], [], []  # process CPU time (all threads): robust to a shared machine
    plane_err_deg, plane_err_mm, plane_ok = [], [], 0
    # warm-up (k-d trees, ray-casting scenes are built once per model)
    for f in frames[:1]:
        models = [reg[int(i)] for i in f.object_ids]
        evaluate_poses(models, f.gt_poses, fit_plane(f.depth, f.K, f.labels))
        score_candidates(f, models, f.gt_poses[None])
    for f in frames:
        models = [reg[int(i)] for i in f.object_ids]
        t, c = time.perf_counter(), time.process_time()
        fit = fit_plane(f.depth, f.K, f.labels, seed=0)
        fp = evaluate_poses(models, f.gt_poses, fit)
        ms_plaus.append(1e3 * (time.perf_counter() - t))
        cpu_plaus.append(1e3 * (time.process_time() - c))
        true = f.meta["plane_cam"]
        plane_ok += fit.ok
        plane_err_deg.append(float(np.degrees(np.arccos(np.clip(fit.plane[:3] @ true[:3], -1, 1)))))
        plane_err_mm.append(1e3 * abs(fit.plane[3] - true[3]))
        rows = {
            "gt": fp,
            "gt_true_plane": evaluate_poses(models, f.gt_poses, plane_from_param(true[:3], true[3])),
            "init": evaluate_poses(models, f.init_poses, fit),
        }
        if icp is not None:
            rows["icp"] = evaluate_poses(models, icp.refine(f, reg).poses, fit)
        for k, r in rows.items():
            counts[k][0] += r.n_plausible
            counts[k][1] += len(r)
        for o in fp:
            statuses[o.status] = statuses.get(o.status, 0) + 1

        cands = np.concatenate([f.gt_poses[None], perturbations(models, f.gt_poses, rng, args.candidates - 1)])
        t, c = time.perf_counter(), time.process_time()
        obs = observe(f)
        t_n, c_n = time.perf_counter(), time.process_time()
        s = score_candidates(obs, models, cands)
        ms_score.append(1e3 * (time.perf_counter() - t))
        cpu_score.append(1e3 * (time.process_time() - c))
        ms_normals.append(1e3 * (t_n - t))
        cpu_normals.append(1e3 * (c_n - c))
        wins += int(np.sum(np.all(s[0][None] > s[1:], axis=0)))
        n_obj += len(models)

    def rate(k: str) -> float | None:
        return counts[k][0] / counts[k][1] if counts[k][1] else None

    result = {
        "frames": args.frames,
        "seed": args.seed,
        "objects": n_obj,
        "candidates": args.candidates,
        "gt_plausible_rate": rate("gt"),
        "gt_true_plane_plausible_rate": rate("gt_true_plane"),
        "init_plausible_rate": rate("init"),
        "icp_plausible_rate": rate("icp"),
        "gt_score_wins_rate": wins / n_obj,
        "gt_status_counts": statuses,
        "ms_plausibility_per_frame": float(np.mean(ms_plaus)),
        "ms_plausibility_per_frame_median": float(np.median(ms_plaus)),
        "ms_scoring_per_frame": float(np.mean(ms_score)),
        "ms_scoring_per_frame_median": float(np.median(ms_score)),
        "ms_observed_normals_per_frame": float(np.mean(ms_normals)),
        "cpu_ms_plausibility_per_frame": float(np.mean(cpu_plaus)),
        "cpu_ms_plausibility_per_frame_median": float(np.median(cpu_plaus)),
        "cpu_ms_scoring_per_frame": float(np.mean(cpu_score)),
        "cpu_ms_scoring_per_frame_median": float(np.median(cpu_score)),
        "cpu_ms_observed_normals_per_frame": float(np.mean(cpu_normals)),
        "target_ms_plausibility_per_frame": 20.0,
        "target_ms_scoring_per_frame": 40.0,
        "plane_ok_rate": plane_ok / args.frames,
        "plane_error_deg_max": float(np.max(plane_err_deg)),
        "plane_error_mm_max": float(np.max(plane_err_mm)),
        "generation_s": gen_s,
        "cpu_count": os.cpu_count(),
        "load_average_1min": os.getloadavg()[0],
    }
    print(f"{'quantity':38s} value")
    for k, v in result.items():
        if isinstance(v, float):
            print(f"{k:38s} {v:.3f}")
        else:
            print(f"{k:38s} {v}")
    write_result(args.out, result, __file__, argv)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
