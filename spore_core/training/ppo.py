"""The learning step: imitation of the expert plus alpha x PPO, replayed over a buffer of episodes.

    loss = CE(policy, expert) + alpha * (PPO clip loss + value_coef * value loss - entropy_coef * entropy)

with advantages by GAE over each object's terminating episode."""

from __future__ import annotations

import torch

from spore_core.agent.policy import SporePolicy, action_logits
from spore_core.training.config import TrainArgs
from spore_core.training.episode import Episode


def gae(rewards: torch.Tensor, values: torch.Tensor, gamma: float, lam: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, T) rewards and values of terminating episodes -> advantages and returns, (B, T) each."""
    B, T = rewards.shape
    adv = torch.zeros_like(rewards)
    last = torch.zeros(B)
    for t in reversed(range(T)):
        next_v = values[:, t + 1] if t + 1 < T else torch.zeros(B)
        delta = rewards[:, t] + gamma * next_v - values[:, t]
        last = delta + gamma * lam * last
        adv[:, t] = last
    return adv, adv + values


def ppo_objective(ratio: torch.Tensor, adv: torch.Tensor, clip: float, dual_clip: float = 0.0) -> torch.Tensor:
    """Clipped PPO loss (to minimise) of (K,) probability ratios and advantages; with ``dual_clip`` = c > 1 the
    objective of negative advantages is bounded below by c x advantage (dual-clip PPO), so one action the old
    policy found improbable cannot dominate the batch."""
    obj = torch.minimum(ratio * adv, ratio.clamp(1 - clip, 1 + clip) * adv)
    if dual_clip > 0:
        obj = torch.where(adv < 0, torch.maximum(obj, dual_clip * adv), obj)
    return -obj.mean()


def update(
    policy: SporePolicy, optim: torch.optim.Optimizer, buffer: list[Episode], args: TrainArgs, gen: torch.Generator
) -> dict[str, float]:
    """Replay the buffer once in batches of ``batch_objects`` objects; returns mean losses."""
    rewards = torch.stack([e.rewards for e in buffer])
    values = torch.stack([e.values for e in buffer])
    adv, ret = gae(rewards, values, args.gamma, args.gae_lambda)
    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    order = torch.cat([torch.randperm(len(buffer), generator=gen) for _ in range(args.replay_passes)])
    logs: dict[str, list[float]] = {k: [] for k in ("loss", "il", "ppo", "value", "entropy", "expert_acc")}
    T = args.iterations
    n_states = args.update_states or T
    for start in range(0, len(order), args.batch_objects):
        idx = order[start : start + args.batch_objects].tolist()
        B = len(idx)
        # (B, n_states) states of each object: all T in order, or n_states of them at random
        steps = (
            torch.arange(T).expand(B, T)
            if n_states >= T
            else torch.stack([torch.randperm(T, generator=gen)[:n_states] for _ in idx])
        )
        pick = lambda name, idx=idx, steps=steps: torch.stack([getattr(buffer[i], name)[s] for i, s in zip(idx, steps)])  # noqa: E731
        tgt = torch.stack([buffer[i].target for i in idx])
        src = pick("sources").flatten(0, 1)  # (B*n_states, N, 7)
        tgt_feat = policy.embed(tgt).repeat_interleave(steps.shape[1], dim=0)  # the target embedded once per object
        lt, lr, v = policy.heads(policy.embed(src), tgt_feat)
        logits = action_logits(lt, lr)  # (B*n_states, 6, 11)
        logsm = torch.log_softmax(logits, -1)
        experts = pick("experts").flatten(0, 1)
        actions = pick("actions").flatten(0, 1)
        il = -logsm.gather(-1, experts[..., None]).mean()
        lp = logsm.gather(-1, actions[..., None])[..., 0].sum(-1)
        ratio = torch.exp(lp - pick("logp").reshape(-1))
        rows = torch.as_tensor(idx)[:, None]
        a = adv[rows, steps].reshape(-1)
        ppo = ppo_objective(ratio, a, args.clip, args.dual_clip)
        vloss = ((v - ret[rows, steps].reshape(-1)) ** 2).mean()
        entropy = -(logsm.exp() * logsm).sum(-1).mean()
        loss = il + args.alpha * (ppo + args.value_coef * vloss - args.entropy_coef * entropy)
        optim.zero_grad()
        loss.backward()
        optim.step()
        acc = (logits.argmax(-1) == experts).float().mean()
        for k, val in zip(logs, (loss, il, ppo, vloss, entropy, acc)):
            logs[k].append(float(val.detach()) * B)
    return {k: sum(v) / len(order) for k, v in logs.items()}
