"""YCB-Video original layout: exact round trips of generated frames, PoseCNN results, and bad files."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import scipy.io
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from spore_core.frame import YCBV_K, Frame
from spore_core.geometry import make_pose, quaternion_to_matrix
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


@pytest.fixture(scope="module")
def frames() -> list[Frame]:
    from spore_core.synthesis.scene_gen import generate_frames
    from spore_core.objects.ycbv_models import ycbv_registry

    return generate_frames(ycbv_registry(), 2, 11, n_objects=(2, 3))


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
    return Frame(depth=depth, K=YCBV_K.copy(), labels=labels, object_ids=np.array(sorted(ids)), init_poses=gt,
                 gt_poses=gt)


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
        np.testing.assert_array_equal(g.gt_poses, f.gt_poses)  # float64 in .mat: bit-exact
        np.testing.assert_array_equal(g.K, f.K)
        assert g.meta["factor_depth"] == 10000.0 and g.meta["scene_id"] == "0048"
        assert g.meta["image_id"] == int(ref.frame)


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**31), factor=st.sampled_from([1000.0, 5000.0, 10000.0, 4000.5]),
       ids=st.lists(st.integers(1, 300), min_size=1, max_size=5, unique=True))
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
    np.testing.assert_array_equal(g.gt_poses, f.gt_poses[np.argsort(f.object_ids)])
    assert g.meta["factor_depth"] == factor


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
    assert sorted(back) == sorted(ids)
    for i, T in zip(ids, poses):
        np.testing.assert_allclose(back[i], T, atol=1e-12)


def test_posecnn_quaternion_is_wxyz_and_best_roi_wins(tmp_path: Path) -> None:
    # 90 degrees about z, written by hand in PoseCNN's order w, x, y, z
    c = np.sqrt(0.5)
    rois = np.array([[0, 4, 0, 0, 1, 1, 0.2], [0, 4, 0, 0, 1, 1, 0.9], [0, 7, 0, 0, 1, 1, 0.5]], dtype=np.float64)
    poses = np.array([[1, 0, 0, 0, 9, 9, 9], [c, 0, 0, c, 0.1, 0.2, 0.8], [1, 0, 0, 0, 0, 0, 1]], dtype=np.float64)
    scipy.io.savemat(str(tmp_path / "r.mat"), {"rois": rois, "poses": poses})
    back = read_posecnn_result(tmp_path / "r.mat")
    np.testing.assert_allclose(back[4][:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(back[4][:3, 3], [0.1, 0.2, 0.8])
    assert sorted(back) == [4, 7]


def _write_meta(path: Path, **entries: object) -> None:
    base = {"cls_indexes": np.array([[1.0], [2.0]]), "poses": np.zeros((3, 4, 2)), "intrinsic_matrix": YCBV_K,
            "factor_depth": np.array([[10000.0]])}
    base.update(entries)
    scipy.io.savemat(str(path), {k: v for k, v in base.items() if v is not None})


@pytest.mark.parametrize("entries, needle", [
    ({"poses": None}, "no 'poses' entry"),
    ({"poses": np.zeros((3, 4, 3))}, "poses must be (3, 4, N=2)"),
    ({"cls_indexes": np.array([[3.0], [3.0]])}, "repeated class ids"),
    ({"cls_indexes": np.array([[0.0], [2.0]])}, "positive integers"),
    ({"factor_depth": np.array([[0.0]])}, "factor_depth"),
    ({"intrinsic_matrix": np.eye(2)}, "intrinsic_matrix"),
])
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
