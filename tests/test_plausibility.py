"""Surface distance and plausibility classes on scenes built here (boxes, cylinders on a tilted table)."""
from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh
from hypothesis import given, settings, strategies as st

from spore_core.geometry import axis_angle_to_matrix, make_pose
from spore_core.plane import fit_plane, plane_from_param
from spore_core.plausibility import evaluate_poses, sample_model_points, support_margin
from spore_core.registry import make_object_model
from spore_core.surface_distance import scene_contacts, surface_distance, surface_distance_torch

BOX = make_object_model(1, "box", trimesh.creation.box((0.10, 0.06, 0.04)), "box", n_points=2048)
CUBE = make_object_model(2, "cube", trimesh.creation.box((0.08, 0.08, 0.05)), "box", n_points=2048)
CAN = make_object_model(3, "can", trimesh.creation.cylinder(0.035, 0.10, sections=72), "cylinder", n_points=2048)
HALF_H = {1: 0.02, 2: 0.025, 3: 0.05}

# A camera 0.8 m from a table it looks down on at 45 degrees: table frame z = up (towards the camera).
T_CAM_TABLE = make_pose(axis_angle_to_matrix(np.array([1.0, 0.0, 0.0]), np.deg2rad(-135.0)), np.array([0.0, 0.1, 0.8]))
_N = T_CAM_TABLE[:3, 2]
PLANE = plane_from_param(_N, -float(_N @ T_CAM_TABLE[:3, 3]))


def on_table(x: float, y: float, z: float, R: np.ndarray | None = None) -> np.ndarray:
    """Camera-from-object pose of an object at table coordinates (x, y, z) of its origin, metres."""
    return T_CAM_TABLE @ make_pose(np.eye(3) if R is None else R, np.array([x, y, z]))


def resting_scene() -> tuple[list, np.ndarray]:
    """Three objects standing on the table, apart, and a cube lying on the box."""
    models = [BOX, CUBE, CAN, CUBE]
    poses = np.stack([
        on_table(0.0, 0.0, HALF_H[1], axis_angle_to_matrix(np.array([0, 0, 1.0]), 0.3)),
        on_table(0.22, 0.0, HALF_H[2]),
        on_table(-0.2, 0.05, HALF_H[3]),
        on_table(0.0, 0.0, 2 * HALF_H[1] + HALF_H[2], axis_angle_to_matrix(np.array([0, 0, 1.0]), 0.3)),
    ])
    return models, poses


def test_resting_objects_are_plausible_and_box_supports_box() -> None:
    models, poses = resting_scene()
    fp = evaluate_poses(models, poses, PLANE)
    assert [o.status for o in fp] == ["plausible"] * 4
    assert fp.rate == 1.0 and fp.n_plausible == 4
    top = fp[3]
    assert top.n_supported > 50 and top.support_margin_m > 0.02
    # the cube on the box is supported only by the box: without the box it floats
    fp2 = evaluate_poses([CUBE], poses[3:], PLANE)
    assert fp2[0].status == "floating"


@pytest.mark.parametrize("i", [0, 1, 2, 3])
def test_moving_down_3cm_intersects_and_up_3cm_floats(i: int) -> None:
    models, poses = resting_scene()
    for dz, status in ((-0.03, "intersecting"), (0.03, "floating")):
        moved = poses.copy()
        moved[i, :3, 3] += dz * PLANE.normal
        # the box with the cube on it: lifting it alone pushes it into the cube, so lift it without the cube
        keep = [0, 1, 2] if (i == 0 and dz > 0) else [0, 1, 2, 3]
        rec = evaluate_poses([models[k] for k in keep], moved[keep], PLANE)[i]
        assert rec.status == status, (dz, rec)
        if status == "intersecting":
            assert rec.intersecting and rec.penetration_m > 0.01  # >= the nearest surface of what it is pushed into
        else:
            assert rec.floating and rec.n_contact == 0


@pytest.mark.parametrize("model", [BOX, CUBE, CAN])
def test_tilted_30deg_about_an_edge_is_not_stable(model) -> None:
    # rotate about the bottom edge x = +a/2 (along the table's y axis): that edge stays on the table
    a = float(model.mesh.extents[0]) / 2.0
    h = HALF_H[model.id]
    R = axis_angle_to_matrix(np.array([0.0, 1.0, 0.0]), np.deg2rad(30.0))  # lifts the x = -a side
    bottom_edge = np.array([a, 0.0, -h])  # object frame (origin at the centre)
    pose = T_CAM_TABLE @ make_pose(R, np.array([a, 0.0, 0.0]) - R @ bottom_edge)
    rec = evaluate_poses([model], pose[None], PLANE)[0]
    assert rec.feasible, rec
    assert not rec.stable and rec.status == "unstable" and rec.support_margin_m < 0
    # the same object upright is stable
    assert evaluate_poses([model], on_table(0, 0, h)[None], PLANE)[0].stable


def test_without_a_plane_everything_is_unknown() -> None:
    models, poses = resting_scene()
    fp = evaluate_poses(models, poses, None)
    assert all(o.status == "unknown" and o.plausible is None for o in fp)
    assert fp.rate is None
    bad = fit_plane(np.zeros((48, 64), np.float32), np.array([[50.0, 0, 32], [0, 50, 24], [0, 0, 1]]))
    fp = evaluate_poses(models, poses, bad)
    assert not bad.ok and all(o.status == "unknown" for o in fp) and fp.notes


