"""Batched training environment: B training scenes rolled out together, one batched step for all their objects.

One scene at a time (:func:`spore_core.training.rollouts.rollout_scene`, which is this environment with B = 1) a step
is one policy forward pass over its few objects (about 4 in the training set), one surface-distance call, one expert
call, one reward. Here the scenes of a batch are stacked into one :class:`spore_core.agent.observation.SceneTensors`
(:func:`spore_core.agent.observation.stack_scenes`) and run through the core's one rollout
(:func:`spore_core.agent.rollout.rollout`), so every step is one forward pass, one surface distance (pairs only
within a scene, each scene's plane), one expert call and one reward over all objects of all B scenes.

What stays per scene, in the same order as the one-scene path: the augmentation
(:func:`spore_core.training.augmentation.scene_setup`, the same draws from the numpy generator, so a batch sees
exactly the scenes the one-scene path would) and the stability proxy (its plane). With actions that do not sample
(a decoding without exploration, or the expert) the episodes are bit-identical to those of :func:`rollout_scene`
scene by scene (tests/test_batched_env.py); sampled actions draw from the torch generator in another order, so
there they are equal in distribution only.

What does not change between epochs is kept per record (:class:`SceneStatics`: models, symmetries, centroids,
radii, ground truth); the initial errors and the target resampling are the per-epoch augmentation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from spore_core.agent.actions import N_CLASSES, decode_actions, expert_actions
from spore_core.agent.observation import stack_scenes
from spore_core.agent.policy import SporePolicy
from spore_core.agent.rollout import RolloutStep, identity_T_rel, rollout
from spore_core.agent.scene_distance import scene_bounds
from spore_core.objects.registry import ObjectModel, ObjectRegistry
from spore_core.training.augmentation import scene_setup
from spore_core.training.config import TrainArgs
from spore_core.training.episode import Episode
from spore_core.training.records import SceneRecord
from spore_core.training.rewards import chamfer, stable_mask

#: model reference points per object in the Chamfer alignment reward (as the one-scene path)
CHAMFER_POINTS = 128


@dataclass
class SceneStatics:
    """What one training record contributes to every epoch unchanged (M objects).

    Attributes:
        models: the M object models; symmetries: M arrays (S_i, 4, 4), identity first.
        centroid: (M, 3) object-frame centroids, metres; radius: (M,) metres; gt_poses: (M, 4, 4) camera-from-object.
    """

    models: list[ObjectModel]
    symmetries: list[np.ndarray]
    centroid: np.ndarray
    radius: np.ndarray
    gt_poses: np.ndarray


class BatchedEnv:
    """Training scenes rolled out B at a time (:meth:`rollout`); per-record constants computed once.

    Args:
        records: the training scenes (:func:`spore_core.training.records.make_records`); registry: their models.
    """

    def __init__(self, records: list[SceneRecord], registry: ObjectRegistry) -> None:
        self.records = records
        self.registry = registry
        self._statics: dict[int, SceneStatics] = {}

    def statics(self, i: int) -> SceneStatics:
        """:class:`SceneStatics` of record ``i`` (computed on first use)."""
        if i not in self._statics:
            rec = self.records[i]
            models = [self.registry[int(o)] for o in rec.object_ids]
            self._statics[i] = SceneStatics(
                models,
                [m.symmetries for m in models],
                np.array([m.centroid for m in models]),
                np.array([m.radius for m in models]),
                np.asarray(rec.gt_poses),
            )
        return self._statics[i]

    @torch.no_grad()
    def rollout(
        self,
        policy: SporePolicy,
        indices: list[int] | np.ndarray,
        args: TrainArgs,
        rng: np.random.Generator,
        gen: torch.Generator,
        expert_mix: float = 0.0,
    ) -> list[Episode]:
        """Roll the policy out on records ``indices`` together; the expert labels every state.

        The same episodes, scene after scene and object after object, as ``[rollout_scene(r) for r in
        indices]`` (actions chosen as there: sampled, or ``args.rollout_decoding`` with ``args.explore``, the
        expert executed with probability ``expert_mix``).
        """
        sts = []
        for i in indices:  # per scene, in order: the same generator draws as the one-scene path
            profile = "posecnn" if rng.random() < args.posecnn_init_frac else "train"
            sts.append(scene_setup(self.records[int(i)], self.registry, args, rng, init_profile=profile)[0])
        statics = [self.statics(int(i)) for i in indices]
        st = stack_scenes(sts)
        bounds = scene_bounds(st.scene_index)
        M = len(st.T0)
        T0 = st.T0.cpu().numpy()
        syms = [s for x in statics for s in x.symmetries]
        cen, rad = np.concatenate([x.centroid for x in statics]), np.concatenate([x.radius for x in statics])
        gt = np.concatenate([x.gt_poses for x in statics])
        planes = st.plane.cpu().numpy()
        gt_t = torch.as_tensor(gt, dtype=torch.float32, device=st.T0.device)
        cham_pts = st.ref_points[:, :CHAMFER_POINTS]
        gt_cloud = cham_pts @ gt_t[:, :3, :3].transpose(1, 2) + gt_t[:, None, :3, 3]

        def cloud(T_cam_obj: torch.Tensor) -> torch.Tensor:
            T = T_cam_obj.float()
            return cham_pts @ T[:, :3, :3].transpose(1, 2) + T[:, None, :3, 3]

        cd = chamfer(cloud(st.poses(identity_T_rel(st))), gt_cloud)
        rec_src, rec_a, rec_e, rec_lp, rec_v, rec_r = [], [], [], [], [], []  # per step, (M, ...) each

        def choose(logits: torch.Tensor, T_rel: torch.Tensor) -> torch.Tensor:
            probs = torch.softmax(logits, -1).reshape(-1, N_CLASSES)
            a = torch.multinomial(probs, 1, generator=gen).reshape(M, 6)
            if args.rollout_decoding != "sample":
                use_det = torch.rand(M, 1, generator=gen) >= args.explore
                a = torch.where(use_det, decode_actions(logits, args.rollout_decoding), a)
            e = expert_actions(T_rel.cpu().numpy(), T0, gt, syms, cen, rad)
            rec_e.append(torch.as_tensor(e))
            if expert_mix > 0:
                use_e = torch.rand(M, 1, generator=gen) < expert_mix
                a = torch.where(use_e, torch.as_tensor(e, device=a.device), a)
            return a

        def record(step: RolloutStep) -> None:
            nonlocal cd
            lp = torch.log_softmax(step.logits, -1).gather(-1, step.actions[..., None])[..., 0].sum(-1)
            cd_new = chamfer(cloud(step.pose), gt_cloud)
            align = torch.where(cd_new < cd - 1e-6, 0.5, torch.where(cd_new > cd + 1e-6, -0.6, -0.1))
            cd = cd_new
            T_cam = step.pose.cpu().numpy()
            pts = np.einsum("mij,mnj->mni", T_cam[:, :3, :3], st.model_points.cpu().numpy()) + T_cam[:, None, :3, 3]
            cen_cam = np.einsum("mij,mj->mi", T_cam[:, :3, :3], cen) + T_cam[:, :3, 3]
            sd_m = (step.surface_distance * st.radius[:, None]).cpu().numpy()
            stable = np.concatenate(
                [stable_mask(sd_m[a:b], pts[a:b], cen_cam[a:b], planes[s]) for s, (a, b) in enumerate(bounds)]
            )
            reward = (align.cpu() + 0.5 * torch.as_tensor(stable, dtype=torch.float32) - 0.5) / 2.0
            rec_src.append(step.source), rec_a.append(step.actions), rec_lp.append(lp), rec_v.append(step.value)
            rec_r.append(reward)

        rollout(policy, st, args.iterations, choose, on_step=record, distance_every_step=True)
        tgt = st.target_input()
        S = torch.stack(rec_src, 1)
        A, E = torch.stack(rec_a, 1), torch.stack(rec_e, 1)
        LP, V, R = torch.stack(rec_lp, 1), torch.stack(rec_v, 1), torch.stack(rec_r, 1)
        return [Episode(tgt[i], S[i], A[i], E[i], LP[i], V[i], R[i]) for i in range(M)]
