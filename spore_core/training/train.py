"""Training of the SporeAgent policy on CPU: imitation of the symmetry-aware expert plus alpha x PPO.

:func:`train` is the loop; its parts live one idea per module of this package: the arguments
(:mod:`~spore_core.training.config`), the data (generated scenes cached under ``out/cache``,
:mod:`~spore_core.training.records`), the per-epoch augmentation (:mod:`~spore_core.training.augmentation`), the
episode rollouts over all objects of a scene at once (:mod:`~spore_core.training.rollouts`,
:mod:`~spore_core.training.batched_env`), the reward (:mod:`~spore_core.training.rewards`), the loss
(:mod:`~spore_core.training.ppo`), the validation ADD AUC (:mod:`~spore_core.training.validation`) and the
checkpointing (:mod:`~spore_core.training.checkpoint`). ``spore train --out DIR`` is the command-line front end.

Per epoch: every training scene is re-augmented (new initial error up to 75 deg / 0.75 radii, foreground
resampled to 80-100 %, plane jittered by 5 deg / 2 cm) and rolled out for ``iterations`` steps with actions sampled
from the policy; the expert labels every visited state (DAgger-style). Once ``replay_objects`` objects are
collected the buffer is replayed in batches of ``batch_objects`` objects (all their steps) with

    loss = CE(policy, expert) + alpha * (PPO clip loss + value_coef * value loss - entropy_coef * entropy)

and reward per step ``(alignment + stable - 0.5) / 2``: alignment +0.5 / -0.1 / -0.6 when the Chamfer distance to
the ground truth drops / stays / grows, stable +0.5 when the object is physically plausible.
"""

from __future__ import annotations

import csv
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from spore_core.agent.policy import SporePolicy, load_policy, save_weights
from spore_core.agent.refine_params import DECODINGS
from spore_core.objects.registry import ObjectRegistry
from spore_core.training.batched_env import BatchedEnv
from spore_core.training.checkpoint import load_checkpoint, save_checkpoint
from spore_core.training.config import TrainArgs, policy_config
from spore_core.training.episode import Episode
from spore_core.training.ppo import update
from spore_core.training.records import SceneRecord, make_records, scene_registry
from spore_core.training.rollouts import epoch_rollouts
from spore_core.training.validation import validate

LOG_FIELDS = [
    "epoch",
    "objects",
    "minutes",
    "lr",
    "loss",
    "il",
    "ppo",
    "value",
    "entropy",
    "expert_acc",
    "mean_reward",
    "val_add_auc",
    "val_ad_auc",
    "init_add_auc",
    "init_ad_auc",
]
#: the losses of :func:`spore_core.training.ppo.update`, in the order of the log's columns
LOSS_FIELDS = ("loss", "il", "ppo", "value", "entropy", "expert_acc")


def check_args(args: TrainArgs, collect: Callable | None) -> None:
    """Raise ValueError for arguments that do not combine (before any data is generated)."""
    if args.rollout_decoding not in ("sample", *DECODINGS):
        raise ValueError(f"rollout_decoding must be 'sample' or one of {DECODINGS}, got {args.rollout_decoding!r}")
    if args.dual_clip and args.dual_clip <= 1.0:
        raise ValueError(f"dual_clip must be 0 (off) or > 1, got {args.dual_clip}")
    if not 0.0 <= args.explore <= 1.0:
        raise ValueError(f"explore must be in [0, 1], got {args.explore}")
    if args.env_batch < 1:
        raise ValueError(f"env_batch must be >= 1, got {args.env_batch}")
    if args.rollout_seeds not in ("stream", "scene"):
        raise ValueError(f"rollout_seeds must be 'stream' or 'scene', got {args.rollout_seeds!r}")
    if not 0 <= args.update_states <= args.iterations:
        raise ValueError(f"update_states must be in [0, iterations={args.iterations}], got {args.update_states}")
    if collect is not None and args.rollout_seeds != "scene":
        raise ValueError("a rollout collector needs rollout_seeds='scene' (the stream is one generator for all)")
    if args.env_batch > 1 and args.rollout_seeds == "scene":
        raise ValueError("env_batch > 1 rolls out the epoch's stream; it does not combine with rollout_seeds 'scene'")


