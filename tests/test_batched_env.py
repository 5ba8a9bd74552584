"""The batched training environment (spore_core.training.batched_env): B scenes rolled out as one stack give the
episodes of the one-scene path, scene by scene; a short training on its episodes lowers the imitation loss."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from spore_core.agent.observation import stack_scenes
from spore_core.agent.policy import SporePolicy
from spore_core.agent.scene_distance import scene_bounds
from spore_core.training.batched_env import BatchedEnv
from spore_core.training.config import TrainArgs, policy_config
from spore_core.training.ppo import update
from spore_core.training.records import make_records, scene_registry
from spore_core.training.rollouts import rollout_scene

FIELDS = ("target", "sources", "actions", "experts", "rewards")


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """6 generated frames (3 settled scenes x 2 views) of the YCB-V stand-ins."""
    reg = scene_registry("ycbv", 3)
    recs = make_records(reg, 6, 3, str(tmp_path_factory.mktemp("cache")), "t", views_per_scene=2)
    return reg, recs


def _args(**kw) -> TrainArgs:
    base = dict(
        dataset="ycbv",
        n_points=64,
        widths=(16, 32),
        head_hidden=(32,),
        posecnn_init_frac=0.5,
        plausibility_dropout=0.5,
        iterations=4,
    )
    return TrainArgs(**{**base, **kw})


@pytest.mark.parametrize("decoding,expert_mix", [("expected", 0.0), ("sample", 1.0)])
@pytest.mark.slow
def test_batched_rollout_gives_the_one_scene_episodes(data, decoding, expert_mix):
    """Actions that draw nothing (the refiner's decoding, or the expert's action executed): observations, executed
    actions, expert labels and rewards bit-identical; log-probabilities and values to float rounding (the heads'
    matmul over more rows)."""
    reg, recs = data
    args = _args(rollout_decoding=decoding, explore=0.0)
    torch.manual_seed(0)
    policy = SporePolicy(policy_config(args))
    idx = list(range(len(recs)))
    rng, gen = np.random.default_rng(4), torch.Generator().manual_seed(4)
    one = [e for i in idx for e in rollout_scene(policy, recs[i], reg, args, rng, gen, expert_mix)]
    rng, gen = np.random.default_rng(4), torch.Generator().manual_seed(4)
    batched = BatchedEnv(recs, reg).rollout(policy, idx, args, rng, gen, expert_mix)
    assert len(batched) == len(one) == sum(len(r.object_ids) for r in recs) > len(recs)
    for f in FIELDS:
        a, b = torch.stack([getattr(e, f) for e in one]), torch.stack([getattr(e, f) for e in batched])
        assert torch.equal(a, b), f
    for f in ("logp", "values"):
        torch.testing.assert_close(
            torch.stack([getattr(e, f) for e in batched]), torch.stack([getattr(e, f) for e in one]), rtol=0, atol=1e-5
        )
    channel_off = [bool(torch.all(e.sources[..., 6] == 0)) for e in batched]
    assert any(channel_off) and not all(channel_off)  # both the ablation and the channel were in the batch
    assert len({tuple(e.rewards.tolist()) for e in batched}) > 1


@pytest.mark.slow
def test_stacked_scenes_do_not_see_each_other(data):
    """The same scene stacked twice: its objects coincide with their copies, which must not count as intersections
    (scene membership), so every copy's distance channel is that of the scene alone."""
    reg, recs = data
    from spore_core.training.augmentation import scene_setup

    args = _args(plausibility_dropout=0.0)
    st, _ = scene_setup(recs[0], reg, args, np.random.default_rng(0))
    stack = stack_scenes([st, st])
    T_rel = torch.eye(4, dtype=torch.float64).repeat(len(stack.T0), 1, 1)
    alone = st.surface_distance(T_rel[: len(st.T0)])
    both = stack.surface_distance(T_rel)
    assert torch.equal(both, torch.cat([alone, alone]))
    # without the membership every point would lie on its twin's surface: distances near 0
    from dataclasses import replace

    merged = replace(stack, scene_index=None, channel_on=None, plane=st.plane).surface_distance(T_rel)
    assert float(merged.abs().median()) < 0.5 * float(both.abs().median())
    with pytest.raises(ValueError, match="non-decreasing"):
        scene_bounds(torch.tensor([0, 1, 0]))
    with pytest.raises(ValueError, match="one-scene"):
        stack_scenes([stack])


@pytest.mark.parametrize("update_states,batch_objects", [(0, 4), (2, 4)])
@pytest.mark.slow
def test_batched_training_steps_lower_the_imitation_loss(data, update_states, batch_objects):
    """Episodes of the batched environment (the expert executed), replayed for a few updates: the cross-entropy to
    the expert on that fixed batch, all states of every episode, falls (2.40 -> 1.96 when written: assert at least
    10 %), also when each gradient step takes 2 random states per object (``update_states``)."""
    reg, recs = data
    args = _args(
        replay_passes=1,
        batch_objects=batch_objects,
        lr=1e-2,
        alpha=0.0,  # imitation only: it must fall
        update_states=update_states,
    )
    torch.manual_seed(1)
    policy = SporePolicy(policy_config(args))
    gen = torch.Generator().manual_seed(1)
    buffer = BatchedEnv(recs, reg).rollout(policy, list(range(len(recs))), args, np.random.default_rng(1), gen, 1.0)

    def il_loss() -> float:
        with torch.no_grad():
            from spore_core.agent.policy import action_logits

            src = torch.cat([e.sources for e in buffer])
            tgt = torch.stack([e.target for e in buffer]).repeat_interleave(args.iterations, 0)
            lt, lr, _ = policy.heads(policy.embed(src), policy.embed(tgt))
            logsm = torch.log_softmax(action_logits(lt, lr), -1)
            return float(-logsm.gather(-1, torch.cat([e.experts for e in buffer])[..., None]).mean())

    optim = torch.optim.Adam(policy.parameters(), lr=args.lr, amsgrad=True)
    before = il_loss()
    embedded = []  # clouds per embedding call of the updates: each step's targets, then its states
    embed = policy.embed
    policy.embed = lambda cloud: embedded.append(len(cloud)) or embed(cloud)
    for _ in range(10):
        update(policy, optim, buffer, args, gen)
    policy.embed = embed
    after = il_loss()
    assert after < 0.9 * before, (before, after)
    per_object = update_states or args.iterations
    assert embedded[1::2] == [per_object * n for n in embedded[0::2]], embedded[:8]


def test_update_states_beyond_the_episode_are_refused():
    from spore_core.training.train import train

    with pytest.raises(ValueError, match="update_states must be in"):
        train(_args(update_states=5, out="unused"), progress=False)  # 5 of 4 iterations: before any data is made
