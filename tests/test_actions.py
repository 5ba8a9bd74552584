"""Discrete actions, the disentangled step and the symmetry-aware expert."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from spore_core.agent.actions import (
    N_CLASSES,
    STAY,
    STEP_VALUES,
    STEPS,
    actions_to_deltas,
    apply_actions,
    deltas_to_classes,
    expert_actions,
)
from spore_core.geometry import axis_angle_to_matrix, euler_xyz_to_matrix, make_pose, rotation_angle
from spore_core.objects.registry import make_object_model
from spore_core.objects.symmetry import closest_symmetric_pose


@pytest.fixture(scope="module")
def models():
    box = trimesh.creation.box((0.12, 0.07, 0.03))
    can = trimesh.creation.cylinder(radius=0.035, height=0.1, sections=48)
    # an L-shape: no symmetry, centroid away from the origin
    ell = trimesh.util.concatenate(
        [
            trimesh.creation.box((0.1, 0.02, 0.02)),
            trimesh.creation.box((0.02, 0.06, 0.02), transform=make_pose(np.eye(3), [0.04, 0.03, 0.0])),
        ]
    )
    ell.apply_translation([0.02, 0.01, 0.005])
    return [
        make_object_model(1, "box", box, "box", n_points=512),
        make_object_model(2, "can", can, "cylinder", n_points=512),
        make_object_model(3, "ell", ell, "none", n_points=512),
    ]


def _perturb(T_gt, model, rng, max_deg, max_radii):
    axis = rng.normal(size=3)
    dR = axis_angle_to_matrix(axis, np.deg2rad(rng.uniform(0, max_deg)))
    c = T_gt[:3, :3] @ model.centroid + T_gt[:3, 3]
    d = rng.normal(size=3)
    dt = d / np.linalg.norm(d) * rng.uniform(0, max_radii) * model.radius
    R = dR @ T_gt[:3, :3]
    return make_pose(R, c + dt - R @ model.centroid)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), which=st.integers(0, 2))
def test_expert_converges_to_symmetric_ground_truth(models, seed, which):
    """10 expert steps from up to 60 deg / 0.5 radii bring any object within 5 mm / 2 deg of its closest
    symmetric ground truth."""
    rng = np.random.default_rng(seed)
    m = models[which]
    T_gt = make_pose(euler_xyz_to_matrix(rng.uniform(-np.pi, np.pi, 3)), [0.0, 0.0, 0.8] + rng.normal(0, 0.1, 3))
    T0 = _perturb(T_gt, m, rng, 60.0, 0.5)
    T_rel = torch.eye(4, dtype=torch.float64)[None]
    for _ in range(10):
        a = expert_actions(T_rel.numpy(), T0[None], T_gt[None], [m.symmetries], m.centroid[None], np.array([m.radius]))
        T_rel = apply_actions(T_rel, torch.as_tensor(a), torch.as_tensor(m.centroid[None]), torch.tensor([m.radius]))
    T = T0 @ T_rel[0].numpy()
    S = closest_symmetric_pose(T, T_gt, m.symmetries)
    assert np.linalg.norm(T[:3, 3] - S[:3, 3]) < 0.005
    assert np.rad2deg(rotation_angle(T[:3, :3].T @ S[:3, :3])) < 2.0


def test_expert_uses_symmetry(models):
    """A can rotated 170 deg about its axis is already at a symmetric ground truth: the expert stays."""
    can = models[1]
    T_gt = make_pose(np.eye(3), [0.0, 0.0, 0.7])
    c = can.centroid
    R = axis_angle_to_matrix(np.array([0.0, 0.0, 1.0]), np.deg2rad(170.0))
    T0 = make_pose(R, T_gt[:3, 3] + c - R @ c)  # rotated about the centroid, which lies on the axis
    a = expert_actions(np.eye(4)[None], T0[None], T_gt[None], [can.symmetries], c[None], np.array([can.radius]))
    # the 5-degree sampling of the continuous symmetry leaves at most 2.5 deg: small steps only
    assert np.all(np.abs(a[0, 3:] - STAY) <= 2)
    assert np.all(a[0, :3] == STAY)
    # without symmetries the expert turns hard
    a_none = expert_actions(np.eye(4)[None], T0[None], T_gt[None], [np.eye(4)[None]], c[None], np.array([can.radius]))
    assert np.max(np.abs(a_none[0, 3:] - STAY)) == len(STEPS)


@given(st.floats(-2.0, 2.0, allow_nan=False))
def test_deltas_to_classes_picks_the_largest_step_not_exceeding(delta):
    cls = int(deltas_to_classes(np.array([delta]))[0])
    step = STEP_VALUES[cls]
    assert abs(step) <= abs(delta) + 1e-12
    if step != 0.0:
        assert np.sign(step) == np.sign(delta)
    larger = [s for s in STEPS if s > abs(step)]
    if larger:
        assert larger[0] > abs(delta)  # the next larger step would overshoot


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), axis=st.integers(0, 5), cls=st.integers(0, N_CLASSES - 1))
def test_known_action_moves_pose_exactly(models, seed, axis, cls):
    rng = np.random.default_rng(seed)
    m = models[2]
    T_rel = make_pose(euler_xyz_to_matrix(rng.uniform(-1, 1, 3)), rng.normal(0, 0.05, 3))
    a = np.full((1, 6), STAY)
    a[0, axis] = cls
    out = apply_actions(
        torch.as_tensor(T_rel[None]),
        torch.as_tensor(a),
        torch.as_tensor(m.centroid[None]),
        torch.tensor([m.radius], dtype=torch.float64),
    )[0].numpy()
    c_before = T_rel[:3, :3] @ m.centroid + T_rel[:3, 3]
    c_after = out[:3, :3] @ m.centroid + out[:3, 3]
    step = STEP_VALUES[cls]
    if axis < 3:  # translation: the centroid moves by step * radius along the axis, the rotation is unchanged
        expected = c_before.copy()
        expected[axis] += step * m.radius
        np.testing.assert_allclose(c_after, expected, atol=1e-12)
        np.testing.assert_allclose(out[:3, :3], T_rel[:3, :3], atol=1e-12)
    else:  # rotation about the reference axis through the centroid: the centroid stays put
        e = np.zeros(3)
        e[axis - 3] = step
        np.testing.assert_allclose(out[:3, :3], euler_xyz_to_matrix(e) @ T_rel[:3, :3], atol=1e-12)
        np.testing.assert_allclose(c_after, c_before, atol=1e-12)
    np.testing.assert_allclose(out[3], [0, 0, 0, 1])


@given(st.lists(st.floats(-3.2, 3.2, allow_nan=False), min_size=3, max_size=3))
def test_torch_euler_matches_numpy(angles):
    a = np.array(angles)
    np.testing.assert_allclose(
        euler_xyz_to_matrix(torch.as_tensor(a[None]))[0].numpy(), euler_xyz_to_matrix(a), atol=1e-12
    )


def test_stay_is_identity_and_deltas_are_symmetric():
    stay = torch.full((2, 6), STAY)
    dt, dr = actions_to_deltas(stay)
    assert torch.all(dt == 0) and torch.all(dr == 0)
    np.testing.assert_allclose(STEP_VALUES, -STEP_VALUES[::-1])


@pytest.mark.parametrize("bad", [np.zeros((2, 5), np.int64), np.full((1, 6), N_CLASSES), np.full((1, 6), -1)])
def test_bad_actions_raise(bad):
    with pytest.raises(ValueError):
        actions_to_deltas(torch.as_tensor(bad))


def test_apply_actions_rejects_mismatched_batches():
    with pytest.raises(ValueError, match="batch mismatch"):
        apply_actions(
            torch.eye(4, dtype=torch.float64)[None].repeat(2, 1, 1),
            torch.full((3, 6), STAY),
            torch.zeros(2, 3),
            torch.ones(2),
        )
    with pytest.raises(ValueError, match="T_rel"):
        apply_actions(torch.eye(4)[None, :3], torch.full((1, 6), STAY), torch.zeros(1, 3), torch.ones(1))


def test_expert_rejects_mismatched_batches(models):
    m = models[0]
    with pytest.raises(ValueError, match="same batch size"):
        expert_actions(
            np.eye(4)[None],
            np.eye(4)[None].repeat(2, 0),
            np.eye(4)[None],
            [m.symmetries],
            m.centroid[None],
            np.array([m.radius]),
        )


def test_decodings():
    from spore_core.agent.actions import decode_actions

    logits = torch.full((1, 6, N_CLASSES), -10.0)
    logits[0, 0, N_CLASSES - 1] = 5.0  # sure: +0.27
    logits[0, 1, 0] = 1.0  # torn between -0.27 and +0.27
    logits[0, 1, N_CLASSES - 1] = 1.0
    logits[0, 2:, STAY + 2] = 3.0  # fairly sure: +0.01
    g = decode_actions(logits, "greedy")[0]
    e = decode_actions(logits, "expected")[0]
    c = decode_actions(logits, "confident", 0.6)[0]
    assert g[0] == e[0] == c[0] == N_CLASSES - 1
    assert g[1] in (0, N_CLASSES - 1)  # greedy commits to a large step either way
    assert e[1] == STAY and c[1] == STAY  # the hedging decodings stay
    assert torch.all(e[2:] == STAY + 2)
    with pytest.raises(ValueError, match="decoding"):
        decode_actions(logits, "sample")
    with pytest.raises(ValueError, match="logits"):
        decode_actions(logits[:, :3], "greedy")
