"""YCB-Video original layout: round trips of generated frames (with the rotation imprecision of real files),
PoseCNN results (duplicates, scores), and bad files.

:func:`imprecise` is the one way tests give poses the imprecision of real files (tests/test_convert.py and
tests/test_real_layout.py use it too)."""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np
import pytest
import scipy.io
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from spore_core.datasets.pose_files import MAX_ROTATION_DEVIATION
from spore_core.datasets.ycbv_io import (
    DEPTH_SUFFIX,
    LABEL_SUFFIX,
    META_SUFFIX,
    YcbvFormatError,
    list_ycbv_frames,
    read_keyframes,
    read_posecnn_result,
    read_ycbv_frame,
    read_ycbv_meta,
    write_posecnn_result,
    write_ycbv_frame,
)
from spore_core.frame import YCBV_K, Frame
from spore_core.geometry import make_pose, project_to_so3, quaternion_to_matrix


@pytest.fixture(scope="module")
def frames() -> list[Frame]:
    from spore_core.objects.ycbv_models import ycbv_registry
    from spore_core.synthesis.scene_gen import generate_frames

    return generate_frames(ycbv_registry(), 2, 11, n_objects=(2, 3))


def imprecise(T: np.ndarray, rng: np.random.Generator, lo: float = 1.1e-6, hi: float = 2.0e-6) -> np.ndarray:
    """(N, 4, 4) poses whose rotations are orthonormal only to max |R R^T - I| in [lo, hi], as in real YCB-Video
    meta.mat files (1.1e-6 to 2.0e-6 measured on real frames); a copy, translations unchanged."""
    T = np.array(T, dtype=np.float64, copy=True)
    for k in range(len(T)):
        R = T[k, :3, :3].copy()
        E = rng.normal(size=(3, 3))
        first_order = np.abs(E @ R.T + R @ E.T).max()  # |(R + e E)(R + e E)^T - I| = e * this + O(e^2)
        T[k, :3, :3] = R + E * (rng.uniform(lo, hi) / first_order)
    return T


def orthonormality_error(T: np.ndarray) -> np.ndarray:
    """(N,) max |R R^T - I| of (N, 4, 4) poses."""
    R = np.asarray(T)[:, :3, :3]
    return np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)).max(axis=(1, 2))


