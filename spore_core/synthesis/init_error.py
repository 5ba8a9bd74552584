"""Initial pose errors: PoseCNN-like errors for evaluation and uniform errors for training augmentation.

Errors are applied in the camera frame, the rotation about the model's (volume) centroid, so the translation
error is the displacement of the centroid and the rotation error is ``rotation_angle(R_init R_gt^T)``.

Profiles:
- ``"posecnn"``: most errors (about 75 %) within 1-3 cm and 5-15 degrees, a heavy tail up to 75 degrees and
  0.75 object radii, and occasional (5 %) 180-degree flips about a bounding-box axis, the typical confusion of
  PoseCNN on (near-)symmetric YCB-Video objects (an exact symmetry for box-like objects, a gross error
  otherwise). The sampled error on top of the (flipped) pose is capped at 75 degrees / 0.75 radii.
- ``"train"``: angle uniform in [0, 75] degrees about a uniformly random axis, translation magnitude uniform in
  [0, 0.75] object radii in a uniformly random direction (SporeAgent's YCB-V augmentation range).
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from spore_core.geometry import axis_angle_to_matrix
from spore_core.objects.registry import ObjectModel

PROFILES = ("posecnn", "train")
MAX_ANGLE_DEG = 75.0
MAX_TRANS_RADII = 0.75


def _unit_vectors(rng: np.random.Generator, n: int) -> np.ndarray:
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def perturb_about_centroid(
    T_gt: np.ndarray, centroid: np.ndarray, dR: np.ndarray, dt: np.ndarray
) -> np.ndarray:
    """Apply a camera-frame rotation ``dR`` (3, 3) about the object's centroid, then add ``dt`` (3,) metres.

    Args:
        T_gt: (4, 4) camera-from-object pose; centroid: (3,) in the object frame.
    Returns:
        (4, 4) pose with ``R = dR R_gt`` and the centroid moved by exactly ``dt``.
    """
    c_cam = T_gt[:3, :3] @ centroid + T_gt[:3, 3]
    T = np.eye(4)
    T[:3, :3] = dR @ T_gt[:3, :3]
    T[:3, 3] = c_cam + dt - T[:3, :3] @ centroid
    return T


def _flip(model: ObjectModel, rng: np.random.Generator) -> np.ndarray:
    """(4, 4) object-frame 180-degree rotation about a random bounding-box axis through the box centre."""
    axis = np.eye(3)[rng.integers(3)]
    R = axis_angle_to_matrix(axis, np.pi)
    c = np.asarray(model.mesh.bounds, dtype=np.float64).mean(axis=0)
    F = np.eye(4)
    F[:3, :3] = R
    F[:3, 3] = c - R @ c
    return F


def sample_init_poses(
    gt_poses: np.ndarray,
    models: Sequence[ObjectModel],
    rng: np.random.Generator,
    profile: str = "posecnn",
    max_angle_deg: float = MAX_ANGLE_DEG,
    max_trans_radii: float = MAX_TRANS_RADII,
    p_flip: float = 0.05,
) -> np.ndarray:
    """Perturb ground-truth poses into initial estimates.

    Args:
        gt_poses: (M, 4, 4) camera-from-object ground truth, metres.
        models: the M objects (their centroid and radius scale the errors).
        rng: the only source of randomness.
        profile: ``"posecnn"`` or ``"train"`` (see the module docstring).
        max_angle_deg / max_trans_radii: caps of the error (the ``"train"`` profile's uniform range).
        p_flip: probability of a 180-degree flip (``"posecnn"`` only).
    Returns:
        (M, 4, 4) initial poses.
    """
    gt = np.asarray(gt_poses, dtype=np.float64)
    if gt.ndim != 3 or gt.shape[1:] != (4, 4):
        raise ValueError(f"gt_poses must be (M, 4, 4), got {gt.shape}")
    if len(models) != gt.shape[0]:
        raise ValueError(f"got {gt.shape[0]} poses but {len(models)} models")
    if profile not in PROFILES:
        raise ValueError(f"unknown init error profile {profile!r}; expected one of {PROFILES}")
    if max_angle_deg < 0 or max_trans_radii < 0:
        raise ValueError("max_angle_deg and max_trans_radii must be non-negative")
    M = gt.shape[0]
    max_angle = np.deg2rad(max_angle_deg)
    out = np.empty_like(gt)
    axes = _unit_vectors(rng, M)
    dirs = _unit_vectors(rng, M)
    for i, (T, model) in enumerate(zip(gt, models)):
        t_cap = max_trans_radii * model.radius
        if profile == "train":
            angle = rng.uniform(0.0, max_angle)
            t_mag = rng.uniform(0.0, t_cap)
        elif rng.random() < 0.75:  # the bulk: 5-15 degrees, 1-3 cm
            angle = np.deg2rad(np.clip(rng.normal(9.0, 3.5), 1.0, 20.0))
            t_mag = np.clip(rng.normal(0.018, 0.006), 0.003, 0.04)
        else:  # heavy tail, roughly log-uniform so that gross errors stay rarer than moderate ones
            angle = np.deg2rad(np.exp(rng.uniform(np.log(10.0), np.log(max(max_angle_deg, 10.0)))))
            t_mag = np.exp(rng.uniform(np.log(0.01), np.log(max(t_cap, 0.0101))))
        angle = min(angle, max_angle)
        t_mag = min(t_mag, t_cap)
        T_base = T
        if profile == "posecnn" and rng.random() < p_flip:
            T_base = T @ _flip(model, rng)
        dR = axis_angle_to_matrix(axes[i], angle)
        out[i] = perturb_about_centroid(T_base, model.centroid, dR, t_mag * dirs[i])
    return out
