"""Rollout workers as Ray actors feeding the learner of :func:`spore_core.training.train.train`.

Each actor holds the training scenes, the registry and its own copy of the policy; for every buffer the learner
sends its weights (once, through the object store) and each actor rolls out a contiguous share of the buffer's
scenes with :func:`spore_core.training.rollouts.collect_rollouts`, whose per-scene generators are seeded by
(seed, epoch, scene slot). The episodes come back in scene order, so the learner sees what the serial trainer
with ``rollout_seeds="scene"`` sees, update for update. An actor whose process dies is restarted and its call
retried (``max_restarts`` / ``max_task_retries``).
"""

from __future__ import annotations

from typing import Any

import torch

from spore_core.distributed import RayTarget, ray_session
from spore_core.objects.registry import ObjectRegistry
from spore_core.training.config import TrainArgs, policy_config
from spore_core.training.episode import Episode
from spore_core.training.records import SceneRecord
from spore_core.training.rollouts import collect_rollouts


class RolloutWorker:
    """One actor: the scenes, the registry and a policy whose weights each call replaces (CPU, one thread)."""

    def __init__(self, records: list[SceneRecord], registry: ObjectRegistry, args: TrainArgs) -> None:
        from spore_core.agent.policy import SporePolicy

        torch.set_num_threads(1)
        self.records, self.registry, self.args = records, registry, args
        self.policy = SporePolicy(policy_config(args))

    def collect(
        self, weights: dict[str, torch.Tensor], scenes: list[tuple[int, int]], epoch: int, expert_mix: float
    ) -> list[Episode]:
        self.policy.load_state_dict(weights)
        return collect_rollouts(self.policy, self.records, self.registry, self.args, scenes, epoch, expert_mix)


class RayRollouts:
    """A ``collect`` for :func:`spore_core.training.train.train`: ``n_workers`` :class:`RolloutWorker` actors.

    Use as a context manager (the Ray session and the actors end with it)::

        with RayRollouts(RayTarget("local"), 2) as collect:
            train(args, collect=collect)
    """

    def __init__(self, target: RayTarget, n_workers: int = 2) -> None:
        if n_workers < 1:
            raise ValueError(f"n_workers must be >= 1, got {n_workers}")
        self.target, self.n_workers = target, n_workers
        self._session: Any = None
        self._ray: Any = None
        self._actors: list[Any] = []
        self._for: tuple[int, int] | None = None
        self._refs: tuple[Any, ...] = ()

    def __enter__(self) -> RayRollouts:
        self._session = ray_session(self.target)
        self._ray = self._session.__enter__()
        return self

    def __exit__(self, *exc: Any) -> None:
        for a in self._actors:
            self._ray.kill(a)
        self._actors = []
        self._session.__exit__(*exc)

    def _workers(self, records: list[SceneRecord], registry: ObjectRegistry, args: TrainArgs) -> list[Any]:
        key = (id(records), id(registry))
        if self._for != key:  # first call (the actors keep the scenes from then on)
            actor = self._ray.remote(
                num_cpus=self.target.cpus_per_unit,
                max_restarts=self.target.max_retries,
                max_task_retries=self.target.max_retries,
            )(RolloutWorker)
            self._refs = self._ray.put(records), self._ray.put(registry)  # held: a restarted actor reads them again
            self._actors = [actor.remote(*self._refs, args) for _ in range(self.n_workers)]
            self._for = key
        return self._actors

    def __call__(
        self,
        policy: Any,
        records: list[SceneRecord],
        registry: ObjectRegistry,
        args: TrainArgs,
        scenes: list[tuple[int, int]],
        epoch: int,
        expert_mix: float,
    ) -> list[Episode]:
        actors = self._workers(records, registry, args)
        weights = self._ray.put({k: v.detach().cpu() for k, v in policy.state_dict().items()})
        n = len(actors)
        shares = [scenes[k * len(scenes) // n : (k + 1) * len(scenes) // n] for k in range(n)]
        calls = [a.collect.remote(weights, sh, epoch, expert_mix) for a, sh in zip(actors, shares) if sh]
        return [e for part in self._ray.get(calls) for e in part]
