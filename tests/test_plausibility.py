"""Surface distance and plausibility classes on scenes built here (boxes, cylinders on a tilted table)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from spore_core.agent.scene_distance import scene_surface_distance
from spore_core.assessment.plausibility import evaluate_poses, sample_model_points, support_margin
from spore_core.geometry import axis_angle_to_matrix, make_pose
from spore_core.objects.registry import make_object_model
from spore_core.scene.plane import fit_plane, plane_from_param
from spore_core.scene.surface_distance import scene_contacts, surface_distance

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
    poses = np.stack(
        [
            on_table(0.0, 0.0, HALF_H[1], axis_angle_to_matrix(np.array([0, 0, 1.0]), 0.3)),
            on_table(0.22, 0.0, HALF_H[2]),
            on_table(-0.2, 0.05, HALF_H[3]),
            on_table(0.0, 0.0, 2 * HALF_H[1] + HALF_H[2], axis_angle_to_matrix(np.array([0, 0, 1.0]), 0.3)),
        ]
    )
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
    """The policy's batched torch kernel, in float64 on the same samples, is the k-d tree path to rounding."""
    models, poses = resting_scene()
    # 3 mm gap under the top cube: exactly coplanar touching faces would leave the inside test to rounding
    poses[3, :3, 3] += 0.003 * PLANE.normal
    pts = sample_model_points(models, poses, 300)
    ref = scene_contacts(pts, models, poses, PLANE.plane, cutoff_m=10.0).distance
    M = len(models)
    f = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float64))  # noqa: E731
    ref_pts = f([m.points @ T[:3, :3].T + T[:3, 3] for m, T in zip(models, poses)])  # (M, R, 3) camera frame
    ref_nrm = f([m.normals @ T[:3, :3].T for m, T in zip(models, poses)])
    centres = f([T[:3, :3] @ m.centroid + T[:3, 3] for m, T in zip(models, poses)])
    radii = f([m.radius for m in models])
    out = scene_surface_distance(f(pts), ref_pts, ref_nrm, f(PLANE.plane), centres, radii, far_m=10.0)
    assert out.shape == (M, pts.shape[1])
    np.testing.assert_allclose(out.numpy(), ref, atol=1e-9)
    # the bounding-sphere pruning changes nothing
    unpruned = scene_surface_distance(f(pts), ref_pts, ref_nrm, f(PLANE.plane), far_m=10.0)
    np.testing.assert_allclose(unpruned.numpy(), out.numpy(), atol=1e-12)
    # leaving an object out of the scene (the first) can only raise the others' distances
    out2 = scene_surface_distance(f(pts[1:]), ref_pts[1:], ref_nrm[1:], None, centres[1:], radii[1:], far_m=10.0)
    ref2 = scene_contacts(pts, models, poses, None, cutoff_m=10.0).distance
    assert np.all(out2.numpy() >= ref2[1:] - 1e-9)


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
    with pytest.raises(ValueError, match="ref_points"):
        scene_surface_distance(torch.zeros(2, 5, 3), torch.zeros(3, 4, 3), torch.zeros(3, 4, 3), None)


# ------------------------------------------------------------------------------------- generated settled scenes
@pytest.fixture(scope="module")
def settled():  # ~10 s of pybullet settling on an idle machine
    """Three generated frames of six settled YCB-V stand-ins (pybullet), with their models and true planes."""
    from spore_core.objects.ycbv_models import ycbv_registry
    from spore_core.synthesis.scene_gen import generate_frames

    reg = ycbv_registry()
    frames = generate_frames(reg, 3, seed=0, n_objects=(6, 6))
    return reg, frames


def _true_plane(frame):
    p = frame.meta["plane_cam"]
    return plane_from_param(p[:3], p[3])


@pytest.mark.slow
def test_generated_ground_truth_is_plausible_and_ransac_finds_the_table(settled) -> None:
    from spore_core.assessment.plausibility import evaluate_frame

    reg, frames = settled
    n_ok = n = 0
    for f in frames:
        fit = fit_plane(f.depth, f.K, f.labels, seed=0)
        true = _true_plane(f)
        assert fit.ok, fit.reason
        assert np.degrees(np.arccos(min(1.0, fit.normal @ true.normal))) < 1.0
        assert abs(fit.plane[3] - true.plane[3]) < 0.005
        fp = evaluate_frame(f, reg, f.gt_poses)  # RANSAC plane, default eps
        n_ok += fp.n_plausible
        n += len(fp)
    assert n >= 12 and n_ok / n >= 0.9  # the >= 95 % figure over 100 frames comes from bench/plausibility.py


@pytest.mark.slow
def test_generated_objects_moved_down_intersect_and_lone_ones_moved_up_float(settled) -> None:
    reg, frames = settled
    for f in frames:
        models = [reg[int(i)] for i in f.object_ids]
        plane = _true_plane(f)
        gt = evaluate_poses(models, f.gt_poses, plane)
        pts = sample_model_points(models, f.gt_poses, 1024)
        on_table = plane.height(pts).min(axis=1) < 0.01
        for i in range(len(models)):
            if gt[i].status != "plausible":
                continue
            down = f.gt_poses.copy()
            down[i, :3, 3] -= 0.03 * plane.normal  # into the table, or into what it rests on
            assert evaluate_poses(models, down, plane)[i].status == "intersecting"
            if on_table[i]:  # alone on the table: 3 cm up leaves nothing to touch
                up = f.gt_poses[i : i + 1].copy()
                up[0, :3, 3] += 0.03 * plane.normal
                assert evaluate_poses([models[i]], up, plane)[0].status == "floating"


