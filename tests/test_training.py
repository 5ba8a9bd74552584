"""Training pieces (data cache, GAE, rewards, resume) and a short end-to-end run."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import torch
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from spore_core.geometry import euler_xyz_to_matrix, make_pose
from spore_core.objects.registry import make_object_model
from spore_core.training.config import TrainArgs
from spore_core.training.ppo import gae, ppo_objective
from spore_core.training.records import SceneRecord, load_records, save_records
from spore_core.training.rewards import chamfer, stable_mask
from spore_core.training.train import train


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), gamma=st.floats(0.5, 1.0), lam=st.floats(0.0, 1.0))
def test_gae_matches_its_definition(seed, gamma, lam):
    """A_t = sum_l (gamma lambda)^l delta_{t+l}, delta_t = r_t + gamma V_{t+1} - V_t, V_T = 0 (episodes end)."""
    rng = np.random.default_rng(seed)
    B, T = 3, 7
    r, v = rng.normal(size=(B, T)), rng.normal(size=(B, T))
    adv, ret = gae(torch.as_tensor(r), torch.as_tensor(v), gamma, lam)
    v_next = np.concatenate([v[:, 1:], np.zeros((B, 1))], axis=1)
    delta = r + gamma * v_next - v
    expected = np.array(
        [[sum((gamma * lam) ** k * delta[b, t + k] for k in range(T - t)) for t in range(T)] for b in range(B)]
    )
    np.testing.assert_allclose(adv.numpy(), expected, atol=1e-9)
    np.testing.assert_allclose(ret.numpy(), expected + v, atol=1e-9)


def test_records_roundtrip_without_pickle(tmp_path):
    rng = np.random.default_rng(0)
    recs = [
        SceneRecord(
            np.array([3, 7]),
            rng.normal(size=(2, 4, 4)),
            rng.normal(size=4),
            [rng.normal(size=(50, 3)).astype(np.float32), rng.normal(size=(20, 3)).astype(np.float32)],
            [rng.normal(size=(50, 3)).astype(np.float32), rng.normal(size=(20, 3)).astype(np.float32)],
        ),
        SceneRecord(
            np.array([1]),
            rng.normal(size=(1, 4, 4)),
            rng.normal(size=4),
            [rng.normal(size=(5, 3)).astype(np.float32)],
            [rng.normal(size=(5, 3)).astype(np.float32)],
        ),
    ]
    path = tmp_path / "c.npz"
    save_records(path, recs)
    back = load_records(path)  # uses allow_pickle=False
    assert len(back) == 2
    for a, b in zip(recs, back):
        np.testing.assert_array_equal(a.object_ids, b.object_ids)
        np.testing.assert_allclose(a.gt_poses, b.gt_poses)
        for pa, pb in zip(a.points, b.points):
            np.testing.assert_array_equal(pa, pb)


def _cube_on_table(lift_m: float):
    cube = trimesh.creation.box((0.08, 0.08, 0.08))
    m = make_object_model(1, "cube", cube, "none", n_points=1024)
    T_cam_world = make_pose(euler_xyz_to_matrix(np.array([np.pi + 0.4, 0.0, 0.2])), [0.0, 0.1, 0.9])
    T = T_cam_world @ make_pose(np.eye(3), [0.0, 0.0, 0.04 + lift_m])
    n = T_cam_world[:3, 2]
    plane = np.concatenate([n, [-n @ T_cam_world[:3, 3]]])
    pts = m.points @ T[:3, :3].T + T[:3, 3]
    sd = (pts @ plane[:3] + plane[3])[None]
    return sd, pts[None], (T[:3, :3] @ m.centroid + T[:3, 3])[None], plane


@pytest.mark.parametrize("lift_m,expected", [(0.0, True), (0.005, True), (0.03, False), (-0.03, False)])
def test_stable_mask_on_a_cube(lift_m, expected):
    """Resting flat (within eps): stable; floating or sunk into the table: not."""
    sd, pts, c, plane = _cube_on_table(lift_m)
    assert bool(stable_mask(sd, pts, c, plane)[0]) is expected


def test_stable_mask_needs_the_centroid_over_the_contacts():
    """Keep only the contact points of one half of the bottom face: the centroid is no longer above them."""
    sd, pts, c, plane = _cube_on_table(0.0)
    n = plane[:3]
    x = np.cross(n, [0.0, 1.0, 0.0])
    side = (pts[0] - c[0]) @ x > 0.005
    sd_half = np.where(side[None], sd, 0.05)  # the other half is lifted off (e.g. resting on nothing)
    assert bool(stable_mask(sd, pts, c, plane)[0])
    assert not bool(stable_mask(sd_half, pts, c, plane)[0])


def test_chamfer_is_zero_only_for_the_same_cloud():
    a = torch.randn(2, 100, 3, dtype=torch.float64)
    assert torch.allclose(chamfer(a, a), torch.zeros(2, dtype=torch.float64), atol=1e-6)
    assert torch.all(chamfer(a, a + 0.05) > 1e-3)
    shuffled = a[:, torch.randperm(100)]
    assert torch.allclose(chamfer(a, shuffled), torch.zeros(2, dtype=torch.float64), atol=1e-6)  # order is irrelevant


@pytest.mark.slow
def test_short_training_improves_validation_and_resumes(tmp_path):
    """A couple of minutes of training beats the untrained policy's validation ADD AUC; a second call with more
    epochs resumes from the checkpoint instead of starting over."""
    args = TrainArgs(
        out=str(tmp_path / "run"),
        cache_dir=str(tmp_path / "cache"),
        dataset="ycbv",
        seed=3,
        train_frames=8,
        views_per_scene=2,
        val_frames=4,
        epochs=1,
        scenes_per_epoch=8,
        n_points=128,
        widths=(32, 64, 128),
        head_hidden=(128,),
        replay_objects=32,
        batch_objects=16,
        replay_passes=2,
        expert_mix=1.0,
        lr_halve_every=100,
        val_decoding="greedy",
    )
    # greedy decoding: an untrained policy then takes large random steps (the hedging "expected" decoding would
    # keep it near the init and hide what was learned)
    train(args, progress=False)
    args.epochs = 3
    state = train(args, progress=False)
    assert state["epoch"] == 3
    with open(tmp_path / "run" / "log.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["epoch"]) for r in rows] == [0, 1, 2, 3]  # resumed: epoch 1 was not repeated
    untrained = float(rows[0]["val_add_auc"])
    best = max(float(r["val_add_auc"]) for r in rows[1:])
    assert best > untrained + 5.0, rows
    assert (tmp_path / "run" / "best.safetensors").exists()


def _tiny_args(tmp_path, **kw) -> TrainArgs:
    base = dict(
        out=str(tmp_path / "run"),
        cache_dir=str(tmp_path / "cache"),
        dataset="ycbv",
        seed=3,
        train_frames=2,
        views_per_scene=2,
        val_frames=1,
        epochs=1,
        scenes_per_epoch=2,
        replay_objects=4,
        n_points=64,
        widths=(16, 32),
        head_hidden=(32,),
    )
    return TrainArgs(**{**base, **kw})


def test_rollout_with_a_decoding_executes_that_decoding(tmp_path):
    """rollout_decoding="expected" with no exploration executes exactly what the refiner would."""
    from spore_core.agent.actions import decode_actions
    from spore_core.agent.policy import SporePolicy, action_logits
    from spore_core.training.config import policy_config
    from spore_core.training.records import make_records, scene_registry
    from spore_core.training.rollouts import rollout_scene

    args = _tiny_args(tmp_path, rollout_decoding="expected", explore=0.0, expert_mix=0.0)
    reg = scene_registry(args.dataset, args.seed)
    rec = make_records(reg, 1, args.seed, args.cache_dir, "t", views_per_scene=2)[0]
    torch.manual_seed(0)
    policy = SporePolicy(policy_config(args))
    eps = rollout_scene(policy, rec, reg, args, np.random.default_rng(0), torch.Generator().manual_seed(0))
    with torch.no_grad():
        for e in eps:
            lt, lr, _ = policy.heads(policy.embed(e.sources), policy.embed(e.target[None]).repeat(len(e.sources), 1))
            assert torch.equal(e.actions, decode_actions(action_logits(lt, lr), "expected"))


@pytest.mark.slow
def test_init_weights_start_a_run_and_must_match_the_network(tmp_path):
    from spore_core.agent.policy import SporePolicy, save_weights
    from spore_core.training.config import policy_config

    args = _tiny_args(tmp_path, lr=0.0)  # lr 0: the checkpoint after one epoch holds the starting weights
    torch.manual_seed(1)
    start = SporePolicy(policy_config(args))
    save_weights(start, tmp_path / "start.safetensors")
    train(TrainArgs(**{**args.__dict__, "init_weights": str(tmp_path / "start.safetensors")}), progress=False)
    from spore_core.training.checkpoint import load_checkpoint

    probe = SporePolicy(policy_config(args))
    load_checkpoint(tmp_path / "run", probe, torch.optim.Adam(probe.parameters()))
    for (k, a), b in zip(start.state_dict().items(), probe.state_dict().values()):
        assert torch.equal(a, b), k
    fresh = _tiny_args(tmp_path, lr=0.0)
    fresh.out = str(tmp_path / "fresh")
    train(fresh, progress=False)
    load_checkpoint(tmp_path / "fresh", probe, torch.optim.Adam(probe.parameters()))
    assert not torch.equal(next(iter(start.state_dict().values())), next(iter(probe.state_dict().values())))
    other = _tiny_args(tmp_path, widths=(16, 48))
    other.out = str(tmp_path / "run2")
    with pytest.raises(ValueError, match="init-weights"):
        train(TrainArgs(**{**other.__dict__, "init_weights": str(tmp_path / "start.safetensors")}), progress=False)
    with pytest.raises(ValueError, match="rollout_decoding"):
        train(_tiny_args(tmp_path, rollout_decoding="argmax"), progress=False)


@settings(max_examples=50, deadline=None)
@given(log_ratio=st.floats(-30.0, 30.0), adv=st.floats(-5.0, 5.0), c=st.floats(1.5, 10.0))
def test_dual_clip_bounds_the_loss_of_negative_advantages(log_ratio, adv, c):
    """Plain clipped PPO is unbounded for a negative advantage and a large ratio (how the larger network's run
    diverged); dual clip caps that loss at c x |advantage| and changes nothing for positive advantages."""
    ratio, a = torch.tensor([np.exp(log_ratio)]), torch.tensor([adv])
    plain, dual = float(ppo_objective(ratio, a, 0.2)), float(ppo_objective(ratio, a, 0.2, c))
    if adv >= 0:
        assert dual == plain
    else:
        assert dual <= c * abs(adv) * (1 + 1e-6) + 1e-9 and dual <= plain * (1 + 1e-6) + 1e-9
        if ratio.item() > c:  # plain PPO pays ratio x |adv|, dual clip pays exactly c x |adv|
            assert np.isclose(plain, ratio.item() * abs(adv), rtol=1e-5)
            assert np.isclose(dual, c * abs(adv), rtol=1e-5)
