"""Validation after every epoch: ADD / AD AUC of the deterministic policy on held-out scenes."""

from __future__ import annotations

from dataclasses import asdict

import numpy as np
import torch

from spore_core.agent.actions import decode_actions
from spore_core.agent.observation import SceneTensors
from spore_core.agent.policy import SporePolicy
from spore_core.agent.rollout import rollout
from spore_core.objects.registry import ObjectRegistry
from spore_core.training.augmentation import scene_setup
from spore_core.training.config import TrainArgs
from spore_core.training.records import SceneRecord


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
