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
from spore_core.registry import make_object_model
from spore_core.training import (
    SceneRecord,
    TrainArgs,
    chamfer,
    gae,
    load_records,
    save_records,
    stable_mask,
    train,
)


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
    expected = np.array([[sum((gamma * lam) ** l * delta[b, t + l] for l in range(T - t)) for t in range(T)]
                         for b in range(B)])
    np.testing.assert_allclose(adv.numpy(), expected, atol=1e-9)
    np.testing.assert_allclose(ret.numpy(), expected + v, atol=1e-9)


def test_records_roundtrip_without_pickle(tmp_path):
    rng = np.random.default_rng(0)
    recs = [
        SceneRecord(np.array([3, 7]), rng.normal(size=(2, 4, 4)), rng.normal(size=4),
                    [rng.normal(size=(50, 3)).astype(np.float32), rng.normal(size=(20, 3)).astype(np.float32)],
                    [rng.normal(size=(50, 3)).astype(np.float32), rng.normal(size=(20, 3)).astype(np.float32)]),
        SceneRecord(np.array([1]), rng.normal(size=(1, 4, 4)), rng.normal(size=4),
                    [rng.normal(size=(5, 3)).astype(np.float32)], [rng.normal(size=(5, 3)).astype(np.float32)]),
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
    args = TrainArgs(out=str(tmp_path / "run"), cache_dir=str(tmp_path / "cache"), dataset="ycbv", seed=3,
                     train_frames=8, views_per_scene=2, val_frames=4, epochs=1, scenes_per_epoch=8, n_points=128,
                     widths=(32, 64, 128), head_hidden=(128,), replay_objects=32, batch_objects=16, replay_passes=2,
                     expert_mix=1.0, lr_halve_every=100, val_decoding="greedy")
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
