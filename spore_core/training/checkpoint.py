"""The resumable checkpoint of a run in its output directory: network and optimiser tensors in
``checkpoint.safetensors`` (written atomically), the run's state in ``state.json``."""

from __future__ import annotations

import json
import os
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from spore_core.agent.policy import SporePolicy


def save_checkpoint(out: Path, policy: SporePolicy, optim: torch.optim.Optimizer, state: dict) -> None:
    """Write the network, the optimiser state and ``state`` (JSON) to ``out``."""
    tensors = {f"model.{k}": v.detach().cpu().contiguous() for k, v in policy.state_dict().items()}
    opt_state = optim.state_dict()
    for pid, s in opt_state["state"].items():
        for k, v in s.items():
            tensors[f"optim.{pid}.{k}"] = torch.as_tensor(v).detach().cpu().contiguous().clone()
    tmp = out / "checkpoint.tmp.safetensors"
    save_file(tensors, str(tmp))
    os.replace(tmp, out / "checkpoint.safetensors")
    (out / "state.json").write_text(json.dumps(state, indent=2))


def load_checkpoint(out: Path, policy: SporePolicy, optim: torch.optim.Optimizer) -> dict:
    """Load :func:`save_checkpoint`'s network and optimiser state from ``out`` into ``policy`` and ``optim``;
    returns the state."""
    t = load_file(str(out / "checkpoint.safetensors"))
    policy.load_state_dict({k[6:]: v for k, v in t.items() if k.startswith("model.")})
    opt_state = optim.state_dict()
    for key, v in t.items():
        if key.startswith("optim."):
            _, pid, name = key.split(".", 2)
            opt_state["state"].setdefault(int(pid), {})[name] = v
    optim.load_state_dict(opt_state)
    return json.loads((out / "state.json").read_text())