def initial_policy(args: TrainArgs, out: Path) -> SporePolicy:
    """The network of the run on ``args.device``: random, or ``args.init_weights`` when starting (not resuming)."""
    policy = SporePolicy(policy_config(args)).to(torch.device(args.device))
    if args.init_weights and not (out / "checkpoint.safetensors").exists():
        start = load_policy(args.init_weights)
        if start.config.to_dict() != policy.config.to_dict():
            raise ValueError(
                f"--init-weights {args.init_weights} is a {start.config.to_dict()} network, "
                f"the arguments ask for {policy.config.to_dict()}"
            )
        policy.load_state_dict(start.state_dict())
    return policy


def epoch_order(args: TrainArgs, epoch: int, n_rec: int) -> np.ndarray:
    """(scenes_per_epoch,) record indices of ``epoch``: the cache cycled through, epoch e taking the next
    ``scenes_per_epoch`` scenes of a per-cycle permutation."""
    first = (epoch - 1) * args.scenes_per_epoch
    cycles = range(first // n_rec, (first + args.scenes_per_epoch - 1) // n_rec + 1)
    perms = {c: np.random.default_rng([args.seed, c]).permutation(n_rec) for c in cycles}
    return np.array([perms[k // n_rec][k % n_rec] for k in range(first, first + args.scenes_per_epoch)])


def run_epoch(
    policy: SporePolicy,
    optim: torch.optim.Optimizer,
    train_recs: list[SceneRecord],
    registry: ObjectRegistry,
    args: TrainArgs,
    epoch: int,
    state: dict,
    collect: Callable | None,
    env: BatchedEnv | None,
    progress: bool,
) -> tuple[dict[str, float], list[float]]:
    """Roll out and learn from one epoch's scenes; counts the objects learnt from in ``state["objects"]``.

    Returns the mean losses over the epoch's updates (empty without an update) and each update's mean reward.
    """
    from tqdm import tqdm

    rng = np.random.default_rng([args.seed, epoch])
    gen = torch.Generator().manual_seed(args.seed * 1000 + epoch)
    order = epoch_order(args, epoch, len(train_recs))
    beta = args.expert_mix * max(0.0, 1.0 - (epoch - 1) / max(1.0, args.epochs / 2))
    buffer: list[Episode] = []
    sums: dict[str, float] = {}
    n_updates = 0
    rewards = []
    bar = tqdm(total=len(order), desc=f"epoch {epoch}/{args.epochs}", disable=not progress, leave=False)
    for episodes, n_scenes in epoch_rollouts(
        policy, train_recs, registry, args, order, epoch, beta, rng, gen, collect, env
    ):
        bar.update(n_scenes)
        buffer += episodes
        if len(buffer) >= args.replay_objects:
            rewards.append(float(torch.stack([e.rewards for e in buffer]).mean()))
            logs = update(policy, optim, buffer, args, gen)
            state["objects"] += len(buffer)
            buffer = []
            n_updates += 1
            for k, v in logs.items():
                sums[k] = sums.get(k, 0.0) + v
            bar.set_postfix(il=f"{logs['il']:.3f}", acc=f"{logs['expert_acc']:.2f}")
    bar.close()
    return {k: v / max(1, n_updates) for k, v in sums.items()}, rewards


def append_log(log_path: Path, row: list) -> None:
    """One row of ``log.csv`` (columns :data:`LOG_FIELDS`)."""
    with open(log_path, "a", newline="") as f:
        csv.writer(f).writerow(row)


def epoch_row(epoch: int, state: dict, lr: float, means: dict, rewards: list[float], val: dict) -> list:
    """The log row of a finished epoch: counters, learning rate, mean losses and reward, validation AUCs."""
    return [
        epoch,
        state["objects"],
        f"{state['minutes']:.2f}",
        lr,
        *(f"{means.get(k, float('nan')):.4f}" for k in LOSS_FIELDS),
        f"{np.mean(rewards) if rewards else float('nan'):.4f}",
        *(f"{val[k]:.3f}" for k in LOG_FIELDS[-4:]),
    ]


def save_epoch(
    out: Path, policy: SporePolicy, optim: torch.optim.Optimizer, args: TrainArgs, epoch: int, state: dict, val: dict
) -> None:
    """The weights of a finished epoch (``last``, and ``best`` when its validation ADD AUC is the best so far, with
    the epoch, validation and arguments as metadata) and the resumable checkpoint."""
    extra = {
        "epoch": epoch,
        "validation": val,
        "train_args": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(args).items()},
    }
    if val["val_add_auc"] > state["best_val_add_auc"]:
        state["best_val_add_auc"] = val["val_add_auc"]
        save_weights(policy, out / "best.safetensors", extra)
    save_weights(policy, out / "last.safetensors", extra)
    save_checkpoint(out, policy, optim, state)


def train(args: TrainArgs, progress: bool = True, collect: Callable | None = None) -> dict:
    """Train (or resume training in ``args.out``); returns the final state (epoch, best validation AUC).

    ``collect``: with ``rollout_seeds`` "scene", what rolls out each buffer
    (:func:`spore_core.training.rollouts.collect_rollouts`'s signature;
    ``spore_core.training.ray_rollouts.RayRollouts`` for Ray actors); the learner is the same."""
    from tqdm import tqdm

    check_args(args, collect)
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(args.seed)
    registry = scene_registry(args.dataset, args.seed)
    train_recs = make_records(
        registry, args.train_frames, args.seed, args.cache_dir, f"train_{args.dataset}", progress, args.views_per_scene
    )
    val_recs = make_records(
        registry, args.val_frames, args.seed + 1000, args.cache_dir, f"val_{args.dataset}", progress
    )
    policy = initial_policy(args, out)
    optim = torch.optim.Adam(policy.parameters(), lr=args.lr, amsgrad=True)
    env = BatchedEnv(train_recs, registry) if args.env_batch > 1 else None
    state = {"epoch": 0, "objects": 0, "minutes": 0.0, "best_val_add_auc": -1.0, "args": asdict(args)}
    log_path = out / "log.csv"
    if (out / "checkpoint.safetensors").exists():
        state = load_checkpoint(out, policy, optim)
    else:
        with open(log_path, "w", newline="") as f:
            csv.writer(f).writerow(LOG_FIELDS)
        v0 = validate(policy, val_recs, registry, args)
        append_log(
            log_path, [0, 0, 0.0, args.lr, "", "", "", "", "", "", "", *(f"{v0[k]:.3f}" for k in LOG_FIELDS[-4:])]
        )
    t_start = time.time() - 60.0 * state["minutes"]
    for epoch in range(state["epoch"] + 1, args.epochs + 1):
        lr = args.lr * 0.5 ** ((epoch - 1) // max(1, args.lr_halve_every))
        for g in optim.param_groups:
            g["lr"] = lr
        means, rewards = run_epoch(policy, optim, train_recs, registry, args, epoch, state, collect, env, progress)
        val = validate(policy, val_recs, registry, args)
        state["epoch"] = epoch
        state["minutes"] = (time.time() - t_start) / 60.0
        append_log(log_path, epoch_row(epoch, state, lr, means, rewards, val))
        if progress:
            tqdm.write(
                f"epoch {epoch}: il {means.get('il', float('nan')):.3f} acc {means.get('expert_acc', 0):.2f} "
                f"val ADD AUC {val['val_add_auc']:.1f} (init {val['init_add_auc']:.1f}) AD {val['val_ad_auc']:.1f}"
            )
        save_epoch(out, policy, optim, args, epoch, state, val)
        if args.max_minutes and state["minutes"] >= args.max_minutes:
            break
    return state
