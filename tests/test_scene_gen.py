"""Synthetic scenes: physical resting contact, camera ranges, visibility filtering, determinism, noise models."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import open3d as o3d
import pytest
import trimesh

from spore_core.frame import YCBV_K, YCBV_SIZE, backproject
from spore_core.geometry import invert_pose, transform_points
from spore_core.objects.registry import ObjectModel, ObjectRegistry, make_object_model
from spore_core.synthesis.depth_noise import DepthNoiseConfig, add_depth_noise, kinect_axial_sigma
from spore_core.synthesis.mask_noise import MaskNoiseConfig, perturb_labels
from spore_core.synthesis.scene_gen import generate_frame, generate_frames, settle_objects

TOL_M = 0.002


@pytest.fixture(scope="module")
def frames(registry: ObjectRegistry) -> list:
    return generate_frames(registry, 3, seed=11)


def _sdf(model: ObjectModel) -> o3d.t.geometry.RaycastingScene:
    s = o3d.t.geometry.RaycastingScene()
    s.add_triangles(
        o3d.core.Tensor(model.mesh.vertices.astype(np.float32)), o3d.core.Tensor(model.mesh.faces.astype(np.uint32))
    )
    return s


def _check_resting(models: list[ObjectModel], T_world: np.ndarray) -> None:
    """No penetration deeper than TOL into the table or another mesh; each object touches something."""
    sdfs = [_sdf(m) for m in models]
    for a, (ma, Ta) in enumerate(zip(models, T_world)):
        pts = transform_points(Ta, np.concatenate([ma.points, ma.mesh.vertices]))
        z_min = pts[:, 2].min()
        assert z_min > -TOL_M, f"object {ma.id} sinks {-z_min * 1000:.1f} mm into the table"
        nearest = z_min
        for b, (mb, Tb) in enumerate(zip(models, T_world)):
            if a == b:
                continue
            local = transform_points(invert_pose(Tb), pts).astype(np.float32)
            sd = sdfs[b].compute_signed_distance(o3d.core.Tensor(local)).numpy()
            assert sd.min() > -TOL_M, f"objects {ma.id} and {mb.id} interpenetrate by {-sd.min() * 1000:.1f} mm"
            nearest = min(nearest, float(np.abs(sd).min()))
        assert nearest < TOL_M, f"object {ma.id} floats {nearest * 1000:.1f} mm above its support"


def test_settled_objects_rest_on_table_or_each_other(registry: ObjectRegistry) -> None:
    rng = np.random.default_rng(5)
    stacked = 0
    for _ in range(3):  # concave objects (bowl, mug, clamps, pitcher) included
        ids = rng.choice(list(registry), size=7, replace=False)
        scene = settle_objects([registry[int(i)] for i in ids], rng)
        assert len(scene.models) >= 3
        _check_resting(scene.models, scene.T_world_obj)
        for m, T in zip(scene.models, scene.T_world_obj):
            stacked += transform_points(T, m.mesh.vertices)[:, 2].min() > TOL_M
    assert stacked >= 1  # dropping over a small area makes some objects land on others


def test_frames_are_physical_and_within_camera_ranges(registry: ObjectRegistry, frames: list) -> None:
    for f in frames:
        assert 3 <= len(f.object_ids) + len(f.meta["occluder_ids"]) <= 8
        assert np.all(np.diff(f.object_ids) > 0)
        T_wc = invert_pose(f.meta["T_cam_world"])
        ids = np.concatenate([f.object_ids, f.meta["occluder_ids"]])
        poses = np.concatenate([f.gt_poses, f.meta["occluder_poses"]])
        _check_resting([registry[int(i)] for i in ids], T_wc[None] @ poses)
        # camera: looks at a point near the table centre from 0.5-1.3 m at 20-70 degrees elevation
        eye, axis = T_wc[:3, 3], T_wc[:3, 2]
        s = -eye[2] / axis[2]
        target = eye + s * axis
        assert np.all(np.abs(target[:2]) <= 0.03 + 1e-9)
        assert 0.5 - 1e-9 <= s <= 1.3 + 1e-9
        assert 20 - 1e-6 <= np.rad2deg(np.arcsin(-axis[2])) <= 70 + 1e-6
        # the plane in the camera frame is the world table top, normal towards the camera
        n, d = f.meta["plane_cam"][:3], f.meta["plane_cam"][3]
        np.testing.assert_allclose(n, f.meta["T_cam_world"][:3, 2], atol=1e-12)
        assert d > 0 and abs(np.linalg.norm(n) - 1) < 1e-12
        # visibility filter, labels only of listed objects, gt labels are exact subsets of valid renders
        assert np.all(f.visib_fract >= 0.1)
        for i in f.object_ids:
            assert np.sum(f.meta["labels_gt"] == i) >= 100
        assert set(np.unique(f.labels)) <= set(f.object_ids.tolist()) | {0}
        assert f.depth.dtype == np.float32 and f.depth.shape == YCBV_SIZE
        np.testing.assert_array_equal(f.K, YCBV_K)


def test_clean_frame_depth_matches_poses(registry: ObjectRegistry) -> None:
    f = generate_frame(registry, np.random.default_rng(3), noise=False)
    plane = f.meta["plane_cam"]
    bg = backproject(f.depth, f.K, f.meta["labels_gt"] == 0)
    assert np.mean(np.abs(bg @ plane[:3] + plane[3]) < 1e-3) > 0.8  # most background is the table
    assert np.all(f.depth[0:5, :] >= 0)
    for i, T in zip(f.object_ids, f.gt_poses):  # labelled points lie on the model surface at the gt pose
        pts = transform_points(invert_pose(T), backproject(f.depth, f.K, f.labels == i)).astype(np.float32)
        dist = _sdf(registry[int(i)]).compute_distance(o3d.core.Tensor(pts)).numpy()
        assert np.median(dist) < 1e-3


def test_points_by_id_gives_each_objects_points_of_exactly(registry: ObjectRegistry, frames: list) -> None:
    for f in frames:
        ids = [int(i) for i in f.object_ids] + [999]  # an id without pixels has no points
        got = f.points_by_id(ids)
        for i, pts in zip(ids, got):
            np.testing.assert_array_equal(pts, f.points_of(i))
        assert len(got[-1]) == 0 and sum(map(len, got)) > 0
        pixels = f.pixels_by_id(ids)
        for i, (v, u) in zip(ids, pixels):
            vv, uu = np.nonzero((f.labels == i) & (f.depth > 0))
            np.testing.assert_array_equal(v, vv)
            np.testing.assert_array_equal(u, uu)
        np.testing.assert_array_equal(f.valid_pixel_counts(), [len(f.points_of(int(i))) for i in f.object_ids])


def test_the_pixels_found_once_follow_new_arrays_and_refuse_edits_in_place(frames: list) -> None:
    """The labelled pixels are found once per (depth, labels) pair and shared with subsets; a frame given new
    labels finds them again, and editing the arrays in place raises instead of leaving them stale."""
    f = frames[0]
    first = int(f.object_ids[0])
    before = f.valid_pixel_counts()
    sub = f.subset(np.arange(len(f.object_ids)) > 0)
    np.testing.assert_array_equal(sub.valid_pixel_counts(), before[1:])
    with pytest.raises(ValueError, match="read-only"):
        f.labels[f.labels == first] = 0
    with pytest.raises(ValueError, match="read-only"):
        f.depth[0, 0] = 1.0
    g = replace(f, labels=np.where(f.labels == first, 0, f.labels))
    assert g.valid_pixel_counts()[0] == 0 and before[0] > 0
    np.testing.assert_array_equal(g.valid_pixel_counts()[1:], before[1:])
    assert len(g.pixels_by_id([first])[0][0]) == 0
    np.testing.assert_array_equal(f.valid_pixel_counts(), before)  # the original keeps its own
    sub.labels = g.labels  # a new array assigned to a frame that had found its pixels
    assert sub.valid_pixel_counts()[0] == before[1]
    sub.labels = np.where(f.labels == int(sub.object_ids[0]), 0, f.labels)
    assert sub.valid_pixel_counts()[0] == 0


def test_same_seed_same_frames_and_prefix_stability(registry: ObjectRegistry, frames: list) -> None:
    again = generate_frames(registry, 2, seed=11)
    for a, b in zip(frames, again):
        np.testing.assert_array_equal(a.depth, b.depth)
        np.testing.assert_array_equal(a.labels, b.labels)
        np.testing.assert_array_equal(a.gt_poses, b.gt_poses)
        np.testing.assert_array_equal(a.init_poses, b.init_poses)
        assert a.meta["scene_seed"] == b.meta["scene_seed"]
    other = generate_frames(registry, 1, seed=12)[0]
    assert other.meta["scene_seed"] != frames[0].meta["scene_seed"]
    assert not np.array_equal(other.depth, frames[0].depth)


def test_generate_frame_bad_input(registry: ObjectRegistry) -> None:
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="n_objects"):
        generate_frame(registry, rng, n_objects=(5, 2))
    with pytest.raises(ValueError, match="not in the registry"):
        generate_frame(registry, rng, object_ids=[1, 99])
    with pytest.raises(ValueError, match="elevation"):
        generate_frame(registry, rng, elevation_deg=(20, 90))
    with pytest.raises(ValueError, match="empty"):
        generate_frame(ObjectRegistry(), rng)


# ----------------------------------------------------------------------------------- depth noise


def test_depth_noise_sigma_grows_with_distance() -> None:
    cfg = DepthNoiseConfig(quantization_m=0.0, edge_drop_prob=0.0, holes_per_mpx=0.0)
    rng = np.random.default_rng(0)
    for z in (0.5, 1.0, 1.5):
        depth = np.full((200, 200), z, np.float32)
        noisy = add_depth_noise(depth, rng, config=cfg)
        err = (noisy - depth)[noisy > 0]
        assert abs(err.std() / kinect_axial_sigma(z) - 1) < 0.05
        assert abs(err.mean()) < 3e-4
    assert kinect_axial_sigma(1.5) > 2 * kinect_axial_sigma(0.5)


def test_depth_noise_quantises_and_drops_edges_grazing_and_holes() -> None:
    H, W = 240, 320
    depth = np.full((H, W), 1.0, np.float32)
    depth[:, W // 2 :] = 0.7  # a 30 cm step
    normals = np.zeros((H, W, 3), np.float32)
    normals[..., 2] = -1.0
    normals[:60] = [0.0, -0.995, -0.0998]  # nearly parallel to the rays: grazing
    noisy = add_depth_noise(depth, np.random.default_rng(1), normals, YCBV_K)
    valid = noisy > 0
    np.testing.assert_allclose(noisy[valid] * 1000, np.round(noisy[valid] * 1000), atol=1e-3)  # 1 mm steps
    step_band = valid[60:, W // 2 - 1 : W // 2 + 1]
    grazing = valid[:60]
    interior = valid[100:, 20 : W // 2 - 20]
    assert step_band.mean() < 0.6 and grazing.mean() < 0.4 and interior.mean() > 0.97
    assert interior.mean() < 1.0 or (~valid[60:]).sum() > step_band.size  # holes exist somewhere
    with pytest.raises(ValueError, match="normals"):
        add_depth_noise(depth, np.random.default_rng(1), normals[:10], YCBV_K)


# ----------------------------------------------------------------------------------- mask noise


def _two_blobs() -> np.ndarray:
    labels = np.zeros((120, 160), np.int32)
    labels[30:90, 20:80] = 3
    labels[30:90, 80:140] = 7  # touching neighbours
    return labels


def test_mask_erosion_dilation_and_bleeding() -> None:
    labels = _two_blobs()
    eroded = perturb_labels(labels, np.random.default_rng(0), MaskNoiseConfig(p_erode=1.0, p_dilate=0.0, p_bleed=0.0))
    for i in (3, 7):
        assert np.all(labels[eroded == i] == i) and (eroded == i).sum() < (labels == i).sum()
    grown = perturb_labels(labels, np.random.default_rng(0), MaskNoiseConfig(p_erode=0.0, p_dilate=1.0, p_bleed=0.0))
    assert (grown > 0).sum() > (labels > 0).sum()
    bled = perturb_labels(labels, np.random.default_rng(0), MaskNoiseConfig(p_erode=0.0, p_dilate=0.0, p_bleed=1.0))
    changed = bled != labels
    assert changed.any() and np.all(labels[changed] > 0)  # only into the neighbour, never the background
    again = perturb_labels(labels, np.random.default_rng(0), MaskNoiseConfig(p_erode=0.0, p_dilate=0.0, p_bleed=1.0))
    np.testing.assert_array_equal(bled, again)
    none = perturb_labels(labels, np.random.default_rng(0), MaskNoiseConfig(p_erode=0.0, p_dilate=0.0, p_bleed=0.0))
    np.testing.assert_array_equal(none, labels)


def test_mask_noise_bad_input() -> None:
    with pytest.raises(ValueError, match="sum to"):
        MaskNoiseConfig(p_erode=0.6, p_dilate=0.6)
    with pytest.raises(ValueError, match="integer"):
        perturb_labels(np.zeros((4, 4), np.float32), np.random.default_rng(0))


def test_box_registry_scene_without_ycbv_models() -> None:
    # Any registry works: three convex boxes and a thin-walled open box (concave) from trimesh primitives.
    outer = trimesh.creation.box((0.12, 0.12, 0.06))
    inner = trimesh.creation.box((0.1, 0.1, 0.06)).apply_translation([0, 0, 0.01])
    tray = outer.difference(inner)
    reg = ObjectRegistry()
    for i, ext in enumerate([(0.05, 0.07, 0.1), (0.04, 0.04, 0.04), (0.09, 0.03, 0.05)], start=1):
        reg.add(make_object_model(i, f"box{i}", trimesh.creation.box(ext), "box", n_points=512))
    reg.add(make_object_model(4, "tray", tray, "none", n_points=512))
    scene = settle_objects([reg[i] for i in reg], np.random.default_rng(2))
    assert len(scene.models) >= 3
    _check_resting(scene.models, scene.T_world_obj)