@pytest.mark.slow
def test_generated_objects_tilted_30deg_about_an_edge_are_not_stable(settled) -> None:
    from spore_core.scene.plane import plane_basis

    reg, frames = settled
    checked = 0
    for f in frames:
        plane = _true_plane(f)
        B = plane_basis(plane.plane)
        for oid, T in zip(f.object_ids, f.gt_poses):
            m = reg[int(oid)]
            pts = sample_model_points([m], T[None], 1024)[0]
            h = plane.height(pts)
            if h.min() > 0.005 or not evaluate_poses([m], T[None], plane)[0].stable:
                continue  # only objects standing on the table by themselves
            # edge: the lowest points furthest along a horizontal direction; tilt about the horizontal axis there
            along = B[0]
            foot = pts[(h < 0.005)]
            pivot = foot[np.argmax(foot @ along)]
            axis = np.cross(plane.normal, along)  # horizontal; turning by +30 deg lifts the -along side
            R = axis_angle_to_matrix(axis, np.deg2rad(30.0))
            tilted = T.copy()
            tilted[:3, :3] = R @ T[:3, :3]
            tilted[:3, 3] = R @ (T[:3, 3] - pivot) + pivot
            tp = sample_model_points([m], tilted[None], 1024)[0]
            th = plane.height(tp)
            tilted[:3, 3] -= th.min() * plane.normal  # held in place, touching the table
            touching = tp[th - th.min() < 0.01] - pivot
            off_axis = np.linalg.norm(touching - np.outer(touching @ axis, axis), axis=1)
            if off_axis.max() > 0.03:
                continue  # it came to lean on another part of itself (a handle, a spout): a real support
            rec = evaluate_poses([m], tilted[None], plane)[0]
            assert not rec.stable and rec.status in ("unstable", "floating"), (m.name, rec)
            checked += 1
    assert checked >= 5


@pytest.mark.slow
def test_generated_stacks_are_supported_by_the_object_below(settled) -> None:
    reg, frames = settled
    stacked = 0
    for f in frames:
        models = [reg[int(i)] for i in f.object_ids]
        plane = _true_plane(f)
        pts, nrm = sample_model_points(models, f.gt_poses, 1024, with_normals=True)
        sc = scene_contacts(pts, models, f.gt_poses, plane.plane, normals=nrm, cutoff_m=0.02)
        fp = evaluate_poses(models, f.gt_poses, plane)
        for i in range(len(models)):
            if plane.height(pts[i]).min() > 0.02 and fp[i].plausible:
                # off the table and still stable: its support can only come from objects below it
                assert sc.supported[i].any() and np.all(sc.plane_distance[i][sc.supported[i]] > 0.01)
                # and without those objects it floats
                assert evaluate_poses([models[i]], f.gt_poses[i : i + 1], plane)[0].status == "floating"
                stacked += 1
    assert stacked >= 1


def _reference_contacts(
    points, normals, models, poses, plane, eps, k=10, quorum=0.8, edge_band_m=0.002, support_angle_deg=20.0
):
    """The documented rule, straightforwardly: every point against every other object (k-d tree, no pruning)."""
    from scipy.spatial import cKDTree

    M, N, _ = points.shape
    n_up = plane[:3] / np.linalg.norm(plane[:3])
    d_plane = points @ n_up + plane[3] / np.linalg.norm(plane[:3])
    lowest = d_plane - d_plane.min(axis=1, keepdims=True) < edge_band_m
    supported = (np.abs(d_plane) < eps) & ((normals @ n_up < -np.cos(np.deg2rad(support_angle_deg))) | lowest)
    d_obj = np.full((M, N), np.inf)
    need = int(np.floor(quorum * k)) + 1
    for i in range(M):
        for j in range(M):
            if i == j:
                continue
            R, t = poses[j, :3, :3], poses[j, :3, 3]
            x = (points[i] - t) @ R
            dist, idx = cKDTree(models[j].points).query(x, k=k)
            y, ny = models[j].points[idx], models[j].normals[idx]
            inside = (np.einsum("nkc,nkc->nk", ny, y - x[:, None]) > 0).sum(axis=1) >= need
            d = np.where(inside, -dist[:, 0], dist[:, 0])
            d_obj[i] = np.minimum(d_obj[i], d)
            up = (ny @ (R.T @ n_up) > 0).sum(axis=1) >= need
            supported[i] |= up & (np.abs(d) < eps)
    return np.minimum(d_plane, d_obj), supported


@pytest.mark.slow
def test_pruned_scene_contacts_match_the_unpruned_reference(settled) -> None:
    # the fast path prunes by bounding spheres and grown boxes; within the cutoff it must agree exactly
    reg, frames = settled
    eps, cutoff = 0.01, 0.02
    for f in frames:
        models = [reg[int(i)] for i in f.object_ids]
        fit = fit_plane(f.depth, f.K, f.labels, seed=0)
        for poses in (f.gt_poses, f.init_poses):
            pts, nrm = sample_model_points(models, poses, 1024, with_normals=True)
            sc = scene_contacts(pts, models, poses, fit.plane, eps=eps, normals=nrm, cutoff_m=cutoff)
            ref_d, ref_sup = _reference_contacts(pts, nrm, models, poses, fit.plane, eps)
            close = ref_d < cutoff
            np.testing.assert_allclose(sc.distance[close], ref_d[close], rtol=0, atol=1e-12)
            assert np.all(sc.distance[~close] >= cutoff)
            np.testing.assert_array_equal(sc.supported & (np.abs(sc.distance) < eps), ref_sup & (np.abs(ref_d) < eps))