def test_interpenetrating_objects_intersect() -> None:
    models, poses = resting_scene()
    moved = poses.copy()
    moved[1] = on_table(0.06, 0.0, HALF_H[2])  # cube pushed 4+ cm into the box, both on the table
    fp = evaluate_poses(models, moved, PLANE)
    assert fp[0].status == "intersecting" and fp[1].status == "intersecting"


@settings(max_examples=20, deadline=None)
@given(x=st.floats(-0.3, 0.3), y=st.floats(-0.3, 0.3), z=st.floats(-0.2, 0.2), yaw=st.floats(0, 6.3))
def test_lone_object_distance_is_its_height(x: float, y: float, z: float, yaw: float) -> None:
    pose = on_table(x, y, z, axis_angle_to_matrix(np.array([0.3, 0.2, 1.0]), yaw))
    pts = sample_model_points([BOX], pose[None], 256)
    d = surface_distance(pts, None, [BOX], pose[None], PLANE.plane)
    np.testing.assert_allclose(d, PLANE.height(pts), atol=1e-12)


@settings(max_examples=15, deadline=None)
@given(u=st.tuples(*[st.floats(-0.9, 0.9)] * 3), shell=st.floats(0.0, 0.015))
def test_inside_outside_sign_of_object_distance(u: tuple[float, float, float], shell: float) -> None:
    # query points strictly inside the box (scaled toward the centre) are negative, points out on a shell positive
    half = np.asarray(BOX.mesh.extents) / 2
    pose = on_table(0.0, 0.0, 0.02)
    inside = np.array(u) * (half - 0.006)
    face = np.argmax(np.abs(np.array(u)) / half)
    outside = np.array(u) * half
    outside[face] = np.sign(u[face] or 1.0) * (half[face] + 0.006 + shell)
    q = np.stack([inside, outside]) @ pose[:3, :3].T + pose[:3, 3]
    far = on_table(1.0, 1.0, 0.5)
    sc = scene_contacts(np.stack([q, q]), [CUBE, BOX], np.stack([far, pose]), None)
    assert sc.object_distance[0, 0] < 0 and sc.object_distance[0, 1] > 0


def test_torch_matches_numpy_and_runs_batched() -> None:
    models, poses = resting_scene()
    # 3 mm gap under the top cube: exactly coplanar touching faces would leave the inside test to rounding
    poses[3, :3, 3] += 0.003 * PLANE.normal
    pts = sample_model_points(models, poses, 300)
    ref = scene_contacts(pts, models, poses, PLANE.plane, cutoff_m=10.0).distance
    M = len(models)
    others, others_n, valid = [], [], []
    for i in range(M):
        js = [j for j in range(M) if j != i]
        others.append(np.stack([models[j].points @ poses[j, :3, :3].T + poses[j, :3, 3] for j in js]))
        others_n.append(np.stack([models[j].normals @ poses[j, :3, :3].T for j in js]))
    out = surface_distance_torch(
        torch.as_tensor(pts), torch.as_tensor(np.stack(others)), torch.as_tensor(np.stack(others_n)),
        torch.ones(M, M - 1, dtype=torch.bool), torch.as_tensor(np.tile(PLANE.plane, (M, 1))),
        far_m=10.0, device="cpu",
    )
    assert out.shape == (M, pts.shape[1])
    np.testing.assert_allclose(out.numpy(), ref, atol=1e-9)
    # padding an invalid far-away "object" changes nothing
    pad = torch.as_tensor(np.stack(others))
    pad[:, 0] = 0.0
    out2 = surface_distance_torch(
        torch.as_tensor(pts), pad, torch.as_tensor(np.stack(others_n)),
        torch.tensor([[False] + [True] * (M - 2)] * M), None, far_m=10.0,
    )
    ref2 = scene_contacts(pts, models, poses, None, cutoff_m=10.0).distance
    assert np.all(out2.numpy() >= ref2 - 1e-9)


def test_support_margin_geometry() -> None:
    sq = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=float)
    assert np.isclose(support_margin(sq, np.array([0.5, 0.5])), 0.5)
    assert np.isclose(support_margin(sq, np.array([0.5, 1.25])), -0.25)
    assert np.isclose(support_margin(sq[:2], np.array([0.5, 0.5])), -0.5)  # a segment: nothing balances on it
    assert support_margin(np.zeros((0, 2)), np.zeros(2)) == float("-inf")


def test_bad_input_raises() -> None:
    models, poses = resting_scene()
    with pytest.raises(ValueError, match="poses"):
        evaluate_poses(models, poses[:2], PLANE)
    with pytest.raises(ValueError, match="eps"):
        evaluate_poses(models, poses, PLANE, eps=0.0)
    with pytest.raises(ValueError, match="points"):
        scene_contacts(np.zeros((4, 10, 2)), models, poses, None)
    with pytest.raises(ValueError, match="finite"):
        scene_contacts(np.full((4, 10, 3), np.nan), models, poses, None)
    with pytest.raises(ValueError, match="quorum"):
        scene_contacts(np.zeros((4, 10, 3)), models, poses, None, quorum=1.5)
    with pytest.raises(ValueError, match="others"):
        surface_distance_torch(torch.zeros(2, 5, 3), torch.zeros(3, 1, 4, 3), torch.zeros(3, 1, 4, 3))
