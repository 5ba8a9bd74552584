"""Initial pose error profiles: PoseCNN-like statistics, the uniform training range, centroid rotation."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from spore_core.geometry import euler_xyz_to_matrix, make_pose, rotation_angle, transform_points
from spore_core.objects.registry import make_object_model
from spore_core.synthesis.init_error import perturb_about_centroid, sample_init_poses

# Off-centre meshes, so that rotating about the origin and about the centroid differ.
BOX = make_object_model(
    1, "box", trimesh.creation.box((0.16, 0.06, 0.21)).apply_translation([0.02, 0, 0.1]), "box", n_points=256
)
CAN = make_object_model(
    2, "can", trimesh.creation.cylinder(0.03, 0.1).apply_translation([0, 0, 0.05]), "cylinder", n_points=256
)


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
    gt = make_pose(
        euler_xyz_to_matrix(rng.uniform(-np.pi, np.pi, (n, 3))),
        np.c_[rng.uniform(-0.2, 0.2, (n, 2)), rng.uniform(0.5, 1.3, n)],
    )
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
    small = sample_init_poses(
        gt, models, np.random.default_rng(7), profile="train", max_angle_deg=5.0, max_trans_radii=0.1
    )
    rot, _, d_rel = _errors(gt, small, models)
    assert rot.max() <= 5.0 + 1e-6 and d_rel.max() <= 0.1 + 1e-9


@settings(max_examples=30, deadline=None)
@given(
    angles=st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3),
    dt=st.lists(st.floats(-0.1, 0.1), min_size=3, max_size=3),
)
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


# An asymmetric model (an off-centre L of two boxes): every flip about its principal axes changes its geometry.
ELL = make_object_model(
    3,
    "ell",
    trimesh.util.concatenate(
        [
            trimesh.creation.box((0.12, 0.04, 0.03)),
            trimesh.creation.box((0.04, 0.08, 0.03)).apply_translation([0.04, 0.06, 0]),
        ]
    ),
    "none",
    n_points=256,
)


def _sym_rotation_error_deg(gt: np.ndarray, init: np.ndarray, models: list) -> np.ndarray:
    """(n,) rotation error to the closest symmetric ground truth, degrees."""
    from spore_core.objects.symmetry import closest_symmetric_pose

    best = np.stack([closest_symmetric_pose(T, G, m.symmetries) for T, G, m in zip(init, gt, models)])
    return np.rad2deg(rotation_angle(init[:, :3, :3] @ np.swapaxes(best[:, :3, :3], -1, -2)))


def test_heavy_profile_has_the_configured_share_of_large_errors() -> None:
    from spore_core.synthesis.init_error import HEAVY_MISS_RADII, HEAVY_SHARES

    rng = np.random.default_rng(5)
    n = 2000
    models = [BOX if i % 2 else ELL for i in range(n)]
    gt = make_pose(
        euler_xyz_to_matrix(rng.uniform(-np.pi, np.pi, (n, 3))),
        np.c_[rng.uniform(-0.2, 0.2, (n, 2)), rng.uniform(0.5, 1.3, n)],
    )
    init = sample_init_poses(gt, models, np.random.default_rng(6), profile="heavy")
    rot = _sym_rotation_error_deg(gt, init, models)
    _, _, d_rel = _errors(gt, init, models)
    # flips (180 deg, or a quarter turn for the box whose flips are symmetries) and 45-75 deg rotations
    large = HEAVY_SHARES["flip"] + HEAVY_SHARES["large_rotation"]
    assert abs((rot > 40.0).mean() - large) < 0.04
    assert abs((d_rel > 0.7).mean() - HEAVY_SHARES["miss"]) < 0.025  # misses; every other mode stays < 4 cm
    assert d_rel.max() <= HEAVY_MISS_RADII[1] + 1e-9
    assert abs(((rot < 20.5) & (d_rel < 0.7)).mean() - HEAVY_SHARES["bulk"]) < 0.04
    # the box's flips about its axes are symmetries: its gross errors are quarter turns, 90 +- the bulk error
    box = np.array([m is BOX for m in models]) & (rot > 76.0)
    assert box.sum() > 50 and np.all(np.abs(rot[box] - 90.0) < 21.0)


def test_heavy_tail_frames_keep_the_scenes_and_redraw_only_the_inits() -> None:
    from spore_core.frame import YCBV_K, Frame
    from spore_core.synthesis.init_error import with_init_profile

    gt, models = _scene(6, np.random.default_rng(9))
    frame = Frame(
        depth=np.ones((4, 4), np.float32),
        K=YCBV_K.copy(),
        labels=np.zeros((4, 4), np.int32),
        object_ids=np.arange(1, 7),
        init_poses=gt.copy(),
        gt_poses=gt,
        meta={"init_source": "posecnn"},
    )
    a, b = (with_init_profile([frame], lambda f: models, "heavy", 3)[0] for _ in range(2))
    np.testing.assert_array_equal(a.init_poses, b.init_poses)  # seeded per frame
    assert a.depth is frame.depth and a.gt_poses is frame.gt_poses and a.meta["init_source"] == "heavy"
    assert frame.meta["init_source"] == "posecnn" and not np.allclose(a.init_poses, gt)
    with pytest.raises(ValueError, match="ground truth"):
        with_init_profile(
            [Frame(frame.depth, frame.K, frame.labels, frame.object_ids, gt)], lambda f: models, "heavy", 3
        )


def test_detector_profile_is_mostly_along_the_viewing_ray() -> None:
    from spore_core.synthesis.init_error import DETECTOR_ANGLE_DEG, DETECTOR_FLIP_SHARE, DETECTOR_RAY_M

    rng = np.random.default_rng(4)
    gt, models = _scene(3000, rng)
    init = sample_init_poses(gt, models, np.random.default_rng(5), profile="detector")
    rot, d, _ = _errors(gt, init, models)
    flipped = rot > DETECTOR_ANGLE_DEG[1] + 1e-6
    assert 0.5 * DETECTOR_FLIP_SHARE < flipped.mean() < 2.0 * DETECTOR_FLIP_SHARE
    rot = rot[~flipped]
    assert rot.min() >= DETECTOR_ANGLE_DEG[0] - 1e-6 and rot.max() <= DETECTOR_ANGLE_DEG[1] + 1e-6
    c = np.stack([m.centroid for m in models])
    c_gt = np.einsum("nij,nj->ni", gt[:, :3, :3], c) + gt[:, :3, 3]
    c_in = np.einsum("nij,nj->ni", init[:, :3, :3], c) + init[:, :3, 3]
    ray = c_gt / np.linalg.norm(c_gt, axis=1, keepdims=True)
    along = np.abs(np.einsum("ni,ni->n", c_in - c_gt, ray))
    across = np.sqrt(np.maximum(d**2 - along**2, 0.0))
    assert along.min() >= DETECTOR_RAY_M[0] - 1e-9 and along.max() <= DETECTOR_RAY_M[1] + 1e-9
    assert np.median(across / along) < 0.5  # mostly along the ray
    assert 0.015 <= np.median(d) <= 0.035  # 1.5-3.5 cm off, as today's RGB estimators
