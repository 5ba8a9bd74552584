"""Property tests of the rigid-transform helpers and the symmetry sets."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from spore_core import geometry as g
from spore_core.objects.symmetry import (
    SYMMETRY_CLASSES,
    closest_symmetric_pose,
    closest_symmetric_poses,
    symmetry_rotations,
    symmetry_transforms,
)

finite = st.floats(-10, 10, allow_nan=False, allow_infinity=False)
angles = arrays(np.float64, (3,), elements=st.floats(-3.1, 3.1))
quats = arrays(np.float64, (4,), elements=st.floats(-1, 1)).filter(lambda q: np.linalg.norm(q) > 1e-3)


@given(angles, arrays(np.float64, (3,), elements=finite))
def test_invert_pose_is_inverse(a, t):
    T = g.make_pose(g.euler_xyz_to_matrix(a), t)
    np.testing.assert_allclose(T @ g.invert_pose(T), np.eye(4), atol=1e-9)


@given(angles)
def test_euler_round_trip(a):
    R = g.euler_xyz_to_matrix(a)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(g.euler_xyz_to_matrix(g.matrix_to_euler_xyz(R)), R, atol=1e-7)


def test_euler_is_extrinsic_xyz():
    a = np.array([0.3, -0.2, 0.5])
    Rx = g.axis_angle_to_matrix(np.array([1.0, 0, 0]), a[0])
    Ry = g.axis_angle_to_matrix(np.array([0, 1.0, 0]), a[1])
    Rz = g.axis_angle_to_matrix(np.array([0, 0, 1.0]), a[2])
    np.testing.assert_allclose(g.euler_xyz_to_matrix(a), Rz @ Ry @ Rx, atol=1e-12)


@given(quats)
def test_quaternion_round_trip(q):
    R = g.quaternion_to_matrix(q)
    q2 = g.matrix_to_quaternion(R)
    qn = q / np.linalg.norm(q)
    assert min(np.abs(q2 - qn).max(), np.abs(q2 + qn).max()) < 1e-7
    np.testing.assert_allclose(g.quaternion_to_matrix(q2), R, atol=1e-9)


@pytest.mark.parametrize("q", [[0, 0, 0, 0], [np.nan, 0, 0, 1], [np.inf, 0, 0, 1]])
def test_bad_quaternion_raises(q):
    with pytest.raises(ValueError, match="quaternion"):
        g.quaternion_to_matrix(np.array(q, dtype=float))


def test_bad_shapes_name_the_argument():
    with pytest.raises(ValueError, match="T must have shape"):
        g.invert_pose(np.eye(3))


@settings(max_examples=30)
@given(angles, arrays(np.float64, (5, 3), elements=finite))
def test_transform_points_matches_homogeneous(a, p):
    T = g.make_pose(g.euler_xyz_to_matrix(a), np.array([0.1, -0.2, 0.3]))
    ph = np.concatenate([p, np.ones((5, 1))], axis=1) @ T.T
    np.testing.assert_allclose(g.transform_points(T, p), ph[:, :3], atol=1e-9)


@pytest.mark.parametrize("cls", sorted(SYMMETRY_CLASSES))
def test_symmetry_sets_are_groups_of_rotations(cls):
    R = symmetry_rotations(cls)
    np.testing.assert_allclose(R[0], np.eye(3))
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-9)
    # closed under composition: every product is (close to) a member
    for i in range(0, len(R), max(1, len(R) // 7)):
        for j in range(0, len(R), max(1, len(R) // 5)):
            d = np.abs(R[None] - (R[i] @ R[j])[None]).reshape(len(R), -1).max(axis=1)
            assert d.min() < 1e-6, (cls, i, j)


def test_symmetry_sizes():
    sizes = {c: len(symmetry_rotations(c)) for c in SYMMETRY_CLASSES}
    assert sizes == {"none": 1, "rotational": 72, "cylinder": 144, "box": 4, "cuboid": 8, "front_back": 2}


def test_closest_symmetric_pose_picks_nearest_equivalent():
    S = symmetry_transforms("front_back")
    T_gt = g.make_pose(g.euler_xyz_to_matrix(np.array([0.1, 0.2, 0.3])), np.array([0.0, 0.0, 1.0]))
    # an estimate close to the flipped ground truth must be matched with the flipped one
    T_est = T_gt @ S[1] @ g.make_pose(g.euler_xyz_to_matrix(np.array([0.0, 0.0, 0.05])), np.zeros(3))
    T_sym = closest_symmetric_pose(T_est, T_gt, S)
    np.testing.assert_allclose(T_sym, T_gt @ S[1], atol=1e-12)
    assert g.rotation_angle(T_sym[:3, :3].T @ T_est[:3, :3]) == pytest.approx(0.05, abs=1e-9)


@settings(max_examples=40, deadline=None)
@given(
    st.lists(st.tuples(st.sampled_from(sorted(SYMMETRY_CLASSES)), angles, angles), min_size=1, max_size=4),
    arrays(np.float64, (3,), elements=st.floats(-0.5, 0.5)),
)
def test_closest_symmetric_poses_give_each_objects_own_nearest_equivalent(objects, t):
    """Objects of different symmetry sets at once: each result is the pose times one of its own symmetries, none
    of whose equivalents is nearer its reference; an object without symmetry keeps its pose."""
    sets = [symmetry_transforms(cls) for cls, _, _ in objects]
    T = np.stack([g.make_pose(g.euler_xyz_to_matrix(a), t) for _, a, _ in objects])
    T_ref = np.stack([g.make_pose(g.euler_xyz_to_matrix(b), t) for _, _, b in objects])
    out = closest_symmetric_poses(T_ref, T, sets)
    for i, S in enumerate(sets):
        equivalents = T[i] @ S
        assert np.abs(equivalents - out[i]).max(axis=(1, 2)).min() < 1e-12
        angle = g.rotation_angle(T_ref[i, :3, :3].T @ out[i, :3, :3])
        assert angle <= g.rotation_angle(np.swapaxes(equivalents[:, :3, :3], 1, 2) @ T_ref[i, :3, :3]).min() + 1e-9
        if len(S) == 1:
            np.testing.assert_array_equal(out[i], T[i])
    assert closest_symmetric_poses(T_ref[:0], T[:0], []).shape == (0, 4, 4)


rotations = angles.map(g.euler_xyz_to_matrix)
noise = arrays(np.float64, (3, 3), elements=st.floats(-1e-4, 1e-4))


@given(rotations, noise, st.floats(1e-3, 10.0))
def test_project_to_so3_is_orthonormal_idempotent_and_nearest(R0, E, scale):
    M = R0 + E  # a rotation read from a file with a few decimals (or 1e-6 imprecise, as real meta.mat files)
    R, dev = g.project_to_so3(M)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    assert dev == pytest.approx(np.abs(R - M).max(), abs=0) and dev <= 3 * np.abs(E).max() + 1e-15
    R2, dev2 = g.project_to_so3(R)
    np.testing.assert_allclose(R2, R, atol=1e-14)
    assert dev2 < 1e-14
    # nearest rotation: no rotation near it (nor the one M came from) is closer to M in the Frobenius norm
    d = np.linalg.norm(R - M)
    assert d <= np.linalg.norm(R0 - M) + 1e-15
    for axis in np.eye(3):
        for a in (1e-5, -1e-5):
            assert d <= np.linalg.norm(R @ g.axis_angle_to_matrix(axis, a) - M) + 1e-15
    # the projection of a scaled rotation is the rotation (SVD ignores the singular values)
    np.testing.assert_allclose(g.project_to_so3(scale * R0)[0], R0, atol=1e-12)


def test_project_to_so3_batches_and_rejects_reflections_by_deviation():
    R0 = g.euler_xyz_to_matrix(np.array([[0.1, 0.2, 0.3], [1.0, -2.0, 0.5]]))
    R, dev = g.project_to_so3(R0)
    assert R.shape == (2, 3, 3) and dev.shape == (2,) and dev.max() < 1e-14
    F = R0[0] @ np.diag([1.0, 1.0, -1.0])  # a reflection: its nearest rotation is far away
    Rf, devf = g.project_to_so3(F)
    assert np.linalg.det(Rf) == pytest.approx(1.0) and devf >= 1.0
    with pytest.raises(ValueError, match="non-finite"):
        g.project_to_so3(np.full((3, 3), np.nan))
    with pytest.raises(ValueError, match="R must have shape"):
        g.project_to_so3(np.eye(4))
