"""Pose-error metrics against hand-computed cases and their invariants."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from spore_core.geometry import axis_angle_to_matrix, make_pose, transform_points
from spore_core.metrics import (
    YCBV_AD_SYMMETRIC_IDS,
    ad,
    add,
    adi,
    ar_mspd,
    ar_mssd,
    auc,
    average_recall,
    mean_class_auc,
    mspd,
    mssd,
    pose_errors,
    recall,
    summarize,
)
from spore_core.objects.registry import ObjectRegistry, make_object_model


@pytest.fixture(scope="module")
def box_model():
    # three distinct side lengths: the "box" class maps it onto itself by 180 deg about x, y, z
    return make_object_model(2, "box", trimesh.creation.box(extents=(0.10, 0.06, 0.03)), "box", n_points=512)


@pytest.fixture(scope="module")
def plain_model():
    mesh = trimesh.creation.box(extents=(0.08, 0.05, 0.02))
    return make_object_model(10, "plain", mesh, "none", n_points=512)


def _pose(axis, angle, t):
    return make_pose(axis_angle_to_matrix(np.asarray(axis, float), angle), np.asarray(t, float))


def test_identity_is_zero_and_auc_100(box_model):
    T = _pose((0, 1, 0), 0.3, (0.1, -0.05, 0.8))
    assert add(T, T, box_model.points) == pytest.approx(0.0, abs=1e-12)
    assert adi(T, T, box_model.points) == pytest.approx(0.0, abs=1e-12)
    assert auc(np.zeros(7)) == pytest.approx(100.0)


def test_pure_translation_gives_its_length(plain_model):
    T_gt = _pose((1, 0, 0), 0.4, (0.0, 0.0, 0.7))
    T_est = T_gt.copy()
    T_est[:3, 3] += (0.003, -0.004, 0.0)  # 5 mm
    assert add(T_est, T_gt, plain_model.points) == pytest.approx(0.005, rel=1e-9)
    assert adi(T_est, T_gt, plain_model.points) <= 0.005 + 1e-12


def test_symmetric_rotation_zero_adi_positive_add(box_model):
    T_gt = _pose((0, 0, 1), 0.2, (0.05, 0.0, 0.9))
    S = box_model.symmetries[1]  # a 180 deg symmetry of the box (an involution)
    T_est = T_gt @ S
    # a point set closed under S: each point's symmetric image is in the set, so ADI is exactly 0
    closed = np.concatenate([box_model.points, transform_points(S, box_model.points)])
    assert adi(T_est, T_gt, closed) == pytest.approx(0.0, abs=1e-12)
    assert add(T_est, T_gt, closed) > 0.01
    # on the model's own samples ADI is only the sampling gap (~6 mm spacing at 512 points), far below ADD
    assert adi(T_est, T_gt, box_model.points) < 0.005
    assert add(T_est, T_gt, box_model.points) > 0.01
    assert ad(T_est, T_gt, box_model) == adi(T_est, T_gt, box_model.points)
    assert ad(T_est, T_gt, box_model, symmetric=False) == add(T_est, T_gt, box_model.points)
    # on YCB-V the box id 2 is NOT in the ADI list, so AD = ADD there
    assert ad(T_est, T_gt, box_model, symmetric=box_model.id in YCBV_AD_SYMMETRIC_IDS) > 0.01


def test_auc_of_known_error_list():
    # sorted [.02, .04, inf, inf], accuracy [.25, .5, .75, 1]:
    # VOCap area = .02*.25 + .02*.5 + .06*.5 = .045, times 10 -> 45 %
    assert auc(np.array([0.2, 0.04, 0.02, 0.5])) == pytest.approx(45.0)
    assert auc(np.array([0.11, 0.3])) == 0.0
    # the toolbox's right-end rule: [0, .05] -> 100 (accuracy 1 taken over the whole (0, .05] step)
    assert auc(np.array([0.0, 0.05])) == pytest.approx(100.0)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(0.0, 0.2, allow_nan=False), min_size=1, max_size=60))
def test_auc_is_the_step_integral_up_to_one_over_n(errors):
    e = np.array(errors)
    exact = 100.0 * np.mean(np.clip(0.1 - e, 0.0, None)) / 0.1  # area under the empirical CDF
    a = auc(e)
    assert exact - 1e-9 <= a <= exact + 100.0 / len(e) + 1e-9


def test_mean_class_auc_averages_classes_not_objects():
    errors = np.array([0.0, 0.0, 0.0, 0.2])
    classes = np.array([1, 1, 1, 2])
    assert mean_class_auc(errors, classes) == pytest.approx(50.0)
    assert auc(errors) == pytest.approx(75.0)


def test_recall_thresholds():
    errors = np.array([0.001, 0.004, 0.009, 0.02])
    diam = np.full(4, 0.1)
    assert recall(errors, diam, 0.1) == pytest.approx(75.0)
    assert recall(errors, diam, 0.05) == pytest.approx(50.0)
    assert recall(errors, diam, 0.02) == pytest.approx(25.0)


def test_summarize_keys_and_batch(box_model, plain_model):
    reg = ObjectRegistry()
    reg.add(box_model)
    reg.add(plain_model)
    T_gt = np.stack([_pose((0, 0, 1), 0.1, (0, 0, 0.8)), _pose((1, 0, 0), 0.2, (0.1, 0, 0.9))])
    T_est = T_gt.copy()
    T_est[0, :3, 3] += (0.0, 0.008, 0.0)
    T_est[1, :3, 3] += (0.0, 0.0, 0.02)
    err = pose_errors(T_est, T_gt, [2, 10], reg, ad_symmetric_ids=YCBV_AD_SYMMETRIC_IDS)
    np.testing.assert_allclose(err.add, [0.008, 0.02], rtol=1e-9)
    np.testing.assert_array_equal(err.ad, err.add)  # neither id is in the YCB-V ADI list
    assert err.adi[0] < err.add[0]  # the box slides along its own faces under ADI
    s = summarize(err)
    assert set(s) == {"add_auc", "ad_auc", "adi_auc", "ad_recall_01d", "ad_recall_005d", "ad_recall_002d"}
    # one object per class: the toolbox's right-end rule gives 100 per class
    assert s["add_auc"] == pytest.approx(100.0)
    # pooled: .008 * .5 + .012 * 1 + .08 * 1 = .096 -> 96 %
    assert summarize(err, per_class=False)["add_auc"] == pytest.approx(96.0)
    # box diameter ~12 cm: 8 mm passes 0.1d (12 mm) but not 0.05d (6 mm); 20 mm on the ~9.6 cm box fails both
    assert (s["ad_recall_01d"], s["ad_recall_005d"], s["ad_recall_002d"]) == (50.0, 0.0, 0.0)


@settings(max_examples=25, deadline=None)
@given(
    st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)).filter(lambda a: np.linalg.norm(a) > 1e-3),
    st.floats(-np.pi, np.pi),
    st.tuples(*[st.floats(-0.05, 0.05)] * 3),
    st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)).filter(lambda a: np.linalg.norm(a) > 1e-3),
    st.floats(-np.pi, np.pi),
)
def test_adi_below_add_and_invariant_to_common_motion(axis, angle, dt, axis2, angle2):
    pts = np.random.default_rng(0).uniform(-0.05, 0.05, (200, 3))
    T_gt = _pose((0, 0, 1), 0.0, (0, 0, 0.8))
    T_est = _pose(axis, angle, np.array(dt) + (0, 0, 0.8))
    a, s = add(T_est, T_gt, pts), adi(T_est, T_gt, pts)
    assert s <= a + 1e-12
    W = _pose(axis2, angle2, (0.3, -0.2, 0.1))  # the same rigid motion of the camera applied to both poses
    assert add(W @ T_est, W @ T_gt, pts) == pytest.approx(a, abs=1e-9)
    assert adi(W @ T_est, W @ T_gt, pts) == pytest.approx(s, abs=1e-9)


def test_bad_input_raises(box_model):
    T = np.eye(4)
    with pytest.raises(ValueError, match="shape"):
        add(np.eye(3), T, box_model.points)
    with pytest.raises(ValueError, match="empty"):
        adi(T, T, np.zeros((0, 3)))
    with pytest.raises(ValueError, match="non-negative"):
        auc(np.array([-0.1]))
    with pytest.raises(ValueError, match="empty"):
        auc(np.array([]))
    with pytest.raises(ValueError, match="same length"):
        recall(np.zeros(3), np.zeros(2), 0.1)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.floats(0.0, 0.2), st.floats(0.05, 0.3)), min_size=1, max_size=30))
def test_share_above_counts_the_objects_recall_misses(pairs) -> None:
    from spore_core.metrics import recall, share_above

    e, d = np.array(pairs).T
    on_edge = np.isclose(e, 0.1 * d, rtol=0, atol=1e-15)
    if not on_edge.any():  # an error exactly at 0.1 d is in neither
        assert abs(share_above(e, d, 0.1) + recall(e, d, 0.1) - 100.0) < 1e-9
    assert share_above(np.array([0.011, 0.009]), np.array([0.1, 0.1]), 0.1) == 50.0
    with pytest.raises(ValueError):
        share_above(np.zeros(0), np.zeros(0), 0.1)


# ------------------------------------------------------------------------------------------------ BOP MSSD / MSPD

#: the 8 vertices of a 10 cm cube centred on the object origin
CUBE = np.array([[x, y, z] for x in (-0.05, 0.05) for y in (-0.05, 0.05) for z in (-0.05, 0.05)])
K_VGA = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])


def test_mssd_of_a_translation_is_its_length():
    T_gt = _pose((1, 0, 0), 0.4, (0.0, 0.0, 0.7))
    T_est = T_gt.copy()
    T_est[:3, 3] += (0.003, -0.004, 0.0)  # 5 mm
    assert mssd(T_est, T_gt, CUBE, np.eye(4)[None]) == pytest.approx(0.005, rel=1e-12)


def test_mssd_rotation_about_a_symmetry_axis_needs_the_symmetry():
    cube = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
    square = make_object_model(3, "cube", cube, "cuboid", n_points=64)  # 90 deg steps about z: in the set
    flat = make_object_model(4, "cube", cube, "box", n_points=64)  # 180 deg about x, y, z only
    T_gt = _pose((1, 0, 0), 0.3, (0.02, 0.0, 0.8))
    T_est = T_gt @ _pose((0, 0, 1), np.pi / 2, (0, 0, 0))
    vertices = np.asarray(cube.vertices)
    # without the symmetry every vertex moves to its neighbour along an edge: exactly the 10 cm side
    assert mssd(T_est, T_gt, vertices, np.eye(4)[None]) == pytest.approx(0.1, rel=1e-9)
    assert mssd(T_est, T_gt, vertices, square.symmetries) == pytest.approx(0.0, abs=1e-9)
    # the 180 deg set: 180 about z leaves a 90 deg difference (0.1 m), those about x / y move corners further
    assert mssd(T_est, T_gt, vertices, flat.symmetries) == pytest.approx(0.1, rel=1e-9)


def test_mspd_of_a_known_shift_in_pixels():
    T_gt = _pose((0, 0, 1), 0.0, (0.0, 0.0, 1.0))
    T_est = T_gt.copy()
    T_est[0, 3] += 0.01  # 1 cm sideways: u moves by fx * 0.01 / z, most at the nearest vertices (z = 0.95 m)
    assert mspd(T_est, T_gt, CUBE, np.eye(4)[None], K_VGA) == pytest.approx(500.0 * 0.01 / 0.95, rel=1e-12)
    quarter = _pose((0, 0, 1), np.pi / 2, (0, 0, 0))
    symmetries = np.stack([np.linalg.matrix_power(quarter, k) for k in range(4)])
    assert mspd(T_gt @ quarter, T_gt, CUBE, symmetries, K_VGA) == pytest.approx(0.0, abs=1e-9)
    assert mspd(T_gt @ quarter, T_gt, CUBE, np.eye(4)[None], K_VGA) > 40.0  # 10 cm at 1 m: ~50 px


def test_average_recall_by_hand():
    # MSSD / d = [.02, .12, .27, .6] below .05 .10 .15 ... .50: 1 1 2 2 2 3 3 3 3 3 of 4 -> 23 / 40
    assert ar_mssd(np.array([0.004, 0.024, 0.054, 0.12]), np.full(4, 0.2)) == pytest.approx(57.5)
    # 1280 px wide: thresholds 10 .. 100 px; [3, 12, 60, 95] px below them: 1 2 2 2 2 2 3 3 3 4 -> 24 / 40
    assert ar_mspd(np.array([3.0, 12.0, 60.0, 95.0]), np.full(4, 1280.0)) == pytest.approx(60.0)
    # correct means strictly below: 5 px at 640 px passes 10 .. 50 but not 5
    assert ar_mspd(np.array([5.0]), np.array([640.0])) == pytest.approx(90.0)
    assert average_recall(np.array([0.5, 1.5]), np.array([1.0, 2.0])) == pytest.approx(75.0)
    with pytest.raises(ValueError):
        average_recall(np.zeros(0), np.array([1.0]))
    with pytest.raises(ValueError):
        ar_mssd(np.zeros(2), np.zeros(2))


def test_summarize_bop_recalls_class_mean_and_pooled(box_model, plain_model):
    reg = ObjectRegistry()
    reg.add(box_model)
    reg.add(plain_model)
    T_gt = np.stack(
        [
            _pose((0, 0, 1), 0.1, (0, 0, 0.8)),
            _pose((0, 0, 1), 0.3, (0.05, 0, 0.9)),
            _pose((1, 0, 0), 0.2, (0.1, 0, 0.9)),
        ]
    )
    T_est = T_gt.copy()
    T_est[0, :3, 3] += (0.0, 0.008, 0.0)  # box, d = |(.10, .06, .03)| = 12.04 cm: 0.066 d passes 9 of 10
    T_est[2, :3, 3] += (0.0, 0.0, 0.02)  # plain, d = |(.08, .05, .02)| = 9.64 cm: 0.207 d passes 6 of 10
    err = pose_errors(T_est, T_gt, [2, 2, 10], reg, K=K_VGA, image_width=640)  # the second box is exact
    assert err.mssd == pytest.approx([0.008, 0.0, 0.02], abs=1e-12)
    assert np.all(err.mspd[[0, 2]] > 1.0) and err.mspd[1] == pytest.approx(0.0, abs=1e-9)
    s = summarize(err)
    assert s["ar_mssd"] == pytest.approx(((90.0 + 100.0) / 2 + 60.0) / 2)  # box class 95, plain 60
    assert summarize(err, per_class=False)["ar_mssd"] == pytest.approx(100.0 * 25 / 30)
    assert summarize(err, per_class=False)["ar_mspd"] == pytest.approx(ar_mspd(err.mspd, np.full(3, 640.0)))
    with pytest.raises(ValueError, match="together"):
        pose_errors(T_est, T_gt, [2, 2, 10], reg, K=K_VGA)


@settings(max_examples=20, deadline=None)
@given(
    st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)).filter(lambda a: np.linalg.norm(a) > 1e-3),
    st.floats(-np.pi, np.pi),
    st.tuples(*[st.floats(-0.03, 0.03)] * 3),
)
def test_mssd_mspd_equal_the_brute_force_minimum_over_symmetries(axis, angle, dt):
    """The bound-ordered search over a cylinder's 144 symmetries finds exactly the minimum of all of them."""
    model = make_object_model(1, "can", trimesh.creation.cylinder(0.04, 0.1, sections=64), "cylinder", n_points=64)
    vertices = np.asarray(model.mesh.vertices)
    T_gt = _pose((1, 0, 0), 0.5, (0.0, 0.0, 0.8))
    T_est = _pose(axis, angle, np.array(dt) + (0, 0, 0.8))
    p_est = transform_points(T_est, vertices)
    p_sym = [transform_points(T_gt @ S, vertices) for S in model.symmetries]

    def uv(p):
        return (p @ K_VGA.T)[:, :2] / (p @ K_VGA.T)[:, 2:]

    assert mssd(T_est, T_gt, vertices, model.symmetries) == pytest.approx(
        min(np.linalg.norm(p_est - p, axis=1).max() for p in p_sym), rel=1e-12
    )
    assert mspd(T_est, T_gt, vertices, model.symmetries, K_VGA) == pytest.approx(
        min(np.linalg.norm(uv(p_est) - uv(p), axis=1).max() for p in p_sym), rel=1e-12
    )
