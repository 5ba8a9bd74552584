"""The episodes of an epoch: one scene at a time, ``env_batch`` scenes at a time, or per-scene generators that let
any worker roll out any scene (``rollout_seeds`` "scene", ``spore train --ray``)."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import numpy as np
import torch

from spore_core.agent.policy import SporePolicy
from spore_core.objects.registry import ObjectRegistry
from spore_core.training.batched_env import BatchedEnv
from spore_core.training.config import TrainArgs
from spore_core.training.episode import Episode
from spore_core.training.records import SceneRecord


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
    It is the batched environment with one scene (:class:`BatchedEnv` with B = 1).
    """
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


def epoch_rollouts(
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
    env: BatchedEnv | None = None,
) -> Iterator[tuple[list[Episode], int]]:
    """(episodes, scenes) of the epoch, lazily (each with the policy as the updates left it): scene by scene from
    the epoch's stream (with ``env``: ``env_batch`` scenes of it in one batched rollout), or with "scene" seeding
    one buffer per update from ``collect`` (default :func:`collect_rollouts`)."""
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
