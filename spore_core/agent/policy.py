"""The SporeAgent policy network: a shared PointNet embedding of source and target, action and value heads.

Narrower than the paper's 7-64-128-256-512-1024 embedding (about 3.9 M parameters, ~21 ms per object-step on
these CPUs) so that 6 objects x 10 iterations fit the latency budget. The target embedding does not change
between iterations and is computed once per frame (:meth:`SporePolicy.embed`), the source embedding each step.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file
from torch import nn

from spore_core.agent.actions import N_CLASSES

IN_CHANNELS = 7


@dataclass(frozen=True)
class PolicyConfig:
    """Architecture of :class:`SporePolicy` (stored next to the weights).

    Attributes:
        widths: output channels of the shared per-point layers (the last is the global feature size).
        head_hidden: hidden sizes of the translation and rotation heads.
        value_hidden: hidden size of the value head.
        n_classes: size of the optional class one-hot (0 = off: any registry mesh works without retraining).
        n_points: points per cloud the weights were trained with (inference may use another count).
    """

    widths: tuple[int, ...] = (64, 128, 256)
    head_hidden: tuple[int, ...] = (256, 128)
    value_hidden: int = 128
    n_classes: int = 0
    n_points: int = 256

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> PolicyConfig:
        known = {k: d[k] for k in cls.__dataclass_fields__ if k in d}
        for k in ("widths", "head_hidden"):
            if k in known:
                known[k] = tuple(int(x) for x in known[k])
        return cls(**known)


def _mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class SporePolicy(nn.Module):
    """PointNet embedding + heads; outputs per-axis logits for translation and rotation and a state value."""

    def __init__(self, config: PolicyConfig | None = None) -> None:
        super().__init__()
        self.config = config or PolicyConfig()
        c = self.config
        if len(c.widths) < 1 or min(c.widths) < 1:
            raise ValueError(f"widths must be positive, got {c.widths}")
        layers: list[nn.Module] = []
        prev = IN_CHANNELS
        for i, w in enumerate(c.widths):
            # a per-point Linear over (B, N, C) is a 1x1 Conv1d without the transposes
            layers.append(nn.Linear(prev, w))
            if i < len(c.widths) - 1:
                layers.append(nn.ReLU())
            prev = w
        self.embedding = nn.Sequential(*layers)
        state = 2 * c.widths[-1] + c.n_classes
        self.head_t = _mlp([state, *c.head_hidden, 3 * N_CLASSES])
        self.head_r = _mlp([state, *c.head_hidden, 3 * N_CLASSES])
        self.head_v = _mlp([state, c.value_hidden, 1])

    def embed(self, cloud: torch.Tensor) -> torch.Tensor:
        """(B, N, 7) normalised cloud -> (B, F) max-pooled global feature."""
        if cloud.ndim != 3 or cloud.shape[-1] != IN_CHANNELS:
            raise ValueError(f"cloud must have shape (B, N, {IN_CHANNELS}), got {tuple(cloud.shape)}")
        return self.embedding(cloud).amax(dim=1)

    def heads(
        self, source_feat: torch.Tensor, target_feat: torch.Tensor, class_onehot: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Global features (B, F) each -> translation logits (B, 3, 11), rotation logits (B, 3, 11), value (B,)."""
        parts = [source_feat, target_feat]
        if self.config.n_classes:
            if class_onehot is None or class_onehot.shape != (source_feat.shape[0], self.config.n_classes):
                raise ValueError(f"this policy needs a (B, {self.config.n_classes}) class one-hot")
            parts.append(class_onehot.to(source_feat.dtype))
        state = torch.cat(parts, dim=-1)
        lt = self.head_t(state).reshape(-1, 3, N_CLASSES)
        lr = self.head_r(state).reshape(-1, 3, N_CLASSES)
        return lt, lr, self.head_v(state)[:, 0]

    def forward(
        self, source: torch.Tensor, target: torch.Tensor, class_onehot: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Clouds (B, N, 7) each -> (B, 3, 11), (B, 3, 11), (B,)."""
        return self.heads(self.embed(source), self.embed(target), class_onehot)


def action_logits(lt: torch.Tensor, lr: torch.Tensor) -> torch.Tensor:
    """Stack the heads into (B, 6, 11) logits in action order (translation xyz, rotation xyz)."""
    return torch.cat([lt, lr], dim=1)


def greedy_actions(lt: torch.Tensor, lr: torch.Tensor) -> torch.Tensor:
    """(B, 6) long: the most likely class per axis."""
    return action_logits(lt, lr).argmax(dim=-1)


def save_weights(policy: SporePolicy, path: str | Path, extra: dict | None = None) -> None:
    """Weights as safetensors plus a JSON sidecar ``<path>.json`` holding the :class:`PolicyConfig` (and
    ``extra`` provenance: command, validation figures)."""
    path = Path(path)
    save_file({k: v.detach().cpu().contiguous() for k, v in policy.state_dict().items()}, str(path))
    meta = {"policy": policy.config.to_dict(), **(extra or {})}
    Path(str(path) + ".json").write_text(json.dumps(meta, indent=2, default=str))


def load_policy(path: str | Path, device: torch.device | str = "cpu") -> SporePolicy:
    """Load weights saved by :func:`save_weights` (safetensors: tensors only, no pickle), in eval mode."""
    path = Path(path)
    side = Path(str(path) + ".json")
    if not path.exists() or not side.exists():
        raise FileNotFoundError(f"weights {path} or their config {side} are missing")
    cfg = PolicyConfig.from_dict(json.loads(side.read_text())["policy"])
    policy = SporePolicy(cfg)
    policy.load_state_dict(load_file(str(path), device="cpu"))
    return policy.to(torch.device(device)).eval()
