"""The one policy rollout (spore_core.agent.rollout) that the refiner, training and validation share."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from spore_core.agent.actions import STAY, apply_actions, decode_actions
from spore_core.agent.observation import TargetClouds, build_scene_tensors
from spore_core.agent.policy import PolicyConfig, SporePolicy, action_logits
from spore_core.agent.rollout import RolloutStep, identity_T_rel, rollout
from spore_core.geometry import make_pose
from spore_core.objects.registry import make_object_model

N = 64


@pytest.fixture(scope="module")
def policy() -> SporePolicy:
    torch.manual_seed(0)
    return SporePolicy(PolicyConfig(widths=(16, 32), head_hidden=(32,), value_hidden=16, n_points=N)).eval()


def _scene(use_channel: bool):
    """Two boxes side by side on the plane z = 0.4 m in front of the camera, observed with noise."""
    m = make_object_model(1, "box", trimesh.creation.box((0.08, 0.06, 0.04)), "box", n_points=512)
    rng = np.random.default_rng(0)
    T_cam_obj = np.stack([make_pose(np.eye(3), [x, 0.0, 0.38]) for x in (-0.05, 0.05)])
    p_cam = np.stack([m.points[:N] @ T[:3, :3].T + T[:3, 3] for T in T_cam_obj]) + rng.normal(0, 0.002, (2, N, 3))
    targets = TargetClouds(
        p_cam.astype(np.float32), np.tile(m.normals[:N], (2, 1, 1)).astype(np.float32), np.array([N, N])
    )
    plane = np.array([0.0, 0.0, -1.0, 0.4])
    T0 = T_cam_obj @ make_pose(np.eye(3), [0.01, -0.005, 0.0])
    return build_scene_tensors(targets, [m, m], T0, plane, N, rng, use_plausibility_channel=use_channel)


def _reference(policy: SporePolicy, st, iterations: int) -> list[torch.Tensor]:
    """The loop written out: what the rollout must compute."""
    T_rel = identity_T_rel(st)
    tgt_feat = policy.embed(st.target_input())
    poses = [st.poses(T_rel)]
    for _ in range(iterations):
        lt, lr, _ = policy.heads(policy.embed(st.source(T_rel)), tgt_feat)
        T_rel = apply_actions(T_rel, decode_actions(action_logits(lt, lr)), st.centroid.double(), st.radius.double())
        poses.append(st.poses(T_rel))
    return poses


@pytest.mark.parametrize("use_channel", [True, False])
def test_rollout_is_the_written_out_loop_and_records_every_step(policy, use_channel):
    st = _scene(use_channel)
    steps: list[RolloutStep] = []
    laps: list[str] = []
    with torch.inference_mode():
        poses = rollout(
            policy, st, 3, lambda logits, T_rel: decode_actions(logits), on_step=steps.append, lap=laps.append
        )
        ref = _reference(policy, st, 3)
    assert len(poses) == 4 and all(torch.equal(a, b) for a, b in zip(poses, ref))
    assert torch.equal(poses[0], st.T0)
    assert [s.index for s in steps] == [0, 1, 2]
    for s, p in zip(steps, poses[1:]):
        assert torch.equal(s.pose, p) and torch.equal(s.pose, st.poses(s.T_rel))
        assert s.source.shape == (2, N, 7) and s.logits.shape == (2, 6, 11) and s.value.shape == (2,)
    # the distance is computed only where the next observation reads it
    assert [s.surface_distance is not None for s in steps] == [use_channel, use_channel, False]
    assert laps == ["policy"] + ["surface_distance", "policy"] * 3


def test_distance_every_step_and_inactive_objects(policy):
    st = _scene(use_channel=False)
    steps: list[RolloutStep] = []
    with torch.inference_mode():
        poses = rollout(
            policy,
            st,
            2,
            lambda logits, T_rel: decode_actions(logits),
            active=torch.tensor([False, True]),
            on_step=steps.append,
            distance_every_step=True,
        )
    for s in steps:
        torch.testing.assert_close(s.surface_distance, st.surface_distance(s.T_rel), rtol=0, atol=0)
        assert torch.all(s.actions[0] == STAY)
        assert torch.all(s.source[..., 6] == 0)  # the channel stays off in the observation
    assert torch.equal(poses[-1][0], st.T0[0])


def test_zero_iterations_give_the_initial_poses_only(policy):
    st = _scene(use_channel=True)
    calls: list[str] = []
    with torch.inference_mode():
        poses = rollout(policy, st, 0, lambda logits, T_rel: calls.append("choose"), lap=calls.append)
    assert len(poses) == 1 and torch.equal(poses[0], st.T0) and calls == ["policy"]
