"""The reward of a training step: Chamfer alignment to the ground truth and the stability proxy.

Reward per step ``(alignment + stable - 0.5) / 2``: alignment +0.5 / -0.1 / -0.6 when the Chamfer distance to the
ground truth drops / stays / grows, stable +0.5 when the object is physically plausible
(:class:`spore_core.training.batched_env.BatchedEnv` adds them up)."""

from __future__ import annotations

import numpy as np
import torch

#: contact / intersection tolerance of the stability reward, metres (seed facts: eps = 1 cm)
EPS_CONTACT_M = 0.01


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