def _random_poses(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return make_pose(quaternion_to_matrix(q), np.c_[rng.uniform(-0.3, 0.3, (n, 2)), rng.uniform(0.4, 1.5, n)])


def _small_frame(rng: np.random.Generator, ids: list[int], shape: tuple[int, int] = (6, 9)) -> Frame:
    labels = np.zeros(shape, np.int64)
    for k, i in enumerate(ids):
        labels[k % shape[0], k:] = i
    depth = rng.uniform(0.0, 6.0, shape).astype(np.float32)
    depth[0, 0] = 0.0
    gt = _random_poses(rng, len(ids))
    return Frame(
        depth=depth, K=YCBV_K.copy(), labels=labels, object_ids=np.array(sorted(ids)), init_poses=gt, gt_poses=gt
    )


def test_generated_frames_round_trip_exactly(frames: list[Frame], tmp_path: Path) -> None:
    seq = tmp_path / "data" / "0048"
    for i, f in enumerate(frames):
        write_ycbv_frame(seq, f"{i + 1:06d}", f)
    refs = list_ycbv_frames(tmp_path / "data")
    assert [r.key for r in refs] == ["0048/000001", "0048/000002"]
    for f, ref in zip(frames, refs):
        g = read_ycbv_frame(ref)
        # the PNG holds round(depth * 10000); reading divides by factor_depth from the meta file
        expect = (np.round(f.depth.astype(np.float64) * 10000.0) / 10000.0).astype(np.float32)
        np.testing.assert_array_equal(g.depth, expect)
        np.testing.assert_array_equal(g.labels, f.labels)
        np.testing.assert_array_equal(g.object_ids, f.object_ids)
        np.testing.assert_allclose(g.gt_poses, f.gt_poses, rtol=0, atol=1e-14)  # exact rotations stay
        assert g.meta["rotation_deviation"] < 1e-14
        np.testing.assert_array_equal(g.K, f.K)
        assert g.meta["factor_depth"] == 10000.0 and g.meta["scene_id"] == "0048"
        assert g.meta["image_id"] == int(ref.frame)


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    seed=st.integers(0, 2**31),
    factor=st.sampled_from([1000.0, 5000.0, 10000.0, 4000.5]),
    ids=st.lists(st.integers(1, 300), min_size=1, max_size=5, unique=True),
)
def test_depth_factor_and_poses_round_trip(tmp_path: Path, seed: int, factor: float, ids: list[int]) -> None:
    rng = np.random.default_rng(seed)
    f = _small_frame(rng, ids)
    ref = write_ycbv_frame(tmp_path / "flat", f"{seed % 1000:06d}", f, factor_depth=factor)
    png = cv2.imread(str(ref.path(DEPTH_SUFFIX)), cv2.IMREAD_UNCHANGED)
    assert png.dtype == np.uint16
    g = read_ycbv_frame(ref)
    np.testing.assert_array_equal(g.depth, (png / factor).astype(np.float32))
    assert np.abs(g.depth - f.depth).max() <= 0.5 / factor + 1e-6
    np.testing.assert_array_equal(g.labels, f.labels)
    np.testing.assert_allclose(g.gt_poses, f.gt_poses[np.argsort(f.object_ids)], rtol=0, atol=1e-14)
    assert g.meta["factor_depth"] == factor


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**31), ids=st.lists(st.integers(1, 21), min_size=1, max_size=6, unique=True))
def test_imprecise_meta_rotations_are_projected_at_reading(tmp_path: Path, seed: int, ids: list[int]) -> None:
    rng = np.random.default_rng(seed)
    f = _small_frame(rng, ids)
    f.gt_poses = imprecise(f.gt_poses, rng)
    assert np.all((orthonormality_error(f.gt_poses) > 1e-6) & (orthonormality_error(f.gt_poses) < 2.1e-6))
    ref = write_ycbv_frame(tmp_path / "0048", f"{seed % 1000:06d}", f)
    g = read_ycbv_frame(ref)
    order = np.argsort(f.object_ids)
    assert orthonormality_error(g.gt_poses).max() < 1e-14
    np.testing.assert_allclose(np.linalg.det(g.gt_poses[:, :3, :3]), 1.0, atol=1e-14)
    expect, dev = project_to_so3(f.gt_poses[order, :3, :3])
    np.testing.assert_allclose(g.gt_poses[:, :3, :3], expect, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(g.gt_poses[:, :3, 3], f.gt_poses[order, :3, 3])
    assert g.meta["rotation_deviation"] == dev.max() and 1e-7 < dev.max() < 2e-6


def test_meta_rotation_beyond_tolerance_names_file_and_class(tmp_path: Path) -> None:
    poses = np.zeros((3, 4, 2))
    poses[:, :3, 0] = np.eye(3)
    poses[:, :3, 1] = np.eye(3) * (1 + 3 * MAX_ROTATION_DEVIATION)  # a scaled matrix, not an imprecise rotation
    path = tmp_path / f"000007{META_SUFFIX}"
    _write_meta(path, cls_indexes=np.array([[4.0], [9.0]]), poses=poses)
    with pytest.raises(YcbvFormatError, match=r"000007-meta.mat: pose of class 9 \(poses\[:, :, 1\]\): not a rotation"):
        read_ycbv_meta(path)
    poses[:, :3, 1] = np.eye(3) * (1 + 0.5 * MAX_ROTATION_DEVIATION)  # within: projected, deviation recorded
    _write_meta(path, cls_indexes=np.array([[4.0], [9.0]]), poses=poses)
    meta = read_ycbv_meta(path)
    np.testing.assert_allclose(meta.poses[1, :3, :3], np.eye(3), atol=1e-15)
    assert meta.rotation_deviation == pytest.approx(0.5 * MAX_ROTATION_DEVIATION)


def test_flat_layout_and_keyframe_list(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    for name in ("000003", "000001"):
        write_ycbv_frame(tmp_path / "data", name, _small_frame(rng, [2, 5]))
    refs = list_ycbv_frames(tmp_path / "data")
    assert [(r.seq, r.frame) for r in refs] == [("", "000001"), ("", "000003")]
    kf = tmp_path / "keyframe.txt"
    kf.write_text("0007/000010\n\n0001/000002\n")
    assert [r.key for r in read_keyframes(kf, tmp_path / "data")] == ["0007/000010", "0001/000002"]
    assert read_keyframes(kf, tmp_path / "data")[0].folder == tmp_path / "data" / "0007"


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**31), ids=st.lists(st.integers(1, 21), min_size=1, max_size=6, unique=True))
def test_posecnn_result_round_trip(tmp_path: Path, seed: int, ids: list[int]) -> None:
    poses = _random_poses(np.random.default_rng(seed), len(ids))
    path = tmp_path / "res.mat"
    write_posecnn_result(path, ids, poses)
    back = read_posecnn_result(path)
    assert sorted(back.poses) == sorted(ids) and back.duplicates == 0 and back.source == str(path)
    for i, T in zip(ids, poses):
        np.testing.assert_allclose(back.poses[i], T, atol=1e-12)
    assert back.deviation < 1e-12


