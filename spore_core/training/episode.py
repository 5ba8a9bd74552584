"""One object's trajectory of a training rollout: what the rollouts fill and the updates replay."""

from __future__ import annotations

from dataclasses import dataclass

import torch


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
