"""BOP scene and results CSV round trips (exact, and as imprecise as real files: 6-decimal R, 1e-6 rotations,
duplicates and low scores), and the `spore generate` command."""

from __future__ import annotations

import json
import re
import shutil
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from test_ycbv_io import imprecise

from spore_core.datasets.bop_io import (
    BopFormatError,
    decode_depth,
    encode_depth,
    quantize_depth,
    read_bop_results_csv,
    read_bop_scene,
    write_bop_results_csv,
    write_bop_scene,
)
from spore_core.datasets.pose_files import MAX_ROTATION_DEVIATION
from spore_core.geometry import euler_xyz_to_matrix, make_pose, project_to_so3
from spore_core.objects.registry import ObjectRegistry, make_object_model
from spore_core.synthesis.scene_gen import generate_scene_frames
from spore_ros.tools.cli import main as spore_main


@pytest.fixture(scope="module")
def box_frames() -> list:
    reg = ObjectRegistry()
    for i, ext in enumerate([(0.05, 0.07, 0.1), (0.06, 0.04, 0.04), (0.09, 0.03, 0.05), (0.04, 0.04, 0.12)], 1):
        reg.add(make_object_model(i, f"box{i}", trimesh.creation.box(ext), "box", n_points=256))
    return generate_scene_frames(reg, np.random.default_rng(4), n_views=2, n_objects=(3, 4))


