"""Initial pose error profiles: PoseCNN-like statistics, the uniform training range, centroid rotation."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from spore_core.geometry import euler_xyz_to_matrix, make_pose, rotation_angle, transform_points
from spore_core.synthesis.init_error import perturb_about_centroid, sample_init_poses
from spore_core.objects.registry import make_object_model

# Off-centre meshes, so that rotating about the origin and about the centroid differ.
BOX = make_object_model(1, "box", trimesh.creation.box((0.16, 0.06, 0.21)).apply_translation([0.02, 0, 0.1]), "box",
                        n_points=256)
CAN = make_object_model(2, "can", trimesh.creation.cylinder(0.03, 0.1).apply_translation([0, 0, 0.05]), "cylinder",
                        n_points=256)


def _errors(gt: np.ndarray, init: np.ndarray, models: list) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rotation error deg, centroid displacement m, displacement / radius) per object."""
    rot = np.rad2deg(rotation_angle(init[:, :3, :3] @ np.swapaxes(gt[:, :3, :3], -1, -2)))
    c = np.stack([m.centroid for m in models])
    c_gt = np.einsum("nij,nj->ni", gt[:, :3, :3], c) + gt[:, :3, 3]
    c_in = np.einsum("nij,nj->ni", init[:, :3, :3], c) + init[:, :3, 3]
    d = np.linalg.norm(c_in - c_gt, axis=-1)
    return rot, d, d / np.array([m.radius for m in models])


def _scene(n: int, rng: np.random.Generator) -> tuple[np.ndarray, list]:
    models = [BOX if i % 2 else CAN for i in range(n)]
    gt = make_pose(euler_xyz_to_matrix(rng.uniform(-np.pi, np.pi, (n, 3))),
                   np.c_[rng.uniform(-0.2, 0.2, (n, 2)), rng.uniform(0.5, 1.3, n)])
    return gt, models


def test_posecnn_profile_statistics() -> None:
    rng = np.random.default_rng(0)
    gt, models = _scene(4000, rng)
    init = sample_init_poses(gt, models, np.random.default_rng(1), profile="posecnn")
    rot, d, d_rel = _errors(gt, init, models)
    flipped = rot > 75.0 + 1e-6
    assert 0.02 < flipped.mean() < 0.09  # occasional flips (5 % nominal), nothing else beyond the cap
    rot, d, d_rel = rot[~flipped], d[~flipped], d_rel[~flipped]
    assert 5.0 <= np.median(rot) <= 15.0
    assert 0.01 <= np.median(d) <= 0.03
    bulk = (rot <= 15.0) & (d <= 0.03)
    assert bulk.mean() > 0.6  # most errors are small
    assert (rot > 30.0).mean() > 0.03 and rot.max() > 60.0  # a heavy tail
    assert np.all(d_rel <= 0.75 + 1e-9)


def test_train_profile_is_uniform_up_to_caps() -> None:
    rng = np.random.default_rng(2)
    gt, models = _scene(4000, rng)
    init = sample_init_poses(gt, models, np.random.default_rng(3), profile="train")
    rot, _, d_rel = _errors(gt, init, models)
    assert rot.max() <= 75.0 + 1e-6 and d_rel.max() <= 0.75 + 1e-9
    assert abs(rot.mean() - 37.5) < 1.5 and abs(d_rel.mean() - 0.375) < 0.015
    # uniform: each quarter of the range holds about a quarter of the samples
    for q in range(4):
        assert abs(np.mean((rot >= 18.75 * q) & (rot < 18.75 * (q + 1))) - 0.25) < 0.03


def test_same_generator_state_same_poses_and_caps_respected() -> None:
    gt, models = _scene(50, np.random.default_rng(4))
    a = sample_init_poses(gt, models, np.random.default_rng(7))
    b = sample_init_poses(gt, models, np.random.default_rng(7))
    c = sample_init_poses(gt, models, np.random.default_rng(8))
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    small = sample_init_poses(gt, models, np.random.default_rng(7), profile="train", max_angle_deg=5.0,
                              max_trans_radii=0.1)
    rot, _, d_rel = _errors(gt, small, models)
    assert rot.max() <= 5.0 + 1e-6 and d_rel.max() <= 0.1 + 1e-9


@settings(max_examples=30, deadline=None)
@given(angles=st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3),
       dt=st.lists(st.floats(-0.1, 0.1), min_size=3, max_size=3))
def test_perturb_rotates_about_centroid(angles: list[float], dt: list[float]) -> None:
    T = make_pose(euler_xyz_to_matrix(np.array([0.3, -1.0, 2.0])), np.array([0.1, 0.0, 0.8]))
    dR = euler_xyz_to_matrix(np.array(angles))
    T2 = perturb_about_centroid(T, BOX.centroid, dR, np.array(dt))
    c1 = transform_points(T, BOX.centroid[None])[0]
    c2 = transform_points(T2, BOX.centroid[None])[0]
    np.testing.assert_allclose(c2 - c1, dt, atol=1e-12)
    np.testing.assert_allclose(T2[:3, :3], dR @ T[:3, :3], atol=1e-12)


def test_bad_input_raises() -> None:
    rng = np.random.default_rng(0)
    gt, models = _scene(2, rng)
    with pytest.raises(ValueError, match="profile"):
        sample_init_poses(gt, models, rng, profile="nope")
    with pytest.raises(ValueError, match="models"):
        sample_init_poses(gt, models[:1], rng)
    with pytest.raises(ValueError, match=r"\(M, 4, 4\)"):
        sample_init_poses(gt[0], models, rng)
    with pytest.raises(ValueError, match="non-negative"):
        sample_init_poses(gt, models, rng, max_angle_deg=-1.0)
