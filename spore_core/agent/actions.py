"""Discrete pose-update actions of the SporeAgent policy, the symmetry-aware expert, and the step.

Every object is refined in its *reference frame*: the object frame under the initial pose ``T0`` (camera from
reference), so that the observation and the rotation axes are aligned with the object's canonical (symmetry)
axes. The current estimate is the relative pose ``T_rel`` (reference from object), the camera pose is
``T0 @ T_rel``; at the start ``T_rel`` is the identity.

Per object the action is 6 class indices (translation x, y, z, then rotation x, y, z), each in 0..10:
5 negative steps, stay (5), 5 positive steps with magnitudes :data:`STEPS` (normalised units for translation,
i.e. multiples of the model radius, radians for rotation). The update is disentangled (seed facts):

- rotation about the object's current centroid: ``R <- dR R`` with ``dR = Rz Ry Rx`` of the three angles;
- translation added to the centroid: ``c <- c + radius * dt``.

Rotating about the centroid leaves it in place, so the translation and rotation errors decouple exactly, and the
expert can read both off the pose error directly.
"""

from __future__ import annotations

import numpy as np
import torch

from spore_core.agent.refine_params import DECODINGS
from spore_core.geometry import euler_xyz_to_matrix, invert_pose, matrix_to_euler_xyz
from spore_core.objects.symmetry import closest_symmetric_poses

#: step magnitudes per axis (normalised units / radians), smallest first
STEPS: tuple[float, ...] = (0.0033, 0.01, 0.03, 0.09, 0.27)
N_CLASSES = 2 * len(STEPS) + 1  # 11
STAY = len(STEPS)  # class index of "stay"
#: (11,) signed step per class index: -0.27 ... -0.0033, 0, 0.0033 ... 0.27
STEP_VALUES = np.array([-s for s in STEPS[::-1]] + [0.0] + list(STEPS), dtype=np.float64)


def _check_actions(actions: torch.Tensor | np.ndarray) -> None:
    if actions.ndim != 2 or actions.shape[1] != 6:
        raise ValueError(f"actions must have shape (B, 6), got {tuple(actions.shape)}")
    if actions.min() < 0 or actions.max() >= N_CLASSES:
        raise ValueError(
            f"action classes must lie in 0..{N_CLASSES - 1}, got {int(actions.min())}..{int(actions.max())}"
        )


def actions_to_deltas(actions: torch.Tensor, dtype: torch.dtype = torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, 6) long class indices -> (B, 3) translation in normalised units and (B, 3) Euler XYZ angles (rad)."""
    _check_actions(actions)
    values = torch.as_tensor(STEP_VALUES, dtype=dtype, device=actions.device)[actions]
    return values[:, :3], values[:, 3:]


def apply_actions(
    T_rel: torch.Tensor, actions: torch.Tensor, centroid: torch.Tensor, radius: torch.Tensor
) -> torch.Tensor:
    """One disentangled step: rotate about the current centroid, then move the centroid.

    Args:
        T_rel: (B, 4, 4) reference-from-object poses (reference = object frame under the initial pose).
        actions: (B, 6) long class indices (translation xyz, rotation xyz).
        centroid: (B, 3) model centroids in the object frame, metres.
        radius: (B,) model radii, metres (the normalisation of the translation steps).
    Returns:
        (B, 4, 4) updated poses, same dtype as ``T_rel``.
    """
    if T_rel.ndim != 3 or T_rel.shape[1:] != (4, 4):
        raise ValueError(f"T_rel must have shape (B, 4, 4), got {tuple(T_rel.shape)}")
    if actions.shape[0] != T_rel.shape[0] or centroid.shape != (T_rel.shape[0], 3) or radius.shape != (T_rel.shape[0],):
        raise ValueError(
            f"batch mismatch: T_rel {tuple(T_rel.shape)}, actions {tuple(actions.shape)}, "
            f"centroid {tuple(centroid.shape)}, radius {tuple(radius.shape)}"
        )
    dt, angles = actions_to_deltas(actions, T_rel.dtype)  # float64 poses get float64 steps: exact updates
    dR = euler_xyz_to_matrix(angles)
    R = T_rel[:, :3, :3]
    c_now = (R @ centroid.to(T_rel.dtype)[:, :, None])[:, :, 0] + T_rel[:, :3, 3]
    R_new = dR @ R
    c_new = c_now + radius.to(T_rel.dtype)[:, None] * dt.to(T_rel.dtype)
    out = torch.zeros_like(T_rel)
    out[:, :3, :3] = R_new
    out[:, :3, 3] = c_new - (R_new @ centroid.to(T_rel.dtype)[:, :, None])[:, :, 0]
    out[:, 3, 3] = 1.0
    return out


def pose_error_deltas(
    T_rel: np.ndarray, T_target_rel: np.ndarray, centroid: np.ndarray, radius: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Remaining error in action units.

    Args:
        T_rel: (B, 4, 4) current reference-from-object poses.
        T_target_rel: (B, 4, 4) target poses in the same reference frames.
        centroid: (B, 3) model centroids (object frame, metres); radius: (B,) metres.
    Returns:
        (B, 3) centroid offset in normalised units and (B, 3) Euler XYZ angles of ``R_target R^T`` (radians).
    """
    c_now = np.einsum("bij,bj->bi", T_rel[:, :3, :3], centroid) + T_rel[:, :3, 3]
    c_tgt = np.einsum("bij,bj->bi", T_target_rel[:, :3, :3], centroid) + T_target_rel[:, :3, 3]
    dt = (c_tgt - c_now) / radius[:, None]
    dR = T_target_rel[:, :3, :3] @ np.swapaxes(T_rel[:, :3, :3], -1, -2)
    return dt, matrix_to_euler_xyz(dR)


