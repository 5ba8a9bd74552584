"""Ray-cast rendering: depth at known poses, normals, crop windows, z-buffer and the table plane."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from spore_core.frame import YCBV_K, YCBV_SIZE
from spore_core.geometry import euler_xyz_to_matrix, make_pose
from spore_core.objects.registry import make_object_model
from spore_core.scene.render import ObjectRaycaster, project_bbox, raycaster_for, render_scene

BOX = make_object_model(1, "box", trimesh.creation.box((0.1, 0.06, 0.04)), "box", n_points=256)
CYL = make_object_model(2, "cyl", trimesh.creation.cylinder(radius=0.03, height=0.1, sections=48), "none", n_points=256)


def _pixel_of(p: np.ndarray) -> tuple[int, int]:
    u = YCBV_K[0, 0] * p[0] / p[2] + YCBV_K[0, 2]
    v = YCBV_K[1, 1] * p[1] / p[2] + YCBV_K[1, 2]
    return int(round(v)), int(round(u))


@settings(max_examples=20, deadline=None)
@given(
    z=st.floats(0.4, 1.5),
    x=st.floats(-0.1, 0.1),
    y=st.floats(-0.08, 0.08),
    yaw=st.floats(-np.pi, np.pi),
)
def test_box_depth_at_centre_pixel(z: float, x: float, y: float, yaw: float) -> None:
    # Box face of half-thickness 0.02 facing the camera: the centre pixel sees z - 0.02 (yaw about the
    # optical axis keeps that face fronto-parallel).
    T = make_pose(euler_xyz_to_matrix(np.array([0.0, 0.0, yaw])), np.array([x, y, z]))
    v, u = _pixel_of(T[:3, 3])
    depth, normals = raycaster_for(BOX).cast(T[None], YCBV_K, (v - 2, v + 3, u - 2, u + 3), YCBV_SIZE)
    assert depth.shape == (1, 5, 5) and normals.shape == (1, 5, 5, 3)
    assert abs(depth[0, 2, 2] - (z - 0.02)) < 1e-3
    np.testing.assert_allclose(normals[0, 2, 2], [0, 0, -1], atol=1e-5)


def test_normals_face_camera_and_are_unit() -> None:
    T = make_pose(euler_xyz_to_matrix(np.array([0.5, -0.7, 0.3])), np.array([0.02, -0.01, 0.7]))
    win = project_bbox(CYL, T, YCBV_K, YCBV_SIZE, margin_px=3)
    depth, normals = ObjectRaycaster(CYL).cast(T, YCBV_K, win, YCBV_SIZE)
    hit = depth[0] > 0
    assert hit.sum() > 500
    v0, v1, u0, u1 = win
    vv, uu = np.mgrid[v0:v1, u0:u1]
    rays = np.stack([(uu - YCBV_K[0, 2]) / YCBV_K[0, 0], (vv - YCBV_K[1, 2]) / YCBV_K[1, 1], np.ones_like(uu)], -1)
    n = normals[0][hit]
    np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1.0, atol=1e-4)
    assert np.all(np.einsum("ni,ni->n", n, rays[hit]) <= 1e-6)
    assert np.all(normals[0][~hit] == 0)


def test_crop_window_equals_full_render_region_and_batch() -> None:
    poses = np.stack(
        [
            make_pose(euler_xyz_to_matrix(np.array([0.3 * i, 0.2, -0.4 * i])), np.array([0.01 * i, 0.0, 0.6 + 0.1 * i]))
            for i in range(3)
        ]
    )
    rc = raycaster_for(BOX)
    full_d, full_n = rc.cast(poses, YCBV_K, None, YCBV_SIZE)
    win = (150, 330, 200, 430)
    crop_d, crop_n = rc.cast(poses, YCBV_K, win, YCBV_SIZE)
    np.testing.assert_array_equal(crop_d, full_d[:, 150:330, 200:430])
    np.testing.assert_array_equal(crop_n, full_n[:, 150:330, 200:430])
    for i in range(3):  # batched poses render as they would one by one
        single, _ = rc.cast(poses[i], YCBV_K, win, YCBV_SIZE)
        np.testing.assert_array_equal(single[0], crop_d[i])
    # the projected bbox window contains every hit pixel
    for i in range(3):
        v0, v1, u0, u1 = project_bbox(BOX, poses[i], YCBV_K, YCBV_SIZE, margin_px=0)
        mask = np.zeros(YCBV_SIZE, bool)
        mask[v0:v1, u0:u1] = True
        assert not np.any((full_d[i] > 0) & ~mask)


def test_render_scene_zbuffer_plane_and_visibility() -> None:
    # Camera looking straight down at a table 1 m away; the cylinder stands on it, the box floats in front.
    plane = np.array([0.0, 0.0, -1.0, 1.0])  # z = 1, normal towards the camera
    T_cyl = make_pose(np.eye(3), np.array([0.0, 0.0, 0.95]))
    T_box = make_pose(np.eye(3), np.array([0.03, 0.0, 0.8]))
    r = render_scene([CYL, BOX], np.stack([T_cyl, T_box]), YCBV_K, YCBV_SIZE, plane=plane, plane_extent=0.25)
    assert r.labels.dtype == np.int32 and r.depth.dtype == np.float32
    v, u = _pixel_of(np.array([-0.2, 0.12, 1.0]))  # bare table
    assert r.labels[v, u] == 0 and abs(r.depth[v, u] - 1.0) < 1e-4
    np.testing.assert_allclose(r.normals[v, u], [0, 0, -1], atol=1e-6)
    assert r.depth[0, 0] == 0  # beyond the finite table: nothing
    v, u = _pixel_of(np.array([0.03, 0.0, 0.78]))
    assert r.labels[v, u] == BOX.id and abs(r.depth[v, u] - 0.78) < 1e-3
    v, u = _pixel_of(np.array([-0.025, 0.0, 0.9]))
    assert r.labels[v, u] == CYL.id and abs(r.depth[v, u] - 0.9) < 1e-3
    assert r.visible_px[1] == r.full_px[1]  # nothing in front of the box
    assert 0 < r.visible_px[0] < r.full_px[0]  # the box hides part of the cylinder
    assert np.all((r.visib_fract > 0) & (r.visib_fract <= 1))
    assert np.sum(r.labels == CYL.id) == r.visible_px[0]
    # depth only (what rendered tracking masks use): the same depth, labels and pixel counts, no object normals
    d = render_scene(
        [CYL, BOX], np.stack([T_cyl, T_box]), YCBV_K, YCBV_SIZE, plane=plane, plane_extent=0.25, with_normals=False
    )
    np.testing.assert_array_equal(d.depth, r.depth)
    np.testing.assert_array_equal(d.labels, r.labels)
    np.testing.assert_array_equal(d.full_px, r.full_px)
    assert not d.normals[d.labels > 0].any() and np.array_equal(d.normals[d.labels == 0], r.normals[r.labels == 0])


def test_bad_input_raises() -> None:
    rc = raycaster_for(BOX)
    with pytest.raises(ValueError, match="T_cam_obj"):
        rc.cast(np.eye(3), YCBV_K, None, YCBV_SIZE)
    with pytest.raises(ValueError, match="K must be"):
        rc.cast(np.eye(4), np.eye(4), None, YCBV_SIZE)
    with pytest.raises(ValueError, match="window"):
        rc.cast(np.eye(4), YCBV_K, (0, 500, 0, 10), YCBV_SIZE)
    with pytest.raises(ValueError, match="poses"):
        render_scene([BOX], np.eye(4)[None].repeat(2, 0), YCBV_K, YCBV_SIZE)


@settings(max_examples=60, deadline=None)
@given(
    fx=st.floats(50.0, 2000.0),
    fy=st.floats(50.0, 2000.0),
    cx=st.floats(-50.0, 700.0),
    cy=st.floats(-50.0, 500.0),
    v0=st.integers(0, 60),
    h=st.integers(0, 70),
    u0=st.integers(0, 80),
    w=st.integers(0, 90),
    stride=st.integers(1, 4),
)
def test_camera_rays_are_the_back_projected_pixel_grid_bit_for_bit(fx, fy, cx, cy, v0, h, u0, w, stride):
    """The rays every renderer casts: exactly backproject_pixels of the window's (strided) pixel grid at z = 1."""
    from spore_core.frame import backproject_pixels
    from spore_core.scene.render import camera_rays

    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    uu, vv = np.meshgrid(
        np.arange(u0, u0 + w, stride, dtype=np.float64), np.arange(v0, v0 + h, stride, dtype=np.float64)
    )
    rays = camera_rays(K, (v0, v0 + h, u0, u0 + w), stride)
    assert rays.shape == uu.shape + (3,)
    np.testing.assert_array_equal(rays, backproject_pixels(uu, vv, np.ones_like(uu), K))


