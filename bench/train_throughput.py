"""Training throughput: objects and gradient steps per minute, one scene at a time vs the batched environment.

    python bench/train_throughput.py [--scenes 64] [--env-batch 8,16,32] [--update-states 0,2] [--repeats 2]
        [--profile] [--widths 64 128 256 --head-hidden 256 128 --n-points 256]

Same network, same process, same scenes, same recipe (stage 3 of docs/learned_refiner.md: decoded rollouts with
20 % exploration, half PoseCNN-like initial errors, update every 128 objects, 4 objects per gradient step, 2
passes; one torch thread). Each path starts from the same weights and rolls out the same ``--scenes`` training
records, updating whenever 128 objects are collected; rollout (environment + policy forward) and update
(forward-backward + Adam) are timed apart. Paths run interleaved ``--repeats`` times; the best repeat is reported (load
only slows a run), medians in the JSON.
Each batched path also runs with every ``--update-states`` k > 0 (``TrainArgs.update_states``: k random states of
each object's 10 in its gradient step, ``batch_objects`` raised to 4 x 10 / k so that a step holds as many states).
``--profile`` adds the cProfile split of the one-scene path. Writes bench/results/train_throughput.json.
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import statistics
import time
from pathlib import Path

import numpy as np
import torch
from results_io import write_result  # bench/results_io.py, beside this script

BENCH = Path(__file__).resolve().parent


def run_path(policy0, recs, reg, args, n_scenes: int, env_batch: int, update_states: int = 0) -> dict:
    """Roll out ``n_scenes`` records (env_batch 0 = one scene at a time) with updates every replay_objects, each
    object's gradient step on ``update_states`` of its states (0 = all, as trained so far)."""
    from dataclasses import replace

    if update_states:
        args = replace(
            args, update_states=update_states, batch_objects=args.batch_objects * args.iterations // update_states
        )
    from spore_core.agent.policy import SporePolicy
    from spore_core.training.batched_env import BatchedEnv
    from spore_core.training.ppo import update
    from spore_core.training.rollouts import rollout_scene

    policy = SporePolicy(policy0.config)
    policy.load_state_dict(policy0.state_dict())
    optim = torch.optim.Adam(policy.parameters(), lr=args.lr, amsgrad=True)
    env = BatchedEnv(recs, reg)
    rng, gen = np.random.default_rng(7), torch.Generator().manual_seed(7)
    order = [i % len(recs) for i in range(n_scenes)]
    step = max(1, env_batch)
    t_roll = t_upd = 0.0
    objects = steps = 0
    buffer = []
    for k in range(0, n_scenes, step):
        t = time.perf_counter()
        if env_batch == 0:
            buffer += rollout_scene(policy, recs[order[k]], reg, args, rng, gen, 0.0)
        else:
            buffer += env.rollout(policy, order[k : k + step], args, rng, gen, 0.0)
        t_roll += time.perf_counter() - t
        if len(buffer) >= args.replay_objects:
            t = time.perf_counter()
            update(policy, optim, buffer, args, gen)
            t_upd += time.perf_counter() - t
            objects += len(buffer)
            steps += -(-len(buffer) // args.batch_objects) * args.replay_passes
            buffer = []
    total = t_roll + t_upd
    rolled = objects + len(buffer)
    return {
        "objects": objects,
        "gradient_steps": steps,
        "rollout_s": t_roll,
        "update_s": t_upd,
        "objects_per_min": 60.0 * objects / total,
        "gradient_steps_per_min": 60.0 * steps / total,
        "rollout_objects_per_min": 60.0 * rolled / t_roll,
    }


#: cProfile functions (in spore_core) whose cumulative time makes each part of the split; "caller>name" counts only
#: the calls of name from caller (the policy forward runs in the rollout and in the update)
SPLIT = {
    "observation (augmentation, target, source clouds)": ["scene_setup", "source"],
    "surface distance": ["surface_distance_channel"],
    "policy forward in the rollout": ["rollout>embed", "rollout>heads"],
    "expert labels": ["expert_actions"],
    "reward (Chamfer, stability proxy)": ["chamfer", "stable_mask"],
    "update: forward-backward + Adam": ["update"],
}


def profile_split(policy0, recs, reg, args, n_scenes: int) -> dict:
    """Seconds per part of the one-scene path (cProfile cumulative times; profiling inflates small calls)."""
    pr = cProfile.Profile()
    pr.enable()
    res = run_path(policy0, recs, reg, args, n_scenes, 0)
    pr.disable()
    cum: dict[str, float] = {}
    for (file, _, name), (_, _, _, ct, callers) in pstats.Stats(pr).stats.items():
        if "spore_core" not in file:
            continue
        cum[name] = cum.get(name, 0.0) + ct
        for (_, _, caller), v in callers.items():
            cum[f"{caller}>{name}"] = cum.get(f"{caller}>{name}", 0.0) + v[3]
    split = {part: sum(cum.get(n, 0.0) for n in names) for part, names in SPLIT.items()}
    total = res["rollout_s"] + res["update_s"]
    split["other (log-probabilities, buffers, episodes)"] = total - sum(split.values())
    return {"total_s": total, "objects": res["objects"], "seconds": split}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=64, help="training records rolled out per path and repeat")
    ap.add_argument("--frames", type=int, default=48, help="training records generated (cached under out/)")
    ap.add_argument("--env-batch", default="8,16,32", help="comma-separated scenes per batched rollout")
    ap.add_argument(
        "--update-states",
        default="0,2",
        help="comma-separated states per object in its gradient step on the batched paths (0 = all)",
    )
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--profile", action="store_true", help="add the cProfile split of the one-scene path")
    ap.add_argument("--widths", type=int, nargs="+", default=[64, 128, 256])
    ap.add_argument("--head-hidden", type=int, nargs="+", default=[256, 128])
    ap.add_argument("--n-points", type=int, default=256)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=str(BENCH / "results" / "train_throughput.json"))
    a = ap.parse_args()

    from spore_core.agent.policy import SporePolicy
    from spore_core.training.config import TrainArgs, policy_config
    from spore_core.training.records import make_records, scene_registry

    torch.set_num_threads(a.threads)
    args = TrainArgs(
        rollout_decoding="expected",
        explore=0.2,
        posecnn_init_frac=0.5,
        expert_mix=0.0,
        widths=tuple(a.widths),
        head_hidden=tuple(a.head_hidden),
        n_points=a.n_points,
    )
    reg = scene_registry("mixed", 1)
    t = time.perf_counter()
    recs = make_records(reg, a.frames, 1, "out/cache_bench", "train_mixed", views_per_scene=3)
    gen_s = time.perf_counter() - t
    torch.manual_seed(1)
    policy0 = SporePolicy(policy_config(args))
    batches = [int(b) for b in a.env_batch.split(",")]
    states = [int(k) for k in a.update_states.split(",")]
    paths = [(0, 0)] + [(b, k) for b in batches for k in states]
    runs: dict[tuple[int, int], list[dict]] = {path: [] for path in paths}
    load = [os.getloadavg()[0]]
    for _ in range(a.repeats):
        for b, k in runs:
            runs[b, k].append(run_path(policy0, recs, reg, args, a.scenes, b, k))
            load.append(os.getloadavg()[0])
    # the best repeat (the shared machine's load only ever slows a run down); the medians go to the JSON too
    med = {b: max(rs, key=lambda r: r["objects_per_min"]) for b, rs in runs.items()}
    medians = {b: {k: statistics.median(r[k] for r in rs) for k in rs[0]} for b, rs in runs.items()}
    base = med[0, 0]
    rows = []
    for (b, k), m in med.items():
        name = "one scene at a time" if b == 0 else f"batched, {b} scenes" + (f", {k} states per object" if k else "")
        rows.append(
            {
                "path": name,
                "env_batch": b,
                "update_states": k,
                **m,
                "speedup_objects_per_min": m["objects_per_min"] / base["objects_per_min"],
                "speedup_rollout": m["rollout_objects_per_min"] / base["rollout_objects_per_min"],
            }
        )
    print(
        f"network widths {a.widths} heads {a.head_hidden}, {a.n_points} points, "
        f"{sum(p.numel() for p in policy0.parameters())} "
        f"parameters; {a.scenes} scenes per path, best of {a.repeats}; load average {min(load):.1f}-{max(load):.1f}"
    )
    print(
        "| path | objects / min | gradient steps / min | rollout objects / min | rollout s | update s | speedup "
        "| rollout speedup |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['path']} | {r['objects_per_min']:.0f} | {r['gradient_steps_per_min']:.0f} | "
            f"{r['rollout_objects_per_min']:.0f} | {r['rollout_s']:.2f} | {r['update_s']:.2f} | "
            f"{r['speedup_objects_per_min']:.2f} | {r['speedup_rollout']:.2f} |"
        )
    result = {
        "load_average": [min(load), max(load)],
        "network": {"widths": a.widths, "head_hidden": a.head_hidden, "n_points": a.n_points},
        "scenes_per_path": a.scenes,
        "repeats": a.repeats,
        "records_load_or_generate_s": gen_s,
        "rows": rows,
        "medians": {f"{b}/{k}": m for (b, k), m in medians.items()},
        "all_runs": {f"{b}/{k}": rs for (b, k), rs in runs.items()},
    }
    if a.profile:
        prof = profile_split(policy0, recs, reg, args, a.scenes)
        print(f"\none-scene path, cProfile split ({prof['objects']} objects, {prof['total_s']:.2f} s):")
        for k, v in prof["seconds"].items():
            print(f"  {k:<50} {v:6.2f} s  {100 * v / prof['total_s']:5.1f} %")
        result["profile_one_scene"] = prof
    write_result(Path(a.out), result, __file__)


if __name__ == "__main__":
    main()