def test_scene_round_trip_is_exact(tmp_path: Path, box_frames: list) -> None:
    write_bop_scene(tmp_path / "000003", box_frames)
    back = read_bop_scene(tmp_path / "000003")
    assert len(back) == len(box_frames)
    for im_id, (a, b) in enumerate(zip(box_frames, back)):
        np.testing.assert_array_equal(b.depth, quantize_depth(a.depth, 0.1))
        assert np.max(np.abs(b.depth - a.depth)) <= 0.5e-4 + 1e-7  # 0.1 mm PNG step
        np.testing.assert_array_equal(b.labels, a.labels)
        np.testing.assert_array_equal(b.meta["labels_gt"], a.meta["labels_gt"])
        np.testing.assert_array_equal(b.object_ids, a.object_ids)
        np.testing.assert_allclose(b.gt_poses, a.gt_poses, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(b.visib_fract, a.visib_fract)
        np.testing.assert_array_equal(b.K, a.K)
        np.testing.assert_allclose(b.meta["T_cam_world"], a.meta["T_cam_world"], atol=1e-12)
        np.testing.assert_allclose(b.meta["plane_cam"], a.meta["plane_cam"], atol=1e-12)
        assert b.meta["scene_id"] == 3 and b.meta["im_id"] == im_id
    # written depth reads back to the same quantised values, so a second round trip changes nothing
    write_bop_scene(tmp_path / "again", back)
    for b, c in zip(back, read_bop_scene(tmp_path / "again")):
        np.testing.assert_array_equal(c.depth, b.depth)
    gt = json.loads((tmp_path / "000003" / "scene_gt.json").read_text())
    first = gt["0"][0]
    assert set(first) == {"cam_R_m2c", "cam_t_m2c", "obj_id"}
    np.testing.assert_allclose(first["cam_t_m2c"], box_frames[0].gt_poses[0, :3, 3] * 1000)  # millimetres
    png = cv2.imread(str(tmp_path / "000003" / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED)
    assert png.dtype == np.uint16


def test_labels_merged_from_mask_visib_without_labels_folder(tmp_path: Path, box_frames: list) -> None:
    write_bop_scene(tmp_path / "s", box_frames)
    shutil.rmtree(tmp_path / "s" / "labels")
    for a, b in zip(box_frames, read_bop_scene(tmp_path / "s")):
        np.testing.assert_array_equal(b.labels, a.meta["labels_gt"])


@settings(max_examples=25, deadline=None)
@given(depth=arrays(np.float32, (6, 7), elements=st.floats(0.0, 6.5, width=32)), scale=st.sampled_from([0.1, 1.0]))
def test_depth_quantisation_is_idempotent(depth: np.ndarray, scale: float) -> None:
    q = quantize_depth(depth, scale)
    np.testing.assert_array_equal(encode_depth(q, scale), encode_depth(depth, scale))
    np.testing.assert_array_equal(quantize_depth(q, scale), q)
    assert np.max(np.abs(q - depth)) <= scale / 2000 + 1e-6
    np.testing.assert_array_equal(decode_depth(encode_depth(q, scale), scale), q)


def test_depth_out_of_range_raises() -> None:
    with pytest.raises(ValueError, match="uint16"):
        encode_depth(np.full((2, 2), 7.0), 0.1)
    with pytest.raises(ValueError, match="depth_scale"):
        encode_depth(np.ones((2, 2)), 0.0)


def test_results_csv_round_trip_and_best_score(tmp_path: Path, box_frames: list) -> None:
    rng = np.random.default_rng(0)
    poses = [
        make_pose(
            euler_xyz_to_matrix(rng.uniform(-3, 3, (len(f.object_ids), 3))),
            rng.uniform(-0.3, 1.2, (len(f.object_ids), 3)),
        )
        for f in box_frames
    ]
    path = tmp_path / "res.csv"
    n = write_bop_results_csv(path, list(zip(box_frames, poses)), scene_id=5, method_time=0.25)
    assert n == sum(len(f.object_ids) for f in box_frames)
    assert path.read_text().splitlines()[0] == "scene_id,im_id,obj_id,score,R,t,time"
    # a second, lower-scored and a higher-scored duplicate of one object, appended to the file
    dup_low, dup_high = np.eye(4), make_pose(np.eye(3), np.array([0.1, 0.2, 0.9]))
    oid = int(box_frames[0].object_ids[0])
    write_bop_results_csv(path, [(0, [oid], dup_low[None], [0.5])], scene_id=5, append=True)
    write_bop_results_csv(path, [(1, box_frames[1].object_ids, poses[1])], scene_id=6, append=True)
    res = read_bop_results_csv(path)
    assert set(res) == {(5, 0), (5, 1), (6, 1)}
    for im_id, (f, P) in enumerate(zip(box_frames, poses)):
        for obj_id, T in zip(f.object_ids, P):
            np.testing.assert_allclose(res[(5, im_id)].poses[int(obj_id)], T, rtol=0, atol=1e-12)
    assert res[(5, 0)].duplicates == 1 and res[(5, 0)].scores[oid] == 1.0
    write_bop_results_csv(path, [(0, [oid], dup_high[None], [2.0])], scene_id=5, append=True)
    np.testing.assert_allclose(read_bop_results_csv(path)[(5, 0)].poses[oid], dup_high, atol=1e-12)
    # with a minimum score above the low duplicate and below the rest, the best one is the same
    best = read_bop_results_csv(path, min_score=1.5)[(5, 0)]
    assert list(best.poses) == [oid] and best.below_min_score == len(box_frames[0].object_ids) + 1
    # init poses from the CSV go into the frames
    write_bop_scene(tmp_path / "000005", box_frames)
    frames = read_bop_scene(tmp_path / "000005", init_results=read_bop_results_csv(path))
    np.testing.assert_allclose(frames[1].init_poses, poses[1], atol=1e-12)


def test_six_decimal_csv_and_imprecise_scene_gt_are_projected(tmp_path: Path, box_frames: list) -> None:
    rng = np.random.default_rng(1)
    gts = [imprecise(f.gt_poses, rng) for f in box_frames]
    frames = [replace(f, gt_poses=G) for f, G in zip(box_frames, gts)]  # the module's frames stay exact
    path = tmp_path / "res.csv"
    write_bop_results_csv(
        path, [(i, f.object_ids, P) for i, (f, P) in enumerate(zip(frames, gts))], scene_id=2, decimals=6
    )
    first_R = path.read_text().splitlines()[1].split(",")[4].split()
    assert all(len(x.split(".")[1]) == 6 for x in first_R)  # as real results files print R
    res = read_bop_results_csv(path)
    for im_id, (f, P) in enumerate(zip(frames, gts)):
        est = res[(2, im_id)]
        for obj_id, T in zip(f.object_ids, P):
            R = est.poses[int(obj_id)][:3, :3]
            np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-14)
            # 6 decimals of R (and of t in mm): the nearest rotation of what the file says
            np.testing.assert_allclose(R, project_to_so3(T[:3, :3])[0], atol=1e-6)
            np.testing.assert_allclose(est.poses[int(obj_id)][:3, 3], T[:3, 3], atol=1e-9)
        assert 1e-7 < est.deviation < 1e-5
    # scene_gt.json with 1e-6 imprecise rotations reads back projected, the deviation in the frame's meta
    write_bop_scene(tmp_path / "000002", frames)
    for f, b in zip(frames, read_bop_scene(tmp_path / "000002")):
        np.testing.assert_allclose(b.gt_poses[:, :3, :3], project_to_so3(f.gt_poses[:, :3, :3])[0], atol=1e-15)
        assert 1e-7 < b.meta["rotation_deviation"] < 2e-6
    # a row whose R is no rotation names the line and the object
    lines = path.read_text().splitlines()
    cells = lines[2].split(",")
    cells[4] = " ".join(["1.1", "0", "0", "0", "1", "0", "0", "0", "1"])
    lines[2] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")
    est = read_bop_results_csv(path)[(2, int(cells[1]))]  # dropped and counted, naming the line and the object
    assert int(cells[2]) not in est.poses and est.rejected == 1
    assert re.search(rf"res.csv:3: scene 2 image \d+ object {cells[2]}: not a rotation", est.first_rejected)
    assert MAX_ROTATION_DEVIATION == 1e-3


def test_malformed_inputs_raise(tmp_path: Path) -> None:
    bad = tmp_path / "bad.csv"
    bad.write_text("scene_id,im_id,obj_id\n1,2,3\n")
    with pytest.raises(BopFormatError, match="header"):
        read_bop_results_csv(bad)
    bad.write_text("scene_id,im_id,obj_id,score,R,t,time\n1,2,3,1.0,1 0 0,0 0 0,-1\n")
    with pytest.raises(BopFormatError, match="9"):
        read_bop_results_csv(bad)
    with pytest.raises(BopFormatError, match="scene_camera.json"):
        read_bop_scene(tmp_path)
    with pytest.raises(ValueError, match="poses must be"):
        write_bop_results_csv(bad, [(0, [1, 2], np.eye(4)[None])], scene_id=0)


@pytest.mark.slow
def test_generate_command_writes_two_scenes(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "gen"
    rc = spore_main(["generate", "--out", str(out), "--scenes", "2", "--seed", "3", "--frames-per-scene", "2"])
    assert rc == 0
    assert "wrote 2 scene(s), 4 frame(s)" in capsys.readouterr().out
    init = read_bop_results_csv(out / "init_posecnn-like.csv")
    assert set(init) == {(0, 0), (0, 1), (1, 0), (1, 1)}
    for scene_id in (0, 1):
        frames = read_bop_scene(out / f"{scene_id:06d}", init_results=init)
        assert len(frames) == 2
        for f in frames:
            assert 1 <= len(f.object_ids) <= 8 and f.depth.max() > 0.3
            err = np.linalg.norm(f.init_poses[:, :3, 3] - f.gt_poses[:, :3, 3], axis=-1)
            assert np.all(err > 0) and np.all(err < 0.5)
    # same seed -> identical files
    again = tmp_path / "gen2"
    spore_main(["generate", "--out", str(again), "--scenes", "2", "--seed", "3", "--frames-per-scene", "2"])
    assert (again / "init_posecnn-like.csv").read_text() == (out / "init_posecnn-like.csv").read_text()
    for name in ("depth/000001.png", "labels/000000.png", "scene_gt.json"):
        assert (again / "000001" / name).read_bytes() == (out / "000001" / name).read_bytes()
