"""Converters to MCAP: tiny YCB-Video and BOP folders written from generated frames (rotations as imprecise as
in real files), converted, read back and replayed; inits from PoseCNN files, a results CSV or seeded
perturbation; missing (kept as clutter, skipped or refused) and low-score detections; resume; bad input."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from test_ycbv_io import orthonormality_error

from spore_core.datasets.bop_io import read_bop_scene, write_bop_results_csv, write_bop_scene
from spore_core.datasets.ycbv_io import LABEL_SUFFIX, META_SUFFIX, write_posecnn_result, write_ycbv_frame
from spore_core.frame import CLUTTER_LABEL_BASE, Frame
from spore_core.geometry import matrix_to_quaternion, project_to_so3, quaternion_to_matrix
from spore_ros.tools.bag_io import BAG_TOPICS, bag_frame_to_frame, iter_messages, read_frames, read_metadata
from spore_ros.tools.bop_convert import convert_bop
from spore_ros.tools.cli import main
from spore_ros.tools.convert_frames import FRAME_PERIOD_NS, choose_depth_encoding
from spore_ros.tools.convert_init import perturbed_init
from spore_ros.tools.convert_manifest import MANIFEST
from spore_ros.tools.convert_report import ConvertError
from spore_ros.tools.ycbv_convert import convert_ycbv

ATOL = 1e-9


def so3(T: np.ndarray) -> np.ndarray:
    """(M, 4, 4) poses as a reader makes of them when a file holds their matrices: rotations projected."""
    T = np.array(T, dtype=np.float64, copy=True)
    T[:, :3, :3] = project_to_so3(T[:, :3, :3])[0]
    return T


def via_quaternion(T: np.ndarray) -> np.ndarray:
    """(M, 4, 4) poses as a reader makes of them when a file (PoseCNN) holds their quaternions."""
    T = np.array(T, dtype=np.float64, copy=True)
    T[:, :3, :3] = quaternion_to_matrix(matrix_to_quaternion(T[:, :3, :3]))
    return T


def _ycbv_folder(root: Path, frames: list[Frame], posecnn: bool = True) -> tuple[Path, Path]:
    """data/0001/00000{1,2}, data/0002/000001 and a PoseCNN results folder holding each frame's init poses."""
    where = [("0001", "000001"), ("0001", "000002"), ("0002", "000001")]
    for (seq, name), f in zip(where, frames):
        write_ycbv_frame(root / "data" / seq, name, f)
        if posecnn:
            write_posecnn_result(root / "posecnn" / seq / f"{name}.mat", f.object_ids, f.init_poses)
    return root / "data", root / "posecnn"


def _bag_frames(path: Path) -> list[Frame]:
    return [bag_frame_to_frame(bf) for bf in read_frames(path)]


