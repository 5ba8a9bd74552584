"""Training of the SporeAgent policy on CPU: imitation of the symmetry-aware expert plus alpha x PPO.

One readable file in the spirit of CleanRL: the arguments (:class:`TrainArgs`), the data (generated scenes cached
under ``out/cache``), the episode rollout over all objects of a scene at once, the loss, the validation ADD AUC and
the checkpointing, top to bottom. ``spore train --out DIR`` is the command-line front end.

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
import itertools
import json
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from spore_core.agent.actions import decode_actions
from spore_core.agent.observation import (
    SceneTensors,
    TargetClouds,
    build_scene_tensors,
    observed_normal_image,
    resample_indices,
    robust_inliers,
)
from spore_core.agent.policy import PolicyConfig, SporePolicy, action_logits, load_policy, save_weights
from spore_core.agent.rollout import rollout
from spore_core.frame import Frame, backproject_pixels
from spore_core.geometry import axis_angle_to_matrix
from spore_core.objects.registry import ObjectModel, ObjectRegistry

#: contact / intersection tolerance of the stability reward, metres (seed facts: eps = 1 cm)
EPS_CONTACT_M = 0.01
#: observed points kept per object in the cache (resampled to ``n_points`` at every use)
CACHE_POINTS = 1500


@dataclass
class TrainArgs:
    """Arguments of :func:`train` (and of ``spore train``)."""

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


# --------------------------------------------------------------------------------------------------------- data
@dataclass
class SceneRecord:
    """What training needs from one generated frame (compact, cacheable without pickle).

    Attributes:
        object_ids: (M,) ids; gt_poses: (M, 4, 4); plane: (4,) camera-frame plane.
        points / normals: per object (n_i, 3) observed inlier points and normals, camera frame.
    """

    object_ids: np.ndarray
    gt_poses: np.ndarray
    plane: np.ndarray
    points: list[np.ndarray]
    normals: list[np.ndarray]


def scene_registry(dataset: str, seed: int) -> ObjectRegistry:
    """The registry the scenes are drawn from (``scene_gen.registry_for``)."""
    from spore_core.synthesis.scene_gen import registry_for

    return registry_for(dataset, seed)


def frame_plane(frame: Frame) -> np.ndarray:
    """(4,) the frame's plane: the generator's ground truth when present, else a RANSAC fit."""
    if "plane_cam" in frame.meta:
        return np.asarray(frame.meta["plane_cam"], dtype=np.float64)
    from spore_core.scene.plane import fit_plane

    return np.asarray(fit_plane(frame.depth, frame.K, frame.labels).plane, dtype=np.float64)


def frame_to_record(frame: Frame, registry: ObjectRegistry, rng: np.random.Generator) -> SceneRecord | None:
    """Observed inlier points of every object of a generated frame; None when no object is visible."""
    normals_img = observed_normal_image(frame.depth, frame.K)
    keep_ids, keep_gt, pts, nrm = [], [], [], []
    for oid, T, (v, u) in zip(frame.object_ids, frame.gt_poses, frame.pixels_by_id(frame.object_ids)):
        if len(v) < 30:  # too few pixels to learn from
            continue
        p = backproject_pixels(u, v, frame.depth[v, u], frame.K)
        n = normals_img[v, u]
        inl = robust_inliers(p, registry[int(oid)].radius)
        p, n = p[inl], n[inl]
        if len(p) > CACHE_POINTS:
            i = rng.choice(len(p), CACHE_POINTS, replace=False)
            p, n = p[i], n[i]
        keep_ids.append(int(oid)), keep_gt.append(T), pts.append(p.astype(np.float32)), nrm.append(n)
    if not keep_ids:
        return None
    return SceneRecord(np.array(keep_ids), np.stack(keep_gt), frame_plane(frame), pts, nrm)


def save_records(path: Path, records: list[SceneRecord]) -> None:
    """Flatten records into one .npz (arrays only, loadable with ``allow_pickle=False``)."""
    n_obj = np.array([len(r.object_ids) for r in records])
    n_pts = np.array([len(p) for r in records for p in r.points])
    np.savez_compressed(
        path,
        n_obj=n_obj,
        n_pts=n_pts,
        object_ids=np.concatenate([r.object_ids for r in records]),
        gt_poses=np.concatenate([r.gt_poses for r in records]),
        planes=np.stack([r.plane for r in records]),
        points=np.concatenate([p for r in records for p in r.points]),
        normals=np.concatenate([n for r in records for n in r.normals]).astype(np.float32),
    )


def load_records(path: Path) -> list[SceneRecord]:
    """Inverse of :func:`save_records`."""
    with np.load(path, allow_pickle=False) as f:
        z = {k: f[k] for k in f.files}  # an NpzFile decompresses on every access: read each array once
    obj_off = np.concatenate([[0], np.cumsum(z["n_obj"])])
    pt_off = np.concatenate([[0], np.cumsum(z["n_pts"])])
    out = []
    for s in range(len(z["n_obj"])):
        a, b = obj_off[s], obj_off[s + 1]
        out.append(
            SceneRecord(
                object_ids=z["object_ids"][a:b],
                gt_poses=z["gt_poses"][a:b],
                plane=z["planes"][s],
                points=[z["points"][pt_off[i] : pt_off[i + 1]] for i in range(a, b)],
                normals=[z["normals"][pt_off[i] : pt_off[i + 1]] for i in range(a, b)],
            )
        )
    return out


def make_records(
    registry: ObjectRegistry,
    n_frames: int,
    seed: int,
    cache_dir: str | None,
    tag: str,
    progress: bool = False,
    views_per_scene: int = 1,
) -> list[SceneRecord]:
    """Generate (or load from the cache) ``n_frames`` frames as :class:`SceneRecord`.

    Scene s is ``scene_gen.generate_scene_frames`` of the child seed (seed, s), seen from ``views_per_scene``
    cameras (the physics settle dominates the cost, a view is cheap).
    """
    from tqdm import tqdm

    path = None
    if cache_dir:
        Path(cache_dir).mkdir(parents=True, exist_ok=True)
        path = Path(cache_dir) / f"{tag}_seed{seed}_n{n_frames}_v{views_per_scene}.npz"
        if path.exists():
            return load_records(path)
        # scene s only depends on (seed, s): a larger cache of the same seed holds these frames first
        for other in sorted(Path(cache_dir).glob(f"{tag}_seed{seed}_n*_v{views_per_scene}.npz")):
            n_other = int(other.stem.split("_n")[-1].split("_v")[0])
            if n_other >= n_frames:
                return load_records(other)[:n_frames]
    from spore_core.synthesis.scene_gen import generate_scene_frames

    rng = np.random.default_rng([seed, 7])
    records: list[SceneRecord] = []
    bar = tqdm(total=n_frames, desc=f"generate {tag}", disable=not progress)
    done, scene = 0, 0
    while done < n_frames:
        frames = generate_scene_frames(registry, np.random.default_rng([seed, scene]), n_views=views_per_scene)
        scene += 1
        for f in frames[: n_frames - done]:
            r = frame_to_record(f, registry, rng)
            if r is not None:
                records.append(r)
            done += 1
            bar.update(1)
    bar.close()
    if path is not None:
        save_records(path, records)
    return records


# --------------------------------------------------------------------------------------------------- augmentation
def perturb_poses(
    gt: np.ndarray,
    models: list[ObjectModel],
    rng: np.random.Generator,
    max_angle_deg: float,
    max_trans_radii: float,
    profile: str = "train",
) -> np.ndarray:
    """(M, 4, 4) initial poses (``init_error.sample_init_poses``): for "train" the ground truth rotated about its
    centroid by a uniform angle about a random axis and shifted by a uniform fraction of the radius; "posecnn"
    is the evaluation's PoseCNN-like error distribution."""
    from spore_core.synthesis.init_error import sample_init_poses

    return sample_init_poses(
        gt, models, rng, profile=profile, max_angle_deg=max_angle_deg, max_trans_radii=max_trans_radii
    )


