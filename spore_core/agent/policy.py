"""The SporeAgent policy network: a shared PointNet embedding of source and target, action and value heads.

Narrower than the paper's 7-64-128-256-512-1024 embedding (about 3.9 M parameters, ~21 ms per object-step on
these CPUs) so that 6 objects x 10 iterations fit the latency budget. The target embedding does not change
between iterations and is computed once per frame (:meth:`SporePolicy.embed`), the source embedding each step.
"""

from __future__ import annotations

import itertools
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file
from torch import nn

from spore_core.agent.actions import N_CLASSES
from spore_core.bounded_io import read_json

IN_CHANNELS = 7
#: Widest layer (and largest class count, point count) a weights sidecar may give: the shipped policy's widest
#: is 256; a width is checked before anything of its size is allocated
MAX_LAYER_WIDTH = 4096
#: Most points per cloud a sidecar may give (a number the weights were trained with, not allocated here)
MAX_CLOUD_POINTS = 1 << 20
#: Most layers of a part of the network a sidecar may give
MAX_LAYERS = 16
#: Most parameters a sidecar's network may have (the shipped one: 0.44 M; 32 M are 128 MB of float32)
MAX_POLICY_PARAMETERS = 32_000_000
#: Largest weights file read (bytes): the parameter limit in float32, with room for the header
MAX_WEIGHTS_BYTES = 4 * MAX_POLICY_PARAMETERS + (1 << 20)
#: Largest weights sidecar (JSON) read (bytes): the config and provenance are a few KB
MAX_SIDECAR_BYTES = 1 << 20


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


def _count(value: object, what: str, limit: int = MAX_LAYER_WIDTH) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= limit:
        raise ValueError(f"{what} must be an integer in [0, {limit}], got {str(value)[:40]}")
    return value


def parameter_count(c: PolicyConfig) -> int:
    """Parameters (weights and biases) of the :class:`SporePolicy` of ``c``, counted without building it."""

    def mlp(sizes: list[int]) -> int:
        return sum((a + 1) * b for a, b in itertools.pairwise(sizes))

    state = 2 * c.widths[-1] + c.n_classes
    heads = 2 * mlp([state, *c.head_hidden, 3 * N_CLASSES]) + mlp([state, c.value_hidden, 1])
    return mlp([IN_CHANNELS, *c.widths]) + heads


def config_from_sidecar(side: Path) -> PolicyConfig:
    """The :class:`PolicyConfig` of a weights sidecar, every size bounded (:data:`MAX_LAYER_WIDTH`,
    :data:`MAX_LAYERS`, :data:`MAX_POLICY_PARAMETERS`) before the network is built.

    Raises:
        ValueError: naming ``side`` and the entry.
    """
    doc = read_json(side, max_bytes=MAX_SIDECAR_BYTES)
    d = doc.get("policy") if isinstance(doc, dict) else None
    if not isinstance(d, dict):
        raise ValueError(f"{side}: no 'policy' object (the network's configuration)")
    known = {}
    for k in PolicyConfig.__dataclass_fields__:
        if k not in d:
            continue
        if k in ("widths", "head_hidden"):
            least = 1 if k == "widths" else 0
            if not isinstance(d[k], list) or not least <= len(d[k]) <= MAX_LAYERS:
                raise ValueError(f"{side}: policy.{k} must be a list of {least} to {MAX_LAYERS} sizes")
            known[k] = tuple(_count(x, f"{side}: policy.{k}") for x in d[k])
            if min(known[k], default=1) < 1:
                raise ValueError(f"{side}: policy.{k} must be positive, got {list(known[k])}")
        else:
            known[k] = _count(d[k], f"{side}: policy.{k}", MAX_CLOUD_POINTS if k == "n_points" else MAX_LAYER_WIDTH)
    cfg = PolicyConfig(**known)
    n = parameter_count(cfg)
    if n > MAX_POLICY_PARAMETERS:
        raise ValueError(f"{side}: the network has {n} parameters, more than the limit {MAX_POLICY_PARAMETERS}")
    return cfg


def load_policy(path: str | Path, device: torch.device | str = "cpu") -> SporePolicy:
    """Load weights saved by :func:`save_weights` (safetensors: tensors only, no pickle), in eval mode.

    Raises:
        FileNotFoundError: the weights or their sidecar are missing; ValueError: naming the file, a sidecar
        out of bounds (:func:`config_from_sidecar`), weights too large, unreadable, not of that network or not
        finite.
    """
    path = Path(path)
    side = Path(str(path) + ".json")
    if not path.exists() or not side.exists():
        raise FileNotFoundError(f"weights {path} or their config {side} are missing")
    policy = SporePolicy(config_from_sidecar(side))
    size = path.stat().st_size
    if size > MAX_WEIGHTS_BYTES:
        raise ValueError(f"{path}: weights file of {size} bytes, larger than the limit of {MAX_WEIGHTS_BYTES} bytes")
    try:
        tensors = load_file(str(path), device="cpu")
        policy.load_state_dict(tensors)
    except Exception as err:  # safetensors' SafetensorError, torch's RuntimeError (missing keys, other shapes)
        raise ValueError(f"{path}: not the weights of the network of {side.name}: {str(err)[:200]}") from err
    bad = [k for k, v in tensors.items() if not bool(torch.isfinite(v).all())]
    if bad:
        raise ValueError(f"{path}: non-finite weights in {len(bad)} tensor(s), first {bad[0]}")
    return policy.to(torch.device(device)).eval()