@settings(max_examples=60, deadline=None)
@given(
    rx=st.floats(-3.2, 3.2),
    ry=st.floats(-3.2, 3.2),
    rz=st.floats(-3.2, 3.2),
    x=st.floats(-0.6, 0.6),
    y=st.floats(-0.5, 0.5),
    z=st.floats(-0.2, 1.5),
    margin=st.integers(0, 5),
)
def test_project_bbox_covers_every_projected_vertex_inside_the_image(rx, ry, rz, x, y, z, margin):
    """The window holds the projection of every mesh vertex that lies in front of the camera and inside the image
    (the whole image when the box reaches behind the camera), clipped to the image."""
    T = make_pose(euler_xyz_to_matrix(np.array([rx, ry, rz])), np.array([x, y, z]))
    v0, v1, u0, u1 = project_bbox(BOX, T, YCBV_K, YCBV_SIZE, margin_px=margin)
    H, W = YCBV_SIZE
    assert 0 <= v0 <= v1 <= H and 0 <= u0 <= u1 <= W
    p = BOX.mesh.vertices @ T[:3, :3].T + T[:3, 3]
    front = p[:, 2] > 1e-3
    u = YCBV_K[0, 0] * p[front, 0] / p[front, 2] + YCBV_K[0, 2]
    v = YCBV_K[1, 1] * p[front, 1] / p[front, 2] + YCBV_K[1, 2]
    inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
    assert np.all((u[inside] >= u0) & (u[inside] < u1) & (v[inside] >= v0) & (v[inside] < v1))