def test_posecnn_quaternion_is_wxyz_and_best_roi_wins(tmp_path: Path) -> None:
    # 90 degrees about z, written by hand in PoseCNN's order w, x, y, z
    c = np.sqrt(0.5)
    rois = np.array([[0, 4, 0, 0, 1, 1, 0.2], [0, 4, 0, 0, 1, 1, 0.9], [0, 7, 0, 0, 1, 1, 0.5]], dtype=np.float64)
    poses = np.array([[1, 0, 0, 0, 9, 9, 9], [c, 0, 0, c, 0.1, 0.2, 0.8], [1, 0, 0, 0, 0, 0, 1]], dtype=np.float64)
    scipy.io.savemat(str(tmp_path / "r.mat"), {"rois": rois, "poses": poses})
    back = read_posecnn_result(tmp_path / "r.mat")
    np.testing.assert_allclose(back.poses[4][:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(back.poses[4][:3, 3], [0.1, 0.2, 0.8])
    assert sorted(back.poses) == [4, 7] and back.scores == {4: 0.9, 7: 0.5} and back.duplicates == 1
    # a minimum score ignores instances below it (class 7 has none left)
    low = read_posecnn_result(tmp_path / "r.mat", min_score=0.6)
    assert sorted(low.poses) == [4] and low.below_min_score == 2
    np.testing.assert_allclose(low.poses[4], back.poses[4])
    # rois without the score column: the first roi of a class wins, and no minimum score applies
    scipy.io.savemat(str(tmp_path / "n.mat"), {"rois": rois[:, :2], "poses": poses})
    np.testing.assert_allclose(read_posecnn_result(tmp_path / "n.mat").poses[4][:3, 3], [9, 9, 9])
    with pytest.raises(YcbvFormatError, match="n.mat: rois .* no score column"):
        read_posecnn_result(tmp_path / "n.mat", min_score=0.1)


def test_posecnn_float32_quaternions_and_bad_ones(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    T = _random_poses(rng, 3)
    write_posecnn_result(tmp_path / "r.mat", [1, 5, 9], T)
    m = scipy.io.loadmat(str(tmp_path / "r.mat"))
    scipy.io.savemat(str(tmp_path / "f.mat"), {"rois": m["rois"], "poses": m["poses"].astype(np.float32)})
    back = read_posecnn_result(tmp_path / "f.mat")  # single-precision network output: unit only to ~1e-7
    for i, Ti in zip([1, 5, 9], T):
        R = back.poses[i][:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-14)
        np.testing.assert_allclose(back.poses[i], Ti, atol=1e-6)
    assert 0 < back.deviation < 1e-6
    bad = m["poses"].copy()
    bad[1, :4] *= 1.01  # a quaternion of norm 1.01 is not a rotation written imprecisely
    scipy.io.savemat(str(tmp_path / "b.mat"), {"rois": m["rois"], "poses": bad})
    dropped = read_posecnn_result(tmp_path / "b.mat")  # dropped and counted, naming the roi
    assert sorted(dropped.poses) == [1, 9] and dropped.rejected == 1
    assert re.search(r"b.mat: roi 1 \(class 5\): not a rotation", dropped.first_rejected)


def _write_meta(path: Path, **entries: object) -> None:
    base = {
        "cls_indexes": np.array([[1.0], [2.0]]),
        "poses": np.zeros((3, 4, 2)),
        "intrinsic_matrix": YCBV_K,
        "factor_depth": np.array([[10000.0]]),
    }
    base.update(entries)
    scipy.io.savemat(str(path), {k: v for k, v in base.items() if v is not None})


@pytest.mark.parametrize(
    "entries, needle",
    [
        ({"poses": None}, "no 'poses' entry"),
        ({"poses": np.zeros((3, 4, 3))}, "poses must be (3, 4, N=2)"),
        ({"cls_indexes": np.array([[3.0], [3.0]])}, "repeated class ids"),
        ({"cls_indexes": np.array([[0.0], [2.0]])}, "positive integers"),
        ({"factor_depth": np.array([[0.0]])}, "factor_depth"),
        ({"intrinsic_matrix": np.eye(2)}, "intrinsic_matrix"),
    ],
)
def test_bad_meta_names_the_file(tmp_path: Path, entries: dict, needle: str) -> None:
    path = tmp_path / f"000001{META_SUFFIX}"
    _write_meta(path, **entries)
    with pytest.raises(YcbvFormatError, match="000001-meta.mat") as info:
        read_ycbv_meta(path)
    assert needle in str(info.value)


def test_missing_files_are_named(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    ref = write_ycbv_frame(tmp_path / "0001", "000001", _small_frame(rng, [3]))
    ref.path(LABEL_SUFFIX).unlink()
    with pytest.raises(YcbvFormatError, match="missing label image .*000001-label.png"):
        read_ycbv_frame(ref)
    ref.path(META_SUFFIX).unlink()
    with pytest.raises(YcbvFormatError, match="missing .*000001-meta.mat"):
        read_ycbv_frame(ref)
    with pytest.raises(YcbvFormatError, match="no such folder"):
        list_ycbv_frames(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(YcbvFormatError, match="no \\*-depth.png"):
        list_ycbv_frames(tmp_path / "empty")


def test_writer_rejects_bad_input(tmp_path: Path) -> None:
    f = _small_frame(np.random.default_rng(2), [1])
    with pytest.raises(ValueError, match="factor_depth must be > 0"):
        write_ycbv_frame(tmp_path, "x", f, factor_depth=0.0)
    f.depth[1, 1] = 7.0  # 70000 steps at 0.1 mm: no uint16
    with pytest.raises(ValueError, match="does not fit uint16"):
        write_ycbv_frame(tmp_path, "x", f)
    f.gt_poses = None
    with pytest.raises(ValueError, match="needs frame.gt_poses"):
        write_ycbv_frame(tmp_path, "x", f)
    with pytest.raises(ValueError, match="poses must be"):
        write_posecnn_result(tmp_path / "r.mat", [1, 2], np.zeros((1, 4, 4)))