def jitter_plane(plane: np.ndarray, rng: np.random.Generator, max_deg: float, max_m: float) -> np.ndarray:
    """(4,) plane with its normal tilted by up to ``max_deg`` and its offset moved by up to ``max_m``."""
    axis = rng.normal(size=3)
    R = axis_angle_to_matrix(axis, np.deg2rad(rng.uniform(0.0, max_deg)))
    n = R @ plane[:3]
    return np.concatenate([n, [plane[3] + rng.uniform(-max_m, max_m)]])


def augmented_targets(rec: SceneRecord, n_points: int, rng: np.random.Generator, keep_min: float) -> TargetClouds:
    """Resample each object's observed points (a random 80-100 % subset, then ``n_points``)."""
    M = len(rec.object_ids)
    pts = np.zeros((M, n_points, 3), np.float32)
    nrm = np.zeros((M, n_points, 3), np.float32)
    counts = np.zeros(M, np.int64)
    for i, (p, n) in enumerate(zip(rec.points, rec.normals)):
        keep = rng.random(len(p)) < rng.uniform(keep_min, 1.0)
        if keep.sum() < 3:
            keep[:] = True
        p, n = p[keep], n[keep]
        idx = resample_indices(len(p), n_points, rng)
        pts[i], nrm[i], counts[i] = p[idx], n[idx], len(p)
    return TargetClouds(pts, nrm, counts)