def test_ycbv_posecnn_round_trip_and_resume(ycbv_frames: list[Frame], registry, tmp_path: Path) -> None:
    data, posecnn = _ycbv_folder(tmp_path, ycbv_frames)
    rep = convert_ycbv(data, tmp_path / "out", registry=registry, posecnn_dir=posecnn, progress=False)
    assert [(s.name, s.frames) for s in rep.scenes] == [("0001", 2), ("0002", 1)]
    ref_frames = {"0001": ycbv_frames[:2], "0002": ycbv_frames[2:]}
    for scene, src in ref_frames.items():
        bag = tmp_path / "out" / f"{scene}.mcap"
        back = _bag_frames(bag)
        assert len(back) == len(src)
        for f, b in zip(src, back):
            depth_png = np.round(f.depth.astype(np.float64) * 10000.0)  # the dataset's 0.1 mm steps
            np.testing.assert_array_equal(b.depth, (depth_png / 10000.0).astype(np.float32))
            np.testing.assert_array_equal(b.labels, f.labels)
            np.testing.assert_array_equal(b.object_ids, f.object_ids)
            np.testing.assert_array_equal(b.K, f.K)
            np.testing.assert_allclose(b.gt_poses, so3(f.gt_poses), rtol=0, atol=ATOL)
            np.testing.assert_allclose(b.init_poses, via_quaternion(f.init_poses), rtol=0, atol=ATOL)
            assert orthonormality_error(b.gt_poses).max() < 1e-12 < orthonormality_error(f.gt_poses).min()
        meta = read_metadata(bag)
        info = meta["spore.bag"][0]
        assert info["dataset"] == "ycbv" and info["scene"] == scene and info["init_kind"] == "posecnn"
        assert info["depth_encoding"] == "32FC1" and int(info["frames"]) == len(src)
        assert json.loads(info["frame_names"])[0] == f"{scene}/000001"
        assert [m["scene_id"] for m in meta["spore.frame"]] == [scene] * len(src)
        tf = list(iter_messages(bag, [BAG_TOPICS["tf_static"]]))
        assert len(tf) == 1 and tf[0].msg.transforms[0].child_frame_id == ycbv_frames[0].frame_id
    manifest = json.loads((tmp_path / "out" / MANIFEST).read_text())
    assert sorted(manifest["scenes"]) == ["0001", "0002"]
    # the largest rotation deviation from SO(3), per scene and overall (the meta files' 1e-6 imprecision)
    devs = [manifest["scenes"][k]["rotation_deviation"] for k in ("0001", "0002")]
    assert all(1e-7 < d < 2e-6 for d in devs) and manifest["rotation_deviation"] == max(devs)
    assert manifest["rotation_tolerance"] == 1e-3 and rep.rotation_deviation == max(devs)
    assert float(info["rotation_deviation"]) == devs[1]
    # resume: complete scenes are left alone; a scene whose bag vanished is converted again
    mtime = (tmp_path / "out" / "0001.mcap").stat().st_mtime_ns
    (tmp_path / "out" / "0002.mcap").unlink()
    rep2 = convert_ycbv(data, tmp_path / "out", registry=registry, posecnn_dir=posecnn, progress=False)
    assert [s.resumed for s in rep2.scenes] == [True, False]
    assert (tmp_path / "out" / "0001.mcap").stat().st_mtime_ns == mtime
    assert rep2.frames == 3 and len(_bag_frames(tmp_path / "out" / "0002.mcap")) == 1
    # other options (seeded perturbation instead of PoseCNN) invalidate the finished scenes
    rep3 = convert_ycbv(data, tmp_path / "out", registry=registry, seed=4, progress=False)
    assert rep3.resumed == 0
    assert read_metadata(tmp_path / "out" / "0001.mcap")["spore.bag"][0]["init_seed"] == "4"


def test_perturbed_init_is_seeded_and_recorded(ycbv_frames: list[Frame], registry, tmp_path: Path) -> None:
    data, _ = _ycbv_folder(tmp_path, ycbv_frames[:2], posecnn=False)
    convert_ycbv(data, tmp_path / "a", registry=registry, seed=7, progress=False)
    convert_ycbv(data, tmp_path / "b", registry=registry, seed=7, progress=False)
    convert_ycbv(data, tmp_path / "c", registry=registry, seed=8, progress=False)
    a, b, c = (_bag_frames(tmp_path / d / "0001.mcap") for d in "abc")
    info = read_metadata(tmp_path / "a" / "0001.mcap")["spore.bag"][0]
    assert info["init_kind"] == "perturbed" and info["init_seed"] == "7" and "seed 7" in info["init_source"]
    for k, (fa, fb, fc) in enumerate(zip(a, b, c)):
        np.testing.assert_array_equal(fa.init_poses, fb.init_poses)
        assert np.abs(fa.init_poses - fc.init_poses).max() > 1e-4
        assert np.abs(fa.init_poses - fa.gt_poses).max() > 1e-4
        expect = perturbed_init(fa, [registry[int(i)] for i in fa.object_ids], 7, "0001", k)
        np.testing.assert_allclose(fa.init_poses, expect, rtol=0, atol=ATOL)


