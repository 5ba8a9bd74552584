"""The one policy rollout: the refiner's inference loop, training's episodes and its validation all run this.

Per scene the target is embedded once; then ``iterations`` steps, each one batched forward pass over all M objects:

    source observation (with the surface-distance channel under the current poses of *all* objects)
    -> policy.heads(policy.embed(source), target feature) -> action logits -> choose actions -> apply_actions

What differs between the callers is passed in: how actions are chosen (decoded, sampled, mixed with the expert:
``choose_actions``), which objects move (``active``), and what is recorded per step (``on_step`` gets a
:class:`RolloutStep`). The rollout runs under the caller's grad mode: the refiner and validation use
``torch.inference_mode``, training ``torch.no_grad`` (its recorded sources are replayed under autograd later).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from spore_core.agent.actions import STAY, apply_actions
from spore_core.agent.observation import SceneTensors
from spore_core.agent.policy import SporePolicy, action_logits

#: (logits (M, 6, N_CLASSES), T_rel (M, 4, 4) float64 before the step) -> (M, 6) long action classes
ChooseActions = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


@dataclass(frozen=True)
class RolloutStep:
    """One step of a rollout, as :func:`rollout` hands it to ``on_step`` (M objects, N points per cloud).

    Attributes:
        index: step number k, 0-based (pose k + 1 of the returned list is this step's result).
        source: (M, N, 7) float32 source observation the policy saw, before the step.
        logits: (M, 6, N_CLASSES) float32 action logits of that observation.
        value: (M,) float32 value-head output.
        actions: (M, 6) long executed classes (STAY for inactive objects).
        T_rel: (M, 4, 4) float64 reference-from-object poses after the step.
        pose: (M, 4, 4) float64 camera-from-object poses after the step, metres (``st.poses(T_rel)``).
        surface_distance: (M, N) float32 source distance channel in radii under the poses after the step, or None
            where :func:`rollout` does not compute it (after the last step, or with the channel off, unless
            ``distance_every_step``).
    """

    index: int
    source: torch.Tensor
    logits: torch.Tensor
    value: torch.Tensor
    actions: torch.Tensor
    T_rel: torch.Tensor
    pose: torch.Tensor
    surface_distance: torch.Tensor | None


def identity_T_rel(st: SceneTensors) -> torch.Tensor:
    """(M, 4, 4) float64 identity reference-from-object poses: where every rollout starts (``st.poses`` of it = T0)."""
    return torch.eye(4, dtype=torch.float64, device=st.T0.device).repeat(st.T0.shape[0], 1, 1)


def rollout(
    policy: SporePolicy,
    st: SceneTensors,
    iterations: int,
    choose_actions: ChooseActions,
    *,
    active: torch.Tensor | None = None,
    on_step: Callable[[RolloutStep], None] | None = None,
    distance_every_step: bool = False,
    lap: Callable[[str], None] | None = None,
) -> list[torch.Tensor]:
    """Run the policy for ``iterations`` steps on all M objects of one scene together.

    Args:
        policy: the network.
        st: the scene's constant tensors (:func:`spore_core.agent.observation.build_scene_tensors`).
        iterations: steps T >= 0.
        choose_actions: logits and the pre-step ``T_rel`` -> (M, 6) long classes (:data:`ChooseActions`).
        active: (M,) bool; inactive objects take STAY every step (None = all move).
        on_step: called after every step with its :class:`RolloutStep`.
        distance_every_step: compute the surface distance of every new pose, after the last step and with the
            scene's channel off too (training's stability reward reads it); False computes it only where the
            next observation needs it.
        lap: called with "policy" after each forward pass and step and with "surface_distance" after each
            distance computation (the refiner's stage timings); None = no timing.
    Returns:
        T + 1 camera-from-object poses, each (M, 4, 4) float64 metres; index 0 = the initial poses ``st.T0``.
    """
    tick = lap if lap is not None else (lambda name: None)
    with_distance = st.use_plausibility_channel or distance_every_step

    def distance(T_rel: torch.Tensor) -> torch.Tensor | None:
        return st.surface_distance(T_rel) if with_distance else None

    T_rel = identity_T_rel(st)
    tgt_feat = policy.embed(st.target_input())  # the target does not move: embedded once
    poses = [st.poses(T_rel)]
    tick("policy")
    sd = distance(T_rel) if iterations > 0 else None
    for k in range(iterations):
        tick("surface_distance")
        src = st.source(T_rel, sd)
        lt, lr, value = policy.heads(policy.embed(src), tgt_feat)
        logits = action_logits(lt, lr)
        actions = choose_actions(logits, T_rel)
        if active is not None:
            actions = torch.where(active[:, None], actions, torch.full_like(actions, STAY))
        T_rel = apply_actions(T_rel, actions, st.centroid.double(), st.radius.double())
        poses.append(st.poses(T_rel))
        tick("policy")
        sd = distance(T_rel) if (k + 1 < iterations or distance_every_step) else None
        if on_step is not None:
            on_step(RolloutStep(k, src, logits, value, actions, T_rel, poses[-1], sd))
    return poses