def deltas_to_classes(delta: np.ndarray) -> np.ndarray:
    """(..., k) signed remaining errors -> (..., k) class indices: the largest step not exceeding |delta|.

    Below the smallest step the class is "stay".
    """
    mag = np.abs(np.asarray(delta, dtype=np.float64))
    n_fit = np.sum(mag[..., None] >= np.asarray(STEPS), axis=-1)  # 0 = stay, 5 = the largest step
    return (STAY + np.sign(delta).astype(np.int64) * n_fit).astype(np.int64)


def expert_actions(
    T_rel: np.ndarray,
    T0: np.ndarray,
    T_gt: np.ndarray,
    symmetries: list[np.ndarray],
    centroid: np.ndarray,
    radius: np.ndarray,
) -> np.ndarray:
    """The expert: per axis the largest step towards the closest symmetric ground truth.

    Args:
        T_rel: (B, 4, 4) current reference-from-object poses.
        T0: (B, 4, 4) camera-from-reference (initial) poses.
        T_gt: (B, 4, 4) camera-from-object ground truth.
        symmetries: B arrays (S_b, 4, 4) of object symmetry transforms, identity first.
        centroid: (B, 3) metres; radius: (B,) metres.
    Returns:
        (B, 6) int64 class indices.
    """
    B = len(T_rel)
    if not (len(T0) == len(T_gt) == len(symmetries) == len(centroid) == len(radius) == B):
        raise ValueError("expert_actions: all inputs need the same batch size")
    T_cam = T0 @ T_rel
    if B == 0:
        return np.zeros((0, 6), dtype=np.int64)
    target = closest_symmetric_poses(T_cam, T_gt, symmetries)
    target_rel = invert_pose(T0) @ target
    dt, dr = pose_error_deltas(T_rel, target_rel, centroid, radius)
    return np.concatenate([deltas_to_classes(dt), deltas_to_classes(dr)], axis=-1)


def decode_actions(logits: torch.Tensor, mode: str = "expected", threshold: float = 0.5) -> torch.Tensor:
    """(B, 6, 11) per-axis logits -> (B, 6) long class indices.

    Modes:
        "greedy": the most likely class per axis.
        "confident": the most likely class where its probability is at least ``threshold``, else "stay".
        "expected": the class whose step is nearest to the expected step under the distribution, so that an
            uncertain axis (mass split between + and -) hedges towards small steps instead of committing to a
            large one; the action stays one of the 11 discrete steps.
    """
    if logits.ndim != 3 or logits.shape[1:] != (6, N_CLASSES):
        raise ValueError(f"logits must have shape (B, 6, {N_CLASSES}), got {tuple(logits.shape)}")
    if mode == "greedy":
        return logits.argmax(-1)
    probs = torch.softmax(logits, -1)
    if mode == "confident":
        best = probs.max(-1)
        return torch.where(best.values >= threshold, best.indices, torch.full_like(best.indices, STAY))
    if mode == "expected":
        values = torch.as_tensor(STEP_VALUES, dtype=probs.dtype, device=probs.device)
        mean = (probs * values).sum(-1, keepdim=True)  # (B, 6, 1)
        return (values - mean).abs().argmin(-1)
    raise ValueError(f"unknown decoding {mode!r}; expected one of {DECODINGS}")