@settings(max_examples=30, deadline=None)
@given(
    rx=st.floats(-3.2, 3.2),
    ry=st.floats(-3.2, 3.2),
    rz=st.floats(-3.2, 3.2),
    x=st.floats(-0.15, 0.15),
    y=st.floats(-0.1, 0.1),
    z=st.floats(0.4, 1.2),
    stride=st.integers(2, 4),
)
def test_strided_scene_render_casts_each_window_grid_and_z_buffers_the_blocks(rx, ry, rz, x, y, z, stride):
    """``render_scene(stride=s)``: an object alone is exactly the full render at the pixels (v0 + s i, u0 + s j)
    of its window (the rays the ICP's visible source casts), every pixel of the s x s block below and right of
    one taking its value; two objects take, per pixel, the nearer of their own strided renders."""
    R = euler_xyz_to_matrix(np.array([rx, ry, rz]))
    poses = np.stack([make_pose(R, np.array([x, y, z])), make_pose(R.T, np.array([x + 0.04, y - 0.02, z + 0.05]))])
    _H, _W = YCBV_SIZE
    alone = []
    for model, T in zip((BOX, CYL), poses):
        full = render_scene([model], T[None], YCBV_K, YCBV_SIZE, with_normals=False)
        coarse = render_scene([model], T[None], YCBV_K, YCBV_SIZE, with_normals=False, stride=stride)
        v0, v1, u0, u1 = project_bbox(model, T, YCBV_K, YCBV_SIZE)
        grid = (slice(v0, v1, stride), slice(u0, u1, stride))
        np.testing.assert_array_equal(coarse.depth[grid], full.depth[grid])
        block = np.repeat(np.repeat(coarse.depth[grid], stride, 0), stride, 1)[: v1 - v0, : u1 - u0]
        np.testing.assert_array_equal(coarse.depth[v0:v1, u0:u1], block)
        assert not coarse.depth[:v0].any() and not coarse.depth[:, :u0].any()
        alone.append(coarse.depth)
    both = render_scene([BOX, CYL], poses, YCBV_K, YCBV_SIZE, with_normals=False, stride=stride)
    a, b = alone
    near = np.where((a > 0) & ((b == 0) | (a <= b)), a, b)
    np.testing.assert_array_equal(both.depth, near)
    np.testing.assert_array_equal(both.labels, np.where(near == 0, 0, np.where(near == a, BOX.id, CYL.id)))
    with pytest.raises(ValueError, match="stride"):
        render_scene([BOX], poses[:1], YCBV_K, YCBV_SIZE, stride=stride)  # strided casts have no normals


def test_repeated_depth_cast_is_kept_read_only_and_equal_to_a_fresh_cast() -> None:
    """A tracked frame's masks and the ICP's visible sources cast the same pose: the second call returns the kept
    cast (the same read-only array); another pose, window or stride is cast anew; a new caster agrees."""
    from spore_core.scene.render import RECENT_CASTS

    rc = ObjectRaycaster(CYL)
    T = make_pose(euler_xyz_to_matrix(np.array([0.4, -0.3, 0.2])), np.array([0.01, 0.02, 0.7]))
    win = project_bbox(CYL, T, YCBV_K, YCBV_SIZE)
    a = rc.cast_depth(T, YCBV_K, win, YCBV_SIZE, 2)
    assert (a > 0).sum() > 100 and not a.flags.writeable
    assert rc.cast_depth(T.copy(), YCBV_K.copy(), win, YCBV_SIZE, 2) is a
    T2 = T.copy()
    T2[0, 3] += 1e-3
    b = rc.cast_depth(T2, YCBV_K, win, YCBV_SIZE, 2)
    assert b is not a and not np.array_equal(a, b)
    assert rc.cast_depth(T, YCBV_K, win, YCBV_SIZE, 1) is not a
    np.testing.assert_array_equal(ObjectRaycaster(CYL).cast_depth(T, YCBV_K, win, YCBV_SIZE, 2), a)
    for _ in range(RECENT_CASTS):  # pushed out by as many other casts as are kept
        T2[1, 3] += 1e-3
        rc.cast_depth(T2, YCBV_K, win, YCBV_SIZE, 2)
    c = rc.cast_depth(T, YCBV_K, win, YCBV_SIZE, 2)
    assert c is not a and np.array_equal(c, a)