def test_bop_results_csv_and_mask_fallback(ycbv_frames: list[Frame], registry, tmp_path: Path) -> None:
    split = tmp_path / "test"
    write_bop_scene(split / "000048", ycbv_frames[:2])
    write_bop_scene(split / "000049", ycbv_frames[2:])
    csv = tmp_path / "init.csv"
    write_bop_results_csv(csv, [(i, f.object_ids, f.init_poses) for i, f in enumerate(ycbv_frames[:2])], 48)
    write_bop_results_csv(csv, [(0, ycbv_frames[2].object_ids, ycbv_frames[2].init_poses)], 49, append=True)
    rep = convert_bop(split, tmp_path / "out", registry=registry, results_csv=csv, progress=False)
    assert [(s.name, s.frames) for s in rep.scenes] == [("000048", 2), ("000049", 1)]
    for scene in ("000048", "000049"):
        src = read_bop_scene(split / scene)
        back = _bag_frames(tmp_path / "out" / f"{scene}.mcap")
        for f, b, g in zip(src, back, ycbv_frames if scene == "000048" else ycbv_frames[2:]):
            np.testing.assert_array_equal(b.depth, f.depth)  # the BOP PNG at depth_scale 0.1 mm, exactly
            np.testing.assert_array_equal(b.labels, f.labels)
            np.testing.assert_array_equal(b.K, g.K)
            np.testing.assert_allclose(b.gt_poses, so3(g.gt_poses), rtol=0, atol=ATOL)
            np.testing.assert_allclose(b.init_poses, so3(g.init_poses), rtol=0, atol=1e-7)  # CSV: mm in text
        assert read_metadata(tmp_path / "out" / f"{scene}.mcap")["spore.bag"][0]["init_kind"] == "csv"
    # a BOP scene with only full masks: nearer objects win where the masks overlap
    scene = split / "000048"
    shutil.rmtree(scene / "labels")
    shutil.rmtree(scene / "mask_visib")
    (scene / "mask").mkdir()
    full = np.zeros(ycbv_frames[0].size, np.uint8)
    full[10:30, 10:40] = 255
    gt = json.loads((scene / "scene_gt.json").read_text())
    for im in ("0", "1"):
        for inst in range(len(gt[im])):
            cv2.imwrite(str(scene / "mask" / f"{int(im):06d}_{inst:06d}.png"), full)
    rep = convert_bop(scene, tmp_path / "out_full", registry=registry, progress=False, seed=1)
    back = _bag_frames(tmp_path / "out_full" / "000048.mcap")
    nearest = min(gt["0"], key=lambda e: e["cam_t_m2c"][2])["obj_id"]
    assert np.all(back[0].labels[10:30, 10:40] == nearest) and np.all(back[0].labels[:10] == 0)
    # objects hidden behind the nearest one have no pixel left: dropped from the frame and counted
    assert rep.scenes[0].dropped_objects == sum(len(gt[im]) - 1 for im in ("0", "1"))
    # a full mask of another size than its depth image (read through the bounded PNG reader) names its file
    cv2.imwrite(str(scene / "mask" / "000001_000000.png"), full[:-1])
    with pytest.raises(ConvertError, match=r"000001_000000.png: mask of \d+ x \d+ pixels"):
        convert_bop(scene, tmp_path / "out_small", registry=registry, progress=False, seed=1)


