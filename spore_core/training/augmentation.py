"""The per-epoch augmentation of a training scene: initial errors, plane jitter, foreground resampling, and the
policy's per-scene tensors built from them (:func:`scene_setup`)."""

from __future__ import annotations

import numpy as np

from spore_core.agent.observation import SceneTensors, TargetClouds, build_scene_tensors, resample_indices
from spore_core.geometry import axis_angle_to_matrix
from spore_core.objects.registry import ObjectModel, ObjectRegistry
from spore_core.training.config import TrainArgs
from spore_core.training.records import SceneRecord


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