# ---------------------------------------------------------------------------------------------------- rewards
def chamfer(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Symmetric Chamfer distance of (M, P, 3) clouds -> (M,), metres (symmetry-agnostic alignment measure)."""
    d = torch.cdist(a, b)
    return 0.5 * (d.min(-1).values.mean(-1) + d.min(-2).values.mean(-1))


def stable_mask(
    sd_m: np.ndarray,
    points_cam: np.ndarray,
    centroid_cam: np.ndarray,
    plane: np.ndarray,
    eps: float = EPS_CONTACT_M,
    n_dirs: int = 16,
) -> np.ndarray:
    """(M,) bool stability proxy for the reward: feasible (no point deeper than eps, some point in contact) and
    the centroid projected along gravity inside the 2-D hull of the contact points.

    The hull test is directional: the centroid is inside when, in each of ``n_dirs`` directions, some contact
    point lies beyond it (exact up to the angular resolution, vectorised, no Qhull per object and step).

    Args:
        sd_m: (M, N) signed scene distance of the source points, metres; points_cam: (M, N, 3);
        centroid_cam: (M, 3); plane: (4,) camera frame (its normal is "up").
    """
    n = plane[:3] / np.linalg.norm(plane[:3])
    x = np.cross(n, [0.0, 1.0, 0.0]) if abs(n[1]) < 0.9 else np.cross(n, [1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    basis = np.stack([x, np.cross(n, x)], 1)  # (3, 2) in-plane axes
    ang = np.linspace(0.0, 2 * np.pi, n_dirs, endpoint=False)
    dirs = np.stack([np.cos(ang), np.sin(ang)], 1)  # (D, 2)
    rel = (points_cam - centroid_cam[:, None]) @ basis  # (M, N, 2)
    contact = np.abs(sd_m) < eps
    proj = np.where(contact[..., None], rel @ dirs.T, -np.inf)  # (M, N, D)
    inside = np.all(proj.max(axis=1) > 0, axis=-1)
    feasible = (sd_m.min(axis=1) >= -eps) & (contact.sum(axis=1) >= 3)
    return feasible & inside


# ---------------------------------------------------------------------------------------------------- rollout
@dataclass
class Episode:
    """One object's trajectory.

    Attributes:
        target: (N, 7); sources: (T, N, 7); actions / experts: (T, 6) long; logp, values, rewards: (T,).
    """

    target: torch.Tensor
    sources: torch.Tensor
    actions: torch.Tensor
    experts: torch.Tensor
    logp: torch.Tensor
    values: torch.Tensor
    rewards: torch.Tensor


def scene_setup(
    rec: SceneRecord, registry: ObjectRegistry, args: TrainArgs, rng: np.random.Generator, init_profile: str = "train"
) -> tuple[SceneTensors, list[ObjectModel]]:
    """Augment one scene record into the policy's constant per-scene tensors."""
    models = [registry[int(i)] for i in rec.object_ids]
    T0 = perturb_poses(rec.gt_poses, models, rng, args.max_angle_deg, args.max_trans_radii, init_profile)
    plane = jitter_plane(rec.plane, rng, args.plane_jitter_deg, args.plane_jitter_m)
    targets = augmented_targets(rec, args.n_points, rng, args.keep_min)
    use_sd = rng.random() >= args.plausibility_dropout
    st = build_scene_tensors(
        targets, models, T0, plane, args.n_points, rng, args.device, use_plausibility_channel=use_sd
    )
    return st, models


def rollout_scene(
    policy: SporePolicy,
    rec: SceneRecord,
    registry: ObjectRegistry,
    args: TrainArgs,
    rng: np.random.Generator,
    gen: torch.Generator,
    expert_mix: float = 0.0,
) -> list[Episode]:
    """Roll the stochastic policy out on all objects of one scene together (:func:`spore_core.agent.rollout.rollout`
    with sampled actions); the expert labels every state.

    With probability ``expert_mix`` per object and step the expert's action is executed instead of the sampled
    one (DAgger's beta): early in training the sampled actions alone never reach the fine steps near the goal.
    The batched environment with one scene (:class:`spore_core.training.batched_env.BatchedEnv`: the same draws,
    bit for bit, as the one-scene code this replaced).
    """
    from spore_core.training.batched_env import BatchedEnv

    return BatchedEnv([rec], registry).rollout(policy, [0], args, rng, gen, expert_mix)


def scene_generators(seed: int, epoch: int, slot: int) -> tuple[np.random.Generator, torch.Generator]:
    """The numpy and torch generators of the rollout of scene slot ``slot`` of ``epoch`` ("scene" seeding)."""
    return (
        np.random.default_rng([seed, epoch, slot, 11]),
        torch.Generator().manual_seed(int(np.random.default_rng([seed, epoch, slot, 13]).integers(2**62))),
    )


def collect_rollouts(
    policy: SporePolicy,
    records: list[SceneRecord],
    registry: ObjectRegistry,
    args: TrainArgs,
    scenes: list[tuple[int, int]],
    epoch: int,
    expert_mix: float,
) -> list[Episode]:
    """Episodes of ``scenes`` ((slot in the epoch, record index) pairs), in order, each scene rolled out with
    its own :func:`scene_generators`: the seam where rollout workers (``spore_core.training.ray_rollouts``) take
    over, giving the same episodes."""
    out: list[Episode] = []
    for slot, s in scenes:
        rng, gen = scene_generators(args.seed, epoch, slot)
        out += rollout_scene(policy, records[s], registry, args, rng, gen, expert_mix)
    return out


def scene_batches(order: np.ndarray, records: list[SceneRecord], replay_objects: int) -> list[list[tuple[int, int]]]:
    """The epoch's scenes cut into the buffers of the updates: consecutive (slot, record index) pairs until
    ``replay_objects`` objects are collected (a last, short batch would never be replayed and is left out)."""
    batches, cur, n = [], [], 0
    for slot, s in enumerate(order.tolist()):
        cur.append((slot, int(s)))
        n += len(records[s].object_ids)
        if n >= replay_objects:
            batches.append(cur)
            cur, n = [], 0
    return batches


def gae(rewards: torch.Tensor, values: torch.Tensor, gamma: float, lam: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, T) rewards and values of terminating episodes -> advantages and returns, (B, T) each."""
    B, T = rewards.shape
    adv = torch.zeros_like(rewards)
    last = torch.zeros(B)
    for t in reversed(range(T)):
        next_v = values[:, t + 1] if t + 1 < T else torch.zeros(B)
        delta = rewards[:, t] + gamma * next_v - values[:, t]
        last = delta + gamma * lam * last
        adv[:, t] = last
    return adv, adv + values


def ppo_objective(ratio: torch.Tensor, adv: torch.Tensor, clip: float, dual_clip: float = 0.0) -> torch.Tensor:
    """Clipped PPO loss (to minimise) of (K,) probability ratios and advantages; with ``dual_clip`` = c > 1 the
    objective of negative advantages is bounded below by c x advantage (dual-clip PPO), so one action the old
    policy found improbable cannot dominate the batch."""
    obj = torch.minimum(ratio * adv, ratio.clamp(1 - clip, 1 + clip) * adv)
    if dual_clip > 0:
        obj = torch.where(adv < 0, torch.maximum(obj, dual_clip * adv), obj)
    return -obj.mean()


def update(
    policy: SporePolicy, optim: torch.optim.Optimizer, buffer: list[Episode], args: TrainArgs, gen: torch.Generator
) -> dict[str, float]:
    """Replay the buffer once in batches of ``batch_objects`` objects; returns mean losses."""
    rewards = torch.stack([e.rewards for e in buffer])
    values = torch.stack([e.values for e in buffer])
    adv, ret = gae(rewards, values, args.gamma, args.gae_lambda)
    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    order = torch.cat([torch.randperm(len(buffer), generator=gen) for _ in range(args.replay_passes)])
    logs: dict[str, list[float]] = {k: [] for k in ("loss", "il", "ppo", "value", "entropy", "expert_acc")}
    T = args.iterations
    n_states = args.update_states or T
    for start in range(0, len(order), args.batch_objects):
        idx = order[start : start + args.batch_objects].tolist()
        B = len(idx)
        # (B, n_states) states of each object: all T in order, or n_states of them at random
        steps = (
            torch.arange(T).expand(B, T)
            if n_states >= T
            else torch.stack([torch.randperm(T, generator=gen)[:n_states] for _ in idx])
        )
        pick = lambda name, idx=idx, steps=steps: torch.stack([getattr(buffer[i], name)[s] for i, s in zip(idx, steps)])  # noqa: E731
        tgt = torch.stack([buffer[i].target for i in idx])
        src = pick("sources").flatten(0, 1)  # (B*n_states, N, 7)
        tgt_feat = policy.embed(tgt).repeat_interleave(steps.shape[1], dim=0)  # the target embedded once per object
        lt, lr, v = policy.heads(policy.embed(src), tgt_feat)
        logits = action_logits(lt, lr)  # (B*n_states, 6, 11)
        logsm = torch.log_softmax(logits, -1)
        experts = pick("experts").flatten(0, 1)
        actions = pick("actions").flatten(0, 1)
        il = -logsm.gather(-1, experts[..., None]).mean()
        lp = logsm.gather(-1, actions[..., None])[..., 0].sum(-1)
        ratio = torch.exp(lp - pick("logp").reshape(-1))
        rows = torch.as_tensor(idx)[:, None]
        a = adv[rows, steps].reshape(-1)
        ppo = ppo_objective(ratio, a, args.clip, args.dual_clip)
        vloss = ((v - ret[rows, steps].reshape(-1)) ** 2).mean()
        entropy = -(logsm.exp() * logsm).sum(-1).mean()
        loss = il + args.alpha * (ppo + args.value_coef * vloss - args.entropy_coef * entropy)
        optim.zero_grad()
        loss.backward()
        optim.step()
        acc = (logits.argmax(-1) == experts).float().mean()
        for k, val in zip(logs, (loss, il, ppo, vloss, entropy, acc)):
            logs[k].append(float(val.detach()) * B)
    return {k: sum(v) / len(order) for k, v in logs.items()}


# ------------------------------------------------------------------------------------------------- validation
@torch.inference_mode()
def greedy_refine(
    policy: SporePolicy, st: SceneTensors, iterations: int, decoding: str = "expected"
) -> list[torch.Tensor]:
    """Deterministic rollout (``decode_actions`` mode ``decoding``): (T+1) camera-from-object pose tensors
    (M, 4, 4), index 0 = the initial poses."""
    return rollout(policy, st, iterations, lambda logits, T_rel: decode_actions(logits, decoding))


def validate(
    policy: SporePolicy, records: list[SceneRecord], registry: ObjectRegistry, args: TrainArgs, seed: int = 12345
) -> dict[str, float]:
    """ADD and AD AUC (percent, 10 cm) of the greedy policy's last iteration and of the init: PoseCNN-like initial
    errors (the benchmark's), fixed seed, no other augmentation."""
    from spore_core.metrics import auc, pose_errors

    rng = np.random.default_rng(seed)
    vargs = TrainArgs(
        **{**asdict(args), "plausibility_dropout": 0.0, "keep_min": 1.0, "plane_jitter_deg": 0.0, "plane_jitter_m": 0.0}
    )
    policy.eval()
    errs_init, errs_last = [], []
    for rec in records:
        st, _models = scene_setup(rec, registry, vargs, rng, init_profile="posecnn")
        poses = greedy_refine(policy, st, args.iterations, args.val_decoding)
        errs_init.append(pose_errors(poses[0].cpu().numpy(), rec.gt_poses, rec.object_ids, registry))
        errs_last.append(pose_errors(poses[-1].cpu().numpy(), rec.gt_poses, rec.object_ids, registry))
    policy.train()
    cat = lambda es, k: np.concatenate([getattr(e, k) for e in es])  # noqa: E731
    return {
        "val_add_auc": auc(cat(errs_last, "add")),
        "val_ad_auc": auc(cat(errs_last, "ad")),
        "init_add_auc": auc(cat(errs_init, "add")),
        "init_ad_auc": auc(cat(errs_init, "ad")),
    }


# ---------------------------------------------------------------------------------------------- checkpointing
def policy_config(args: TrainArgs) -> PolicyConfig:
    return PolicyConfig(widths=tuple(args.widths), head_hidden=tuple(args.head_hidden), n_points=args.n_points)


def _save_checkpoint(out: Path, policy: SporePolicy, optim: torch.optim.Optimizer, state: dict) -> None:
    tensors = {f"model.{k}": v.detach().cpu().contiguous() for k, v in policy.state_dict().items()}
    opt_state = optim.state_dict()
    for pid, s in opt_state["state"].items():
        for k, v in s.items():
            tensors[f"optim.{pid}.{k}"] = torch.as_tensor(v).detach().cpu().contiguous().clone()
    tmp = out / "checkpoint.tmp.safetensors"
    save_file(tensors, str(tmp))
    os.replace(tmp, out / "checkpoint.safetensors")
    (out / "state.json").write_text(json.dumps(state, indent=2))


def _load_checkpoint(out: Path, policy: SporePolicy, optim: torch.optim.Optimizer) -> dict:
    t = load_file(str(out / "checkpoint.safetensors"))
    policy.load_state_dict({k[6:]: v for k, v in t.items() if k.startswith("model.")})
    opt_state = optim.state_dict()
    for key, v in t.items():
        if key.startswith("optim."):
            _, pid, name = key.split(".", 2)
            opt_state["state"].setdefault(int(pid), {})[name] = v
    optim.load_state_dict(opt_state)
    return json.loads((out / "state.json").read_text())


# ------------------------------------------------------------------------------------------------------- train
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


def _rollouts(
    policy: SporePolicy,
    records: list[SceneRecord],
    registry: ObjectRegistry,
    args: TrainArgs,
    order: np.ndarray,
    epoch: int,
    beta: float,
    rng: np.random.Generator,
    gen: torch.Generator,
    collect: Callable | None,
    env: Any = None,
) -> Iterator[tuple[list[Episode], int]]:
    """(episodes, scenes) of the epoch, lazily (each with the policy as the updates left it): scene by scene from
    the epoch's stream (``env``, a :class:`spore_core.training.batched_env.BatchedEnv`: ``env_batch`` scenes of
    it in one batched rollout), or with "scene" seeding one buffer per update from ``collect`` (default
    :func:`collect_rollouts`)."""
    if args.rollout_seeds == "scene":
        for batch in scene_batches(order, records, args.replay_objects):
            yield (collect or collect_rollouts)(policy, records, registry, args, batch, epoch, beta), len(batch)
        return
    if env is not None:
        for i in range(0, len(order), args.env_batch):
            chunk = order[i : i + args.env_batch]
            yield env.rollout(policy, chunk, args, rng, gen, beta), len(chunk)
        return
    for s in order:
        yield rollout_scene(policy, records[s], registry, args, rng, gen, beta), 1


def train(args: TrainArgs, progress: bool = True, collect: Callable | None = None) -> dict:
    """Train (or resume training in ``args.out``); returns the final state (epoch, best validation AUC).

    ``collect``: with ``rollout_seeds`` "scene", what rolls out each buffer (:func:`collect_rollouts`'s
    signature; ``spore_core.training.ray_rollouts.RayRollouts`` for Ray actors); the learner is the same."""
    from tqdm import tqdm

    from spore_core.agent.actions import DECODINGS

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
    policy = SporePolicy(policy_config(args)).to(torch.device(args.device))
    if args.init_weights and not (out / "checkpoint.safetensors").exists():
        start = load_policy(args.init_weights)
        if start.config.to_dict() != policy.config.to_dict():
            raise ValueError(
                f"--init-weights {args.init_weights} is a {start.config.to_dict()} network, "
                f"the arguments ask for {policy.config.to_dict()}"
            )
        policy.load_state_dict(start.state_dict())
    optim = torch.optim.Adam(policy.parameters(), lr=args.lr, amsgrad=True)
    env = None
    if args.env_batch > 1:
        from spore_core.training.batched_env import BatchedEnv

        env = BatchedEnv(train_recs, registry)
    state = {"epoch": 0, "objects": 0, "minutes": 0.0, "best_val_add_auc": -1.0, "args": asdict(args)}
    log_path = out / "log.csv"
    if (out / "checkpoint.safetensors").exists():
        state = _load_checkpoint(out, policy, optim)
    else:
        with open(log_path, "w", newline="") as f:
            csv.writer(f).writerow(LOG_FIELDS)
        v0 = validate(policy, val_recs, registry, args)
        with open(log_path, "a", newline="") as f:
            csv.writer(f).writerow(
                [0, 0, 0.0, args.lr, "", "", "", "", "", "", "", *(f"{v0[k]:.3f}" for k in LOG_FIELDS[-4:])]
            )
    t_start = time.time() - 60.0 * state["minutes"]
    for epoch in range(state["epoch"] + 1, args.epochs + 1):
        lr = args.lr * 0.5 ** ((epoch - 1) // max(1, args.lr_halve_every))
        for g in optim.param_groups:
            g["lr"] = lr
        rng = np.random.default_rng([args.seed, epoch])
        gen = torch.Generator().manual_seed(args.seed * 1000 + epoch)
        # cycle through the cache: epoch e takes the next scenes_per_epoch scenes of a per-cycle permutation
        n_rec = len(train_recs)
        first = (epoch - 1) * args.scenes_per_epoch
        cycles = range(first // n_rec, (first + args.scenes_per_epoch - 1) // n_rec + 1)
        perms = {c: np.random.default_rng([args.seed, c]).permutation(n_rec) for c in cycles}
        order = np.array([perms[k // n_rec][k % n_rec] for k in range(first, first + args.scenes_per_epoch)])
        beta = args.expert_mix * max(0.0, 1.0 - (epoch - 1) / max(1.0, args.epochs / 2))
        buffer: list[Episode] = []
        sums: dict[str, float] = {}
        n_updates = 0
        rewards = []
        bar = tqdm(total=len(order), desc=f"epoch {epoch}/{args.epochs}", disable=not progress, leave=False)
        for episodes, n_scenes in _rollouts(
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
        val = validate(policy, val_recs, registry, args)
        state["epoch"] = epoch
        state["minutes"] = (time.time() - t_start) / 60.0
        means = {k: v / max(1, n_updates) for k, v in sums.items()}
        row = [
            epoch,
            state["objects"],
            f"{state['minutes']:.2f}",
            lr,
            *(f"{means.get(k, float('nan')):.4f}" for k in ("loss", "il", "ppo", "value", "entropy", "expert_acc")),
            f"{np.mean(rewards) if rewards else float('nan'):.4f}",
            *(f"{val[k]:.3f}" for k in LOG_FIELDS[-4:]),
        ]
        with open(log_path, "a", newline="") as f:
            csv.writer(f).writerow(row)
        if progress:
            tqdm.write(
                f"epoch {epoch}: il {means.get('il', float('nan')):.3f} acc {means.get('expert_acc', 0):.2f} "
                f"val ADD AUC {val['val_add_auc']:.1f} (init {val['init_add_auc']:.1f}) AD {val['val_ad_auc']:.1f}"
            )
        extra = {
            "epoch": epoch,
            "validation": val,
            "train_args": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(args).items()},
        }
        if val["val_add_auc"] > state["best_val_add_auc"]:
            state["best_val_add_auc"] = val["val_add_auc"]
            save_weights(policy, out / "best.safetensors", extra)
        save_weights(policy, out / "last.safetensors", extra)
        _save_checkpoint(out, policy, optim, state)
        if args.max_minutes and state["minutes"] >= args.max_minutes:
            break
    return state


def train_args_help() -> dict[str, str]:
    """Field -> its docstring in :class:`TrainArgs` (the command line's help texts, from one source)."""
    import ast
    import inspect

    tree = ast.parse(inspect.getsource(TrainArgs))
    body = tree.body[0].body
    out = {}
    for node, nxt in itertools.pairwise(body):
        if isinstance(node, ast.AnnAssign) and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant):
            out[node.target.id] = str(nxt.value.value)
    return out
