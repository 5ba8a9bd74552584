"""The policy network, its weight files, and the observation it reads."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest
import torch
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from spore_core.agent.actions import N_CLASSES
from spore_core.agent.observation import (
    TargetClouds,
    build_scene_tensors,
    robust_inliers,
    source_observation,
    target_observation,
)
from spore_core.agent.policy import PolicyConfig, SporePolicy, greedy_actions, load_policy, save_weights
from spore_core.agent.scene_distance import FAR_M, scene_surface_distance
from spore_core.geometry import euler_xyz_to_matrix, make_pose
from spore_core.objects.registry import make_object_model


@pytest.fixture(scope="module")
def policy():
    torch.manual_seed(0)
    return SporePolicy(PolicyConfig(widths=(16, 32, 64), head_hidden=(32,), value_hidden=16)).eval()


@pytest.mark.parametrize("n_points", [256, 512, 1024])
def test_output_shapes_for_every_cloud_size(policy, n_points):
    src, tgt = torch.randn(5, n_points, 7), torch.randn(5, n_points, 7)
    lt, lr, v = policy(src, tgt)
    assert lt.shape == (5, 3, N_CLASSES) and lr.shape == (5, 3, N_CLASSES) and v.shape == (5,)
    a = greedy_actions(lt, lr)
    assert a.shape == (5, 6) and int(a.min()) >= 0 and int(a.max()) < N_CLASSES


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_embedding_is_permutation_invariant(policy, seed):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(2, 300, 7, generator=g)
    perm = torch.randperm(300, generator=g)
    with torch.no_grad():
        torch.testing.assert_close(policy.embed(x), policy.embed(x[:, perm]))


def test_batched_forward_equals_per_object(policy):
    """One batched pass over all objects gives each object what it would get alone."""
    src, tgt = torch.randn(4, 128, 7), torch.randn(4, 128, 7)
    with torch.no_grad():
        lt, _lr, v = policy(src, tgt)
        for i in range(4):
            lti, _lri, vi = policy(src[i : i + 1], tgt[i : i + 1])
            torch.testing.assert_close(lt[i : i + 1], lti, rtol=1e-5, atol=1e-5)
            torch.testing.assert_close(v[i : i + 1], vi, rtol=1e-5, atol=1e-5)


def test_weights_roundtrip_without_pickle(policy, tmp_path):
    path = tmp_path / "w.safetensors"
    save_weights(policy, path, {"note": "test"})
    raw = path.read_bytes()
    header_len = struct.unpack("<Q", raw[:8])[0]
    header = json.loads(raw[8 : 8 + header_len])  # a safetensors file: JSON header + raw tensors, no pickle
    assert "embedding.0.weight" in header
    assert b"\x80\x04" not in raw[:2]  # not a pickle protocol-4 stream either
    loaded = load_policy(path)
    assert loaded.config == policy.config
    x = torch.randn(2, 64, 7)
    with torch.no_grad():
        for a, b in zip(policy(x, x), loaded(x, x)):
            torch.testing.assert_close(a, b)


def test_load_policy_needs_the_sidecar(policy, tmp_path):
    path = tmp_path / "w.safetensors"
    save_weights(policy, path)
    (tmp_path / "w.safetensors.json").unlink()
    with pytest.raises(FileNotFoundError, match="config"):
        load_policy(path)


def test_class_onehot_is_optional_and_checked():
    p = SporePolicy(PolicyConfig(widths=(8, 16), head_hidden=(16,), n_classes=21))
    x = torch.randn(2, 32, 7)
    with pytest.raises(ValueError, match="one-hot"):
        p(x, x)
    lt, _, _ = p(x, x, torch.nn.functional.one_hot(torch.tensor([0, 3]), 21))
    assert lt.shape == (2, 3, N_CLASSES)


def test_bad_cloud_shape_raises(policy):
    with pytest.raises(ValueError, match="cloud"):
        policy.embed(torch.randn(2, 64, 6))


# ----------------------------------------------------------------------------------------------- observation
@pytest.fixture(scope="module")
def box_model():
    mesh = trimesh.creation.box((0.1, 0.06, 0.04))
    mesh.apply_translation([0.01, 0.0, 0.02])  # centroid away from the origin
    return make_object_model(5, "box", mesh, "box", n_points=1024)


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_target_matches_source_at_the_true_pose(box_model, seed):
    """Observed points of the model under T0 = T_gt, in the reference frame, coincide with the source at
    identity: both clouds are normalised the same way (centroid, radius, canonical axes)."""
    rng = np.random.default_rng(seed)
    m = box_model
    T0 = make_pose(euler_xyz_to_matrix(rng.uniform(-3, 3, 3)), rng.normal(0, 0.2, 3) + [0, 0, 0.8])
    pts = torch.as_tensor(m.points[None, :256], dtype=torch.float32)
    nrm = torch.as_tensor(m.normals[None, :256], dtype=torch.float32)
    p_cam = pts @ torch.as_tensor(T0[:3, :3].T, dtype=torch.float32) + torch.as_tensor(T0[:3, 3], dtype=torch.float32)
    n_cam = nrm @ torch.as_tensor(T0[:3, :3].T, dtype=torch.float32)
    c = torch.as_tensor(m.centroid[None], dtype=torch.float32)
    r = torch.tensor([m.radius], dtype=torch.float32)
    tgt = target_observation(p_cam, n_cam, torch.as_tensor(T0[None], dtype=torch.float32), c, r, None)
    src = source_observation(torch.eye(4)[None], pts, nrm, c, r, torch.zeros(1, 256))
    torch.testing.assert_close(tgt[..., :6], src[..., :6], atol=2e-5, rtol=0)
    assert float(tgt[..., :3].norm(dim=-1).max()) <= 1.0 + 1e-4  # normalised by the radius


def test_robust_inliers_drop_far_points():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.03, 0.03, (200, 3))  # an object of radius 0.05 m
    pts[:10] += 1.0  # a strip of a neighbour's pixels mislabelled as ours
    keep = robust_inliers(pts, radius=0.05)
    assert not keep[:10].any() and keep[10:].all()


def _two_boxes(gap_m: float):
    """Two 10 cm cubes on the plane z = 0 (camera looking down from 1 m), side by side with ``gap_m``."""
    cube = trimesh.creation.box((0.1, 0.1, 0.1))
    m = make_object_model(1, "cube", cube, "none", n_points=2048)
    down = euler_xyz_to_matrix(np.array([np.pi, 0.0, 0.0]))  # camera z towards the table
    T_cam_world = make_pose(down, [0.0, 0.0, 1.0])
    poses = np.stack([T_cam_world @ make_pose(np.eye(3), [x, 0.0, 0.05]) for x in (0.0, 0.1 + gap_m)])
    n = T_cam_world[:3, 2]
    plane = np.concatenate([n, [-n @ T_cam_world[:3, 3]]])
    return m, poses, plane


@pytest.mark.parametrize("gap_m", [-0.02, 0.0, 0.03])
def test_scene_distance_signs(gap_m):
    """Bottom points touch the plane; with overlapping cubes the far cube's points inside the other are negative,
    with a gap every distance is non-negative and the facing side sees the gap."""
    m, poses, plane = _two_boxes(gap_m)
    f = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32)  # noqa: E731
    q = f([m.points @ T[:3, :3].T + T[:3, 3] for T in poses])
    qn = f([m.normals @ T[:3, :3].T for T in poses])
    c = f([T[:3, :3] @ m.centroid + T[:3, 3] for T in poses])
    sd = scene_surface_distance(q, q, qn, f(plane), c, f([m.radius] * 2)).numpy()
    z_world = m.points[:, 2] + 0.05
    x_local = m.points[:, 0]
    bottom = (z_world < 0.002) & (x_local < 0.04)  # cube 0's bottom face away from any overlap
    assert np.all(np.abs(sd[0][bottom]) < 0.003)  # lies on the table
    assert sd.max() <= FAR_M + 1e-6
    if gap_m < 0:  # cube 1's points with x < -0.05 - gap lie inside cube 0
        # (away from the faces cube 1 shares with cube 0: top and bottom are coplanar)
        inside = (
            (x_local < -0.05 - gap_m - 0.005) & (np.abs(m.points[:, 1]) < 0.045) & (z_world > 0.005) & (z_world < 0.095)
        )
        assert inside.sum() > 20
        assert np.mean(sd[1][inside] < 0) > 0.9
    else:
        assert sd.min() > -0.003
        facing = (x_local < -0.049) & (z_world > gap_m + 0.01)  # cube 1's face towards cube 0, higher than the gap
        np.testing.assert_allclose(sd[1][facing], gap_m, atol=0.006)


def test_scene_distance_agrees_with_the_plausibility_module():
    """The fast kernel (pruned pairs, band vote) matches spore_core.scene.surface_distance on penetrating cubes."""
    from spore_core.scene.surface_distance import surface_distance

    m, poses, plane = _two_boxes(-0.02)
    ref = surface_distance(np.stack([m.points @ T[:3, :3].T + T[:3, 3] for T in poses]), None, [m, m], poses, plane)
    f = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32)  # noqa: E731
    q = f([m.points @ T[:3, :3].T + T[:3, 3] for T in poses])
    qn = f([m.normals @ T[:3, :3].T for T in poses])
    c = f([T[:3, :3] @ m.centroid + T[:3, 3] for T in poses])
    ours = scene_surface_distance(q, q, qn, f(plane), c, f([m.radius] * 2)).numpy()
    ref = np.minimum(ref, FAR_M)
    assert np.mean(np.sign(np.round(ours, 3)) == np.sign(np.round(ref, 3))) > 0.9
    assert np.median(np.abs(ours - ref)) < 0.003


def test_scene_tensors_validate_shapes(box_model):
    rng = np.random.default_rng(0)
    t = TargetClouds(np.zeros((1, 64, 3), np.float32), np.zeros((1, 64, 3), np.float32), np.array([64]))
    with pytest.raises(ValueError, match="expected T0"):
        build_scene_tensors(t, [box_model], np.eye(4)[None], None, 128, rng)
    st_ = build_scene_tensors(t, [box_model], np.eye(4)[None], None, 64, rng)
    assert st_.target.shape == (1, 64, 7) and st_.source(torch.eye(4, dtype=torch.float64)[None]).shape == (1, 64, 7)
