"""The arguments of a training run (:class:`TrainArgs`, the options of ``spore train``) and the network they ask for."""

from __future__ import annotations

import ast
import inspect
import itertools
from dataclasses import dataclass

from spore_core.agent.policy import PolicyConfig


@dataclass
class TrainArgs:
    """Arguments of :func:`spore_core.training.train.train` (and of ``spore train``)."""

    out: str = "out/train"
    """output directory: log.csv, checkpoint.safetensors + state.json (resume), best/final weights"""
    seed: int = 1
    """seeds numpy and torch; every epoch derives its own generator from it, so a resumed run continues identically"""
    epochs: int = 8
    """passes over the training scenes"""
    train_frames: int = 600
    """generated training scenes (cached under cache_dir)"""
    val_frames: int = 20
    """held-out validation scenes (other seed), evaluated greedily after every epoch"""
    dataset: str = "mixed"
    """registry of the scenes: "ycbv" stand-ins, "random" pybullet meshes, or "mixed" (both)"""
    cache_dir: str = "out/cache"
    """where generated scenes are cached (gitignored)"""
    views_per_scene: int = 3
    """camera views per physically settled training scene"""
    n_points: int = 256
    """points per cloud (source and target)"""
    widths: tuple[int, ...] = (64, 128, 256)
    """per-point embedding widths (the last is the global feature)"""
    head_hidden: tuple[int, ...] = (256, 128)
    """hidden sizes of the translation / rotation heads"""
    iterations: int = 10
    """refinement steps per episode"""
    replay_objects: int = 128
    """objects collected before each update"""
    batch_objects: int = 4
    """objects per gradient step (each with all its steps)"""
    replay_passes: int = 2
    """passes over each collected buffer (the expert labels stay valid, so reuse is cheap sample efficiency)"""
    update_states: int = 0
    """states of each object's episode in its gradient step: 0 = all ``iterations``; k = k of them drawn at random
    per pass (the states of one episode are alike: fewer per object and more objects per step see more scenes for
    the same forward-backward work; raise ``batch_objects`` by iterations / k to keep the states per step)"""
    rollout_decoding: str = "sample"
    """how rollouts choose actions: "sample" from the policy (PPO's on-policy choice), or a decoding of
    spore_core.agent.actions.decode_actions ("expected", as the refiner does) so that training visits the states the
    deployed policy visits; then ``explore`` of the object-steps still sample"""
    explore: float = 0.2
    """with a decoding rollout: probability per object and step to sample from the policy instead"""
    expert_mix: float = 0.5
    """DAgger beta at the start: probability to execute the expert's action; decays linearly to 0 at mid-training"""
    scenes_per_epoch: int = 120
    """training scenes rolled out per epoch (the cache is cycled through; validation after each epoch)"""
    lr: float = 1e-3
    """Adam (amsgrad) learning rate"""
    lr_halve_every: int = 3
    """halve the learning rate every this many epochs"""
    alpha: float = 0.2
    """weight of the PPO terms against imitation"""
    clip: float = 0.2
    """PPO ratio clip"""
    dual_clip: float = 0.0
    """dual-clip PPO bound c (0 = off, plain PPO as in the paper): for negative advantages the objective is kept
    above c x advantage. Needed when rollouts execute actions the policy gives little probability (a decoding
    rollout or the expert mix): their ratio can explode, and a run of the larger network diverged that way"""
    gamma: float = 0.99
    """discount"""
    gae_lambda: float = 0.95
    """GAE lambda"""
    value_coef: float = 0.3
    """value-loss weight (inside the PPO terms)"""
    entropy_coef: float = 1e-3
    """entropy bonus weight (inside the PPO terms)"""
    max_angle_deg: float = 75.0
    """initial rotation error, uniform up to this"""
    max_trans_radii: float = 0.75
    """initial translation error, uniform up to this many model radii"""
    posecnn_init_frac: float = 0.0
    """fraction of training scenes whose initial error follows the PoseCNN-like profile of
    spore_core.synthesis.init_error (mostly 1-3 cm / 5-15 deg) instead of the uniform one above: the uniform 75 deg
    draws
    alone leave few states near the goal, where the fine steps are learnt"""
    keep_min: float = 0.8
    """foreground resampling: keep a uniform 80-100 % of each object's observed pixels"""
    plane_jitter_deg: float = 5.0
    """plane normal jitter, degrees"""
    plane_jitter_m: float = 0.02
    """plane offset jitter, metres"""
    plausibility_dropout: float = 0.1
    """probability to zero the distance channel of a scene, so the ablation runs on the same weights"""
    val_decoding: str = "expected"
    """how validation turns probabilities into steps (spore_core.agent.actions.decode_actions), as the refiner does"""
    threads: int = 1
    """torch intra-op threads (the machine is shared)"""
    max_minutes: float = 0.0
    """stop after this wall time (0 = no limit); the last checkpoint stays resumable"""
    device: str = "cpu"
    """torch device"""
    init_weights: str = ""
    """start a new run from these weights (safetensors + .json sidecar of the same network) instead of a random
    initialisation; ignored when resuming from a checkpoint in ``out``"""
    env_batch: int = 1
    """training scenes rolled out together, one batched step for all their objects
    (spore_core.training.batched_env); 1 = one scene at a time (the path of the shipped weights). The same scenes
    and augmentation either way; sampled actions draw in another order, so runs differ in their samples only"""
    rollout_seeds: str = "stream"
    """how rollouts draw their randomness: "stream" (one generator per epoch, scene after scene, shared with the
    updates) or "scene" (generators of their own per (seed, epoch, scene slot), so that any worker can roll out
    any scene: what ``spore train --ray`` runs, serially the same epochs)"""


def policy_config(args: TrainArgs) -> PolicyConfig:
    """The policy network of a run: its widths, head sizes and points per cloud."""
    return PolicyConfig(widths=tuple(args.widths), head_hidden=tuple(args.head_hidden), n_points=args.n_points)


def train_args_help() -> dict[str, str]:
    """Field -> its docstring in :class:`TrainArgs` (the command line's help texts, from one source)."""
    tree = ast.parse(inspect.getsource(TrainArgs))
    body = tree.body[0].body
    out = {}
    for node, nxt in itertools.pairwise(body):
        if isinstance(node, ast.AnnAssign) and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant):
            out[node.target.id] = str(nxt.value.value)
    return out