def test_bad_frames_raise_or_are_skipped(ycbv_frames: list[Frame], registry, tmp_path: Path) -> None:
    data, posecnn = _ycbv_folder(tmp_path, ycbv_frames)
    bad = data / "0001" / f"000002{LABEL_SUFFIX}"
    lab = cv2.imread(str(bad), -1)
    lab[0, :5] = 99  # an id the registry does not know
    cv2.imwrite(str(bad), lab)
    with pytest.raises(ConvertError, match=r"000002-meta.mat: unknown object ids \[99\]"):
        convert_ycbv(data, tmp_path / "out", registry=registry, posecnn_dir=posecnn, progress=False)
    rep = convert_ycbv(data, tmp_path / "out", registry=registry, posecnn_dir=posecnn, skip_bad=True, progress=False)
    assert rep.frames == 2 and rep.skipped == 1 and "unknown object ids [99]" in rep.scenes[0].skipped[0]
    assert len(_bag_frames(tmp_path / "out" / "0001.mcap")) == 1
    # a meta file without poses, and a missing PoseCNN result, name their files
    import scipy.io

    meta = data / "0002" / f"000001{META_SUFFIX}"
    m = {k: v for k, v in scipy.io.loadmat(str(meta)).items() if not k.startswith("__") and k != "poses"}
    scipy.io.savemat(str(meta), m)
    with pytest.raises(ConvertError, match="0002/000001-meta.mat: no 'poses' entry"):
        convert_ycbv(data / "0002", tmp_path / "o2", registry=registry, progress=False)
    (posecnn / "0001" / "000001.mat").unlink()
    with pytest.raises(ConvertError, match="0001/000001-meta.mat: no PoseCNN result .*0001/000001.mat"):
        convert_ycbv(data, tmp_path / "o3", registry=registry, posecnn_dir=posecnn, progress=False)
    lab = ycbv_frames[2].labels.astype(np.uint8)
    lab[-1, -3:] = 17 if 17 not in ycbv_frames[2].object_ids else 18  # a known id without a pose in meta.mat
    write_ycbv_frame(data / "0003", "000001", ycbv_frames[2])
    cv2.imwrite(str(data / "0003" / f"000001{LABEL_SUFFIX}"), lab)
    with pytest.raises(ConvertError, match="0003/000001-meta.mat: label image holds object ids .* no ground-truth"):
        convert_ycbv(data / "0003", tmp_path / "o6", registry=registry, progress=False)
    with pytest.raises(ConvertError, match="no such folder"):
        convert_ycbv(tmp_path / "nope", tmp_path / "o4", registry=registry, progress=False)
    with pytest.raises(ConvertError, match="neither a BOP scene folder"):
        convert_bop(tmp_path / "data", tmp_path / "o5", registry=registry, progress=False)


def test_bop_reader_selects_images(ycbv_frames: list[Frame], tmp_path: Path) -> None:
    write_bop_scene(tmp_path / "000003", ycbv_frames)
    (f,) = read_bop_scene(tmp_path / "000003", im_ids=[2])
    assert f.meta["im_id"] == 2
    np.testing.assert_array_equal(f.object_ids, ycbv_frames[2].object_ids)
    with pytest.raises(ValueError, match=r"has no image ids \[7\]"):
        read_bop_scene(tmp_path / "000003", im_ids=[1, 7])


def test_depth_encoding_choice(ycbv_frames: list[Frame]) -> None:
    f = ycbv_frames[0]
    mm = Frame(
        depth=(np.round(f.depth * 1000.0) / 1000.0).astype(np.float32),
        K=f.K,
        labels=f.labels,
        object_ids=f.object_ids,
        init_poses=f.init_poses,
    )
    assert choose_depth_encoding([mm]) == "16UC1"
    sub = Frame(
        depth=(mm.depth + np.float32(0.0004)) * (mm.depth > 0),
        K=f.K,
        labels=f.labels,
        object_ids=f.object_ids,
        init_poses=f.init_poses,
    )
    assert choose_depth_encoding([mm, sub]) == "32FC1"


def test_cli_convert_then_replay(
    ycbv_frames: list[Frame], registry, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    data, posecnn = _ycbv_folder(tmp_path, ycbv_frames[:1])
    assert (
        main(
            ["convert", "ycbv", str(data), "--out", str(tmp_path / "bags"), "--posecnn", str(posecnn), "--no-progress"]
        )
        == 0
    )
    assert "1 frames in 1 bag(s)" in capsys.readouterr().out
    assert (
        main(
            ["convert", "ycbv", str(data), "--out", str(tmp_path / "bags"), "--posecnn", str(posecnn), "--no-progress"]
        )
        == 0
    )
    assert "(1 already done)" in capsys.readouterr().out
    assert main(["convert", "bop", str(data), "--out", str(tmp_path / "x"), "--posecnn", str(posecnn)]) == 2
    out = tmp_path / "replayed.mcap"
    assert main(["replay", str(tmp_path / "bags" / "0001.mcap"), "--out", str(out), "--backend", "init"]) == 0
    refined = [m.msg for m in iter_messages(out, ["/refined_poses"])]
    assert len(refined) == 1
    from msg_bridge.poses import pose_array_to_matrices

    np.testing.assert_allclose(
        pose_array_to_matrices(refined[0]), via_quaternion(ycbv_frames[0].init_poses), rtol=0, atol=ATOL
    )
    # replay with the models from a folder (as with a real download) instead of the built-in stand-ins
    from spore_core.objects.model_io import write_bop_models

    write_bop_models({int(i): registry[int(i)] for i in ycbv_frames[0].object_ids}, tmp_path / "models")
    assert (
        main(
            [
                "replay",
                str(tmp_path / "bags" / "0001.mcap"),
                "--out",
                str(tmp_path / "r2.mcap"),
                "--backend",
                "init",
                "--objects",
                str(tmp_path / "models"),
            ]
        )
        == 0
    )
    assert len(list(iter_messages(tmp_path / "r2.mcap", ["/refined_poses"]))) == 1
    assert (
        main(
            [
                "replay",
                str(tmp_path / "bags" / "0001.mcap"),
                "--out",
                str(tmp_path / "r3.mcap"),
                "--objects",
                str(tmp_path / "nope.yaml"),
            ]
        )
        == 2
    )


def test_keyframe_list_selects_frames_and_numbers_posecnn_results(
    ycbv_frames: list[Frame], registry, tmp_path: Path
) -> None:
    data, _ = _ycbv_folder(tmp_path, ycbv_frames, posecnn=False)
    kf = tmp_path / "keyframe.txt"
    kf.write_text("0002/000001\n0001/000002\n")
    # the released PoseCNN results are numbered by keyframe line: 000000.mat is 0002/000001
    write_posecnn_result(tmp_path / "res" / "000000.mat", ycbv_frames[2].object_ids, ycbv_frames[2].init_poses)
    write_posecnn_result(tmp_path / "res" / "000001.mat", ycbv_frames[1].object_ids, ycbv_frames[1].init_poses)
    rep = convert_ycbv(
        data, tmp_path / "out", registry=registry, posecnn_dir=tmp_path / "res", keyframes=kf, progress=False
    )
    assert [(s.name, s.frames) for s in rep.scenes] == [("0002", 1), ("0001", 1)]
    for scene, f in (("0002", ycbv_frames[2]), ("0001", ycbv_frames[1])):
        (b,) = _bag_frames(tmp_path / "out" / f"{scene}.mcap")
        np.testing.assert_allclose(b.init_poses, via_quaternion(f.init_poses), rtol=0, atol=ATOL)
        np.testing.assert_allclose(b.gt_poses, so3(f.gt_poses), rtol=0, atol=ATOL)


def test_long_scenes_split_into_parts(ycbv_frames: list[Frame], registry, tmp_path: Path) -> None:
    split = tmp_path / "test"
    write_bop_scene(split / "000007", ycbv_frames)
    (split / "000007" / "depth" / "000001.png").unlink()  # a bad frame in the middle: skipped, leaves a gap
    with pytest.raises(ConvertError, match="000007/depth/000001.png"):
        convert_bop(split, tmp_path / "out", registry=registry, progress=False, max_frames_per_bag=2)
    rep = convert_bop(split, tmp_path / "out", registry=registry, progress=False, max_frames_per_bag=2, skip_bad=True)
    assert [(s.name, s.scene, s.frames, len(s.skipped)) for s in rep.scenes] == [
        ("000007_part000", "000007", 1, 1),
        ("000007_part001", "000007", 1, 0),
    ]
    stamps = [bf.stamp_ns for s in rep.scenes for bf in read_frames(s.bag)]
    assert stamps[1] - stamps[0] == 2 * FRAME_PERIOD_NS  # frame 2 keeps its place after the gap
    back = _bag_frames(Path(rep.scenes[1].bag))[0]
    np.testing.assert_allclose(back.gt_poses, so3(ycbv_frames[2].gt_poses), rtol=0, atol=ATOL)
    assert read_metadata(rep.scenes[1].bag)["spore.bag"][0]["part"] == "000007_part001"


def test_real_detector_output_missing_duplicate_and_low_score(
    ycbv_frames: list[Frame], registry, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    f = ycbv_frames[0]
    a, b, c = (int(i) for i in f.object_ids[:3])
    data, _ = _ycbv_folder(tmp_path, [f], posecnn=False)
    other = next(i for i in registry if i not in f.object_ids)
    far = f.init_poses[1].copy()
    far[:3, 3] += 0.3
    # object a not detected; b twice (the low-score one 30 cm off); c only with a low score; a false positive
    write_posecnn_result(
        tmp_path / "res" / "0001" / "000001.mat",
        [b, b, c, other],
        np.stack([far, f.init_poses[1], f.init_poses[2], f.init_poses[0]]),
        [0.05, 0.9, 0.08, 0.7],
    )
    res = tmp_path / "res"
    with pytest.raises(
        ConvertError,
        match=rf"frame 0001/000001: .*000001.mat has no pose for objects \[{a}\] "
        r"\(--missing-init keep",
    ):
        convert_ycbv(data, tmp_path / "o1", registry=registry, posecnn_dir=res, progress=False, missing_init="error")
    with pytest.raises(ConvertError, match=rf"no pose for objects \[{a}, {c}\]; 2 instance\(s\) below the minimum"):
        convert_ycbv(
            data,
            tmp_path / "o1",
            registry=registry,
            posecnn_dir=res,
            progress=False,
            min_score=0.1,
            missing_init="error",
        )
    for min_score, dropped in ((None, [a]), (0.1, [a, c])):
        out = tmp_path / f"skip_{min_score}"
        rep = convert_ycbv(
            data, out, registry=registry, posecnn_dir=res, progress=False, missing_init="skip", min_score=min_score
        )
        (back,) = _bag_frames(out / "0001.mcap")
        keep = [i for i in (a, b, c) if i not in dropped]
        assert back.object_ids.tolist() == keep and rep.objects_without_init == len(dropped)
        expect_labels = np.where(np.isin(f.labels, dropped), 0, f.labels)  # their mask pixels: background
        np.testing.assert_array_equal(back.labels, expect_labels)
        sel = [list(f.object_ids).index(i) for i in keep]
        np.testing.assert_allclose(back.init_poses, via_quaternion(f.init_poses[sel]), rtol=0, atol=ATOL)  # b: 0.9
        np.testing.assert_allclose(back.gt_poses, so3(f.gt_poses[sel]), rtol=0, atol=ATOL)
        entry = json.loads((out / MANIFEST).read_text())["scenes"]["0001"]
        assert entry["objects_without_init"] == len(dropped)
        assert entry["options"]["missing_init"] == "skip" and entry["options"]["min_score"] == min_score
    # another minimum score is another conversion; the CLI takes both options
    assert (
        main(
            [
                "convert",
                "ycbv",
                str(data),
                "--out",
                str(tmp_path / "skip_None"),
                "--posecnn",
                str(res),
                "--missing-init",
                "skip",
                "--min-score",
                "0.1",
                "--no-progress",
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "2 objects without initial pose dropped (written)" in out and "largest rotation deviation" in out
    # a frame none of whose objects was detected: skipped it is a frame without objects
    write_posecnn_result(tmp_path / "none" / "0001" / "000001.mat", [other], f.init_poses[:1])
    rep = convert_ycbv(
        data, tmp_path / "o3", registry=registry, posecnn_dir=tmp_path / "none", progress=False, missing_init="skip"
    )
    (back,) = _bag_frames(tmp_path / "o3" / "0001.mcap")
    assert rep.objects_without_init == len(f.object_ids) and len(back.object_ids) == 0 and not back.labels.any()
    # BOP results CSV, a missing row
    write_bop_scene(tmp_path / "bop" / "000001", [f])
    write_bop_results_csv(tmp_path / "r.csv", [(0, f.object_ids[1:], f.init_poses[1:])], 1, decimals=6)
    with pytest.raises(ConvertError, match=rf"no pose for objects \[{a}\]"):
        convert_bop(
            tmp_path / "bop",
            tmp_path / "o4",
            registry=registry,
            results_csv=tmp_path / "r.csv",
            progress=False,
            missing_init="error",
        )
    rep = convert_bop(
        tmp_path / "bop",
        tmp_path / "o4",
        registry=registry,
        results_csv=tmp_path / "r.csv",
        progress=False,
        missing_init="skip",
    )
    assert rep.objects_without_init == 1 and 1e-7 < rep.rotation_deviation < 1e-5  # 6 decimals of R
    with pytest.raises(ValueError, match="missing_init must be one of"):
        convert_bop(tmp_path / "bop", tmp_path / "o5", registry=registry, missing_init="drop")


def test_missed_detections_stay_in_the_masks_as_clutter_by_default(
    ycbv_frames: list[Frame], registry, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    """The default --missing-init keep: an object the results miss keeps its pixels (relabelled clutter), has no
    pose and no ground truth in the bag, and is counted; a dataset label image holding clutter values is refused."""
    f = ycbv_frames[0]
    a = int(f.object_ids[0])
    data, _ = _ycbv_folder(tmp_path, [f], posecnn=False)
    write_posecnn_result(tmp_path / "res" / "0001" / "000001.mat", f.object_ids[1:], f.init_poses[1:])
    for format_, src, init in (("ycbv", data, ["--posecnn", str(tmp_path / "res")]), ("bop", None, None)):
        if format_ == "bop":
            write_bop_scene(tmp_path / "bop" / "000001", [f])
            write_bop_results_csv(tmp_path / "r.csv", [(0, f.object_ids[1:], f.init_poses[1:])], 1, decimals=9)
            src, init = tmp_path / "bop", ["--results", str(tmp_path / "r.csv")]
        out = tmp_path / f"keep_{format_}"
        assert main(["convert", format_, str(src), "--out", str(out), *init, "--no-progress"]) == 0
        assert "1 objects without initial pose kept as clutter (written)" in capsys.readouterr().out
        (bag,) = out.glob("*.mcap")
        (back,) = _bag_frames(bag)
        assert back.object_ids.tolist() == f.object_ids[1:].tolist() and back.clutter_ids.tolist() == [a]
        np.testing.assert_array_equal(back.labels, np.where(f.labels == a, CLUTTER_LABEL_BASE + a, f.labels))
        assert np.count_nonzero(back.labels == 0) == np.count_nonzero(f.labels == 0)  # no pixel became background
        assert len(back.init_poses) == len(back.gt_poses) == len(f.object_ids) - 1
        np.testing.assert_allclose(back.gt_poses, so3(f.gt_poses[1:]), rtol=0, atol=ATOL)
        entry = json.loads((out / MANIFEST).read_text())["scenes"][bag.stem]
        assert entry["objects_without_init"] == 1 and entry["options"]["missing_init"] == "keep"
        assert read_metadata(bag)["spore.bag"][0]["missing_init"] == "keep"
    # the clutter range is the bags' own: a dataset's label image may not hold it
    clash = Frame(
        depth=f.depth,
        K=f.K,
        labels=np.where(f.labels == a, CLUTTER_LABEL_BASE, f.labels),
        object_ids=f.object_ids[1:],
        init_poses=f.init_poses[1:],
        gt_poses=f.gt_poses[1:],
    )
    write_bop_scene(tmp_path / "clash" / "000001", [clash])
    with pytest.raises(ConvertError, match="reserved for clutter"):
        convert_bop(tmp_path / "clash", tmp_path / "o_clash", registry=registry, progress=False)


def test_rotation_beyond_tolerance_is_a_clear_error(ycbv_frames: list[Frame], registry, tmp_path: Path) -> None:
    import scipy.io

    data, _ = _ycbv_folder(tmp_path, ycbv_frames[:2], posecnn=False)
    meta = data / "0001" / f"000002{META_SUFFIX}"
    m = {k: v for k, v in scipy.io.loadmat(str(meta)).items() if not k.startswith("__")}
    m["poses"][:, :3, 0] *= 1.01  # not an imprecise rotation: a scaled one
    scipy.io.savemat(str(meta), m)
    cls = int(m["cls_indexes"][0, 0])
    with pytest.raises(
        ConvertError,
        match=rf"0001/000002-meta.mat: pose of class {cls} \(poses\[:, :, 0\]\): not "
        r"a rotation \(deviation 0.0097",
    ):
        convert_ycbv(data, tmp_path / "out", registry=registry, progress=False)
    rep = convert_ycbv(data, tmp_path / "out", registry=registry, progress=False, skip_bad=True)
    assert rep.frames == 1 and "not a rotation" in rep.scenes[0].skipped[0]
