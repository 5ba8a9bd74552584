"""Values checked where they enter: detector results rows (non-finite, no rotation, kilometres away) dropped and
counted, results CSVs read as bounded streams, intrinsics the node would reject stopping their frame at conversion,
frame_ids the outputs would copy bounded, and oversized images dropped from their header before they are stored.

Every hostile file is generated here; each case checks the exit status or error, its one-line message, and what
must not happen (a bad value reaching a bag or an output, the input changed, a file outside the output folder).
"""

from __future__ import annotations

import functools
import hashlib
import itertools
import json
import logging
import subprocess
import sys
import types as pytypes
from pathlib import Path

import numpy as np
import pytest

from msg_bridge.camera_info import CameraInfoError, validate_intrinsics
from msg_bridge.contract import CAMERA_INFO, DEPTH, MASKS, TOPIC_DIAGNOSTICS, TOPIC_REFINED_POSES
from msg_bridge.diagnostics import diagnostics_to_dicts
from msg_bridge.frame import detection_from_messages, frame_from_messages, observation_from_messages
from msg_bridge.headers import MAX_FRAME_ID_CHARS, make_header
from msg_bridge.images import ImageError, image_to_depth
from msg_bridge.types import rosbags_types
from spore_core.datasets.bop_io import BopFormatError, read_bop_results_csv, write_bop_results_csv, write_bop_scene
from spore_core.datasets.pose_files import MAX_RESULTS_LINE_CHARS, MAX_TRANSLATION_M, results_csv_rows
from spore_core.datasets.ycbv_io import read_posecnn_result
from spore_core.geometry import make_pose
from spore_core.refiner_api import FrameError, InitRefiner, RejectReason
from spore_ros.node.counters import NodeCounters, arrival_problem
from spore_ros.pipeline import PipelineParams, RefinePipeline, build_outputs
from spore_ros.tools.bag_io import bag_frame_to_frame, read_frames
from spore_ros.tools.bop_convert import convert_bop
from spore_ros.tools.cli import main
from spore_ros.tools.convert_report import ConvertError

ROOT = Path(__file__).resolve().parents[1]
ROSBAGS = rosbags_types()
EYE = "1 0 0 0 1 0 0 0 1"
HEADER = "scene_id,im_id,obj_id,score,R,t,time"


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _files(root: Path) -> set[Path]:
    return {p for p in root.rglob("*") if p.is_file()}


def _one_line(text: str) -> None:
    assert text and "\n" not in text.strip() and "Traceback" not in text, text


# ------------------------------------------------------------------------------------------ results rows
def test_bad_results_rows_are_dropped_counted_and_warned_once(tmp_path: Path, caplog) -> None:
    path = tmp_path / "r.csv"
    rows = [
        f"1,0,2,0.9,{EYE},0 0 500,-1",  # the good row
        f"1,0,2,nan,{EYE},0 0 5000,-1",  # a NaN score after it: would replace it (nan <= 0.9 is False)
        f"1,0,3,inf,{EYE},0 0 500,-1",  # an inf score: would win over any other
        f"1,0,4,0.5,{EYE},0 0 1e300,-1",  # 1e300 mm
        "1,0,5,0.5,nan 0 0 0 1 0 0 0 1,0 0 500,-1",
        "1,0,6,0.5,1.1 0 0 0 1 0 0 0 1,0 0 500,-1",  # scaled: no rotation
        f"1,0,7,0.5,{EYE},0 0 {MAX_TRANSLATION_M * 1000 - 1},-1",  # just inside the bound: kept
    ]
    path.write_text("\n".join([HEADER, *rows]) + "\n")
    before = _digest(path)
    with caplog.at_level(logging.WARNING, logger="spore_core.datasets"):
        est = read_bop_results_csv(path)[(1, 0)]
    assert sorted(est.poses) == [2, 7] and est.scores[2] == 0.9
    np.testing.assert_allclose(est.poses[2][:3, 3], [0, 0, 0.5])
    assert est.rejected == 5 and est.first_rejected.startswith(f"{path}:3: scene 1 image 0 object 2: non-finite score")
    (warning,) = [r.getMessage() for r in caplog.records if r.name == "spore_core.datasets"]
    _one_line(warning)
    assert warning.startswith(f"{path}: 5 results row(s) dropped") and f"{path}:3:" in warning
    assert _digest(path) == before


def test_bad_posecnn_rois_are_dropped_and_counted(tmp_path: Path, caplog) -> None:
    import scipy.io

    rois = np.zeros((6, 7))
    rois[:, 1] = [4, 4, 5, 6, 7, 8]
    rois[:, 6] = [0.9, np.nan, np.inf, 0.5, 0.5, 0.5]
    poses = np.tile([1.0, 0, 0, 0, 0, 0, 0.5], (6, 1))  # w x y z, t metres
    poses[1, 4:] = [0, 0, 5]  # the NaN-score roi after the good one, 5 m away
    poses[3, 4:] = [0, 0, 1e300]
    poses[4, :4] = 0.0  # a zero quaternion
    poses[5, :4] = [1.0, 0, 0, np.nan]
    path = tmp_path / "000001.mat"
    scipy.io.savemat(str(path), {"rois": rois, "poses": poses})
    before = _digest(path)
    with caplog.at_level(logging.WARNING, logger="spore_core.datasets"):
        est = read_posecnn_result(path)
    assert sorted(est.poses) == [4] and est.scores == {4: 0.9} and est.rejected == 5
    np.testing.assert_allclose(est.poses[4], make_pose(np.eye(3), np.array([0, 0, 0.5])))
    assert est.first_rejected == f"{path}: roi 1 (class 4): non-finite score nan"
    (warning,) = [r.getMessage() for r in caplog.records if r.name == "spore_core.datasets"]
    _one_line(warning)
    assert warning.startswith(f"{path}: 5 results row(s) dropped") and _digest(path) == before


def test_results_csv_is_streamed_with_row_and_line_limits(tmp_path: Path) -> None:
    need = ("scene_id", "im_id", "obj_id", "score", "R", "t")
    many = tmp_path / "many.csv"
    many.write_text(HEADER + "\n" + "".join(f"1,{i},2,0.9,{EYE},0 0 500,-1\n" for i in range(10)))
    rows = results_csv_rows(many, need, BopFormatError, max_rows=3)
    assert [line for line, _ in itertools.islice(rows, 3)] == [2, 3, 4]  # rows as they are read, with their line
    with pytest.raises(BopFormatError, match=r"many.csv:5: more than 3 results rows") as info:
        next(rows)
    _one_line(str(info.value))
    cases = {
        "long.csv": (HEADER + "\n" + f"1,0,2,0.9,{EYE},0 0 {'5' * 5000},-1\n", r"long.csv:2: line longer than 4096"),
        # a quoted field over many short lines: the CSV module's own field limit, one line too
        "quoted.csv": (
            HEADER + '\n1,0,2,0.9,"' + ("9" * 4000 + "\n") * 40 + '",0 0 1,-1\n',
            r"quoted.csv:\d+: not a CSV",
        ),
        "header.csv": ("scene_id,im_id,obj_id\n1,2,3\n", r"header.csv: header must contain"),
        "short.csv": (HEADER + "\n1,0,2,0.9,1 0 0,0 0 0,-1\n", r"short.csv:2: .* R needs 9 and t 3 values"),
        "words.csv": (HEADER + f"\n1,0,2,high,{EYE},0 0 1,-1\n", r"words.csv:2: malformed row"),
    }
    for name, (text, match) in cases.items():
        (tmp_path / name).write_text(text)
        with pytest.raises(BopFormatError, match=match) as info:
            read_bop_results_csv(tmp_path / name)
        _one_line(str(info.value))
    (tmp_path / "binary.csv").write_bytes(HEADER.encode() + b"\n1,0,2,0.9,\xff\xfe\x00,0 0 1,-1\n")
    with pytest.raises(BopFormatError, match=r"binary.csv:\d+: not UTF-8 text"):
        read_bop_results_csv(tmp_path / "binary.csv")


@pytest.mark.slow
def test_an_endless_line_is_refused_in_bounded_memory(tmp_path: Path) -> None:
    """A 64 MB results "line" without a newline: refused after its first 4096 characters (a child process's peak
    memory grows by less than 16 MB; the whole line as a string alone would be 64 MB). The peak is the child's
    own ``VmHWM``: ``getrusage``'s ``ru_maxrss`` starts at the parent's size after a fork."""
    path = tmp_path / "endless.csv"
    with open(path, "w") as fh:
        fh.write(HEADER + "\n")
        for _ in range(64):
            fh.write("7" * (1 << 20))
    code = (
        "import re, sys\n"
        "from spore_core.datasets.bop_io import BopFormatError, read_bop_results_csv\n"
        "def peak_kb():\n"
        "    return int(re.search(r'VmHWM:\\s+(\\d+)', open('/proc/self/status').read()).group(1))\n"
        "before = peak_kb()\n"
        "try:\n"
        "    read_bop_results_csv(sys.argv[1])\n"
        "except BopFormatError as err:\n"
        "    print(err)\n"
        "print(peak_kb() - before)\n"
    )
    env = {"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"}
    out = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr
    message, grown_kb = out.stdout.strip().splitlines()
    assert f"endless.csv:2: line longer than {MAX_RESULTS_LINE_CHARS} characters" in message
    assert int(grown_kb) < 16 * 1024, grown_kb


# ------------------------------------------------------------------------------------------ conversion
def _bop_scene(root: Path, frames) -> Path:
    write_bop_scene(root / "bop" / "000001", list(frames))
    return root / "bop"


def test_convert_drops_bad_results_rows_and_reports_them(ycbv_frames, registry, tmp_path: Path, capsys, caplog):
    f = ycbv_frames[0]
    src = _bop_scene(tmp_path, [f])
    csv_path = tmp_path / "r.csv"
    write_bop_results_csv(csv_path, [(0, f.object_ids, f.init_poses)], 1, decimals=9)
    a, b = (int(i) for i in f.object_ids[:2])
    with open(csv_path, "a") as fh:  # after the good rows: a NaN score at 5 m, an inf score, 1e300 mm
        fh.write(f"1,0,{a},nan,{EYE},0 0 5000,-1\n1,0,{b},inf,{EYE},0 0 5000,-1\n1,0,{a},0.99,{EYE},0 0 1e300,-1\n")
    before, outside = _digest(csv_path), _files(tmp_path)
    out = tmp_path / "out"
    with caplog.at_level(logging.WARNING, logger="spore_core.datasets"):
        rc = main(["convert", "bop", str(src), "--out", str(out), "--results", str(csv_path), "--no-progress"])
    assert rc == 0
    assert "3 results rows dropped at reading" in capsys.readouterr().out
    (warning,) = [r.getMessage() for r in caplog.records if r.name == "spore_core.datasets"]
    assert f"{csv_path}:{2 + len(f.object_ids)}: scene 1 image 0 object {a}: non-finite score nan" in warning
    (back,) = [bag_frame_to_frame(bf) for bf in read_frames(out / "000001.mcap")]
    np.testing.assert_allclose(back.init_poses, f.init_poses, atol=1e-5)  # the good rows, none of the bad
    assert np.abs(back.init_poses[:, :3, 3]).max() < 5.0
    assert _digest(csv_path) == before and _files(tmp_path) - _files(out) == outside


def test_an_unreadable_results_file_is_one_line_and_exit_1(ycbv_frames, registry, tmp_path: Path, capsys) -> None:
    src = _bop_scene(tmp_path, ycbv_frames[:1])
    bad = tmp_path / "long.csv"
    bad.write_text(HEADER + "\n" + f"1,0,2,0.9,{EYE},0 0 1,-1\n" + "x" * 10_000 + "\n")
    out = tmp_path / "out"
    assert main(["convert", "bop", str(src), "--out", str(out), "--results", str(bad), "--no-progress"]) == 1
    err = capsys.readouterr().err
    _one_line(err)
    assert f"{bad}:3: line longer than {MAX_RESULTS_LINE_CHARS} characters" in err
    assert not list(out.glob("*.mcap")) if out.exists() else True


def test_intrinsics_the_node_rejects_stop_their_frame(ycbv_frames, registry, tmp_path: Path, capsys) -> None:
    src = _bop_scene(tmp_path, ycbv_frames[:2])
    cams_path = src / "000001" / "scene_camera.json"
    cams = json.loads(cams_path.read_text())
    bad_K = np.asarray(cams["1"]["cam_K"], dtype=np.float64).reshape(3, 3)
    bad_K[2] = 5.0
    cams["1"]["cam_K"] = bad_K.ravel().tolist()
    cams_path.write_text(json.dumps(cams))
    with pytest.raises(CameraInfoError) as node_check:  # what the node says of this K
        validate_intrinsics(bad_K, ycbv_frames[1].depth.shape)
    with pytest.raises(ConvertError, match="bad_intrinsics: K must be a pinhole matrix") as info:
        convert_bop(src, tmp_path / "o1", registry=registry, progress=False)
    assert str(node_check.value) in str(info.value) and "000001" in str(info.value)
    _one_line(str(info.value))
    assert not (tmp_path / "o1" / "000001.mcap").exists()
    assert main(["convert", "bop", str(src), "--out", str(tmp_path / "o2"), "--skip-bad", "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "1 frames, 1 skipped" in text and "bad_intrinsics" in text
    (back,) = [bag_frame_to_frame(bf) for bf in read_frames(tmp_path / "o2" / "000001.mcap")]
    np.testing.assert_array_equal(back.K, ycbv_frames[0].K)  # the good frame only; K 5 5 5 in no bag


# ------------------------------------------------------------------------------------------ node strings
def _demo_msgs(bag_frames):
    import copy

    bf = bag_frames[0]
    return [copy.deepcopy(m) for m in (bf.depth, bf.camera_info, bf.masks, bf.initial_poses)]


def test_a_frame_id_over_64_characters_is_rejected_and_never_republished(registry, bag_frames) -> None:
    pipe = RefinePipeline(registry, InitRefiner(), PipelineParams(evaluate_plausibility=False))
    huge = "f" * (1 << 20)
    for roles in ((0, 1, 2, 3), (3,), (1,), (2,)):  # every input, or one of them with the others empty
        msgs = _demo_msgs(bag_frames)
        for i, m in enumerate(msgs):
            m.header.frame_id = huge if i in roles else ""
        res = pipe.process(*msgs)
        assert not res.ok and res.reason == RejectReason.BAD_FRAME_ID, (roles, res.reason)
        assert len(res.detail) <= 256 and f"{1 << 20} characters long" in res.detail
        out = build_outputs(res, ROSBAGS)
        diag = out[TOPIC_DIAGNOSTICS]
        assert diag.header.frame_id == "" and len(ROSBAGS.typestore.serialize_cdr(diag, diag.__msgtype__)) < 65536
        assert all(len(v) <= 256 for s in diagnostics_to_dicts(diag) for v in map(str, s["values"].values()))
    msgs = _demo_msgs(bag_frames)
    for m in msgs:
        m.header.frame_id = "c" * MAX_FRAME_ID_CHARS  # 64 is accepted, and copied as it is
    res = pipe.process(*msgs)
    assert res.ok, res.detail
    assert build_outputs(res, ROSBAGS)[TOPIC_REFINED_POSES].header.frame_id == "c" * MAX_FRAME_ID_CHARS
    # the tracking decoders check it too
    depth, info, mask, poses = _demo_msgs(bag_frames)
    depth.header.frame_id = huge
    with pytest.raises(FrameError) as err:
        observation_from_messages(depth, info, mask)
    assert err.value.reason == RejectReason.BAD_FRAME_ID
    mask.header.frame_id = huge
    with pytest.raises(FrameError) as err:
        detection_from_messages(mask, poses)
    assert err.value.reason == RejectReason.BAD_FRAME_ID
    with pytest.raises(FrameError) as err:
        frame_from_messages(depth, info, mask, poses)
    assert err.value.reason == RejectReason.BAD_FRAME_ID
    assert make_header(ROSBAGS, 0, huge).frame_id == "" and make_header(ROSBAGS, 0, "cam").frame_id == "cam"


# ------------------------------------------------------------------------------------------ oversized images
class _Image(pytypes.SimpleNamespace):
    """An Image header whose data must not be touched when ``untouchable`` (a 384 MB payload never copied)."""

    @property
    def data(self):
        if self.untouchable:
            raise AssertionError("the image data was read before its header was checked")
        return self.payload


def _image(h: int, w: int, step: int, payload: bytes = b"", untouchable: bool = False) -> _Image:
    header = pytypes.SimpleNamespace(stamp=pytypes.SimpleNamespace(sec=1, nanosec=0), frame_id="cam")
    return _Image(
        header=header, height=h, width=w, step=step, encoding="16UC1", is_bigendian=0, payload=payload,
        untouchable=untouchable,
    )  # fmt: skip


def test_an_oversized_image_is_refused_from_its_header(bag_frames) -> None:
    limit = 640 * 480
    big = _image(10_000, 19_200, 38_400, untouchable=True)  # 384 MB of 16UC1 claimed
    for index in (DEPTH, MASKS):
        reason, text = arrival_problem(index, big, 0.0, 0.0, limit)
        assert reason == RejectReason.TOO_MANY_PIXELS and f"exceeds the limit {limit}" in text
    assert arrival_problem(CAMERA_INFO, big, 0.0, 0.0, limit) is None  # not an image
    reason, _ = arrival_problem(DEPTH, _image(2, 3, 6, bytes(11)), 0.0, 0.0, limit)
    assert reason == RejectReason.BAD_DATA_LENGTH
    assert arrival_problem(DEPTH, _image(2, 3, 6, bytes(12)), 0.0, 0.0, limit) is None
    assert arrival_problem(DEPTH, _image(2, 3, 6, bytes(12)), 9.0, 5.0, limit)[0] == RejectReason.STALE
    # the same limit and message as the bridge's decoder
    depth = bag_frames[0].depth
    h, w = int(depth.height), int(depth.width)
    with pytest.raises(ImageError) as info:
        image_to_depth(depth, max_pixels=h * w - 1)
    assert arrival_problem(DEPTH, depth, 0.0, 0.0, h * w - 1) == (info.value.code, str(info.value))


def test_the_node_callback_rejects_an_oversized_image_before_storing_it() -> None:
    """``RefinerNode._on_input`` on a stand-in node: the depth image is counted rejected, the mask lost, and
    neither reaches the synchroniser (so never the worker)."""
    from spore_ros.node.refiner import RefinerNode

    stored: list = []
    node = pytypes.SimpleNamespace(
        _active=True,
        counters=NodeCounters(("depth", "camera_info", "masks", "initial_poses")),
        _watchdog=pytypes.SimpleNamespace(note=lambda name: None),
        params=pytypes.SimpleNamespace(max_input_age_s=0.0, max_future_s=0.0, max_pixels=640 * 480),
        get_clock=lambda: pytypes.SimpleNamespace(now=lambda: pytypes.SimpleNamespace(nanoseconds=2_000_000_000)),
        get_logger=lambda: pytypes.SimpleNamespace(warning=lambda *a, **k: None),
        _sync=pytypes.SimpleNamespace(add=lambda *a: stored.append(a)),
    )
    node._reject = functools.partial(RefinerNode._reject, node)
    RefinerNode._on_input(node, DEPTH, _image(10_000, 19_200, 38_400, untouchable=True))
    RefinerNode._on_input(node, MASKS, _image(10_000, 19_200, 38_400, untouchable=True))
    assert stored == []
    c = node.counters
    assert c.frames_in == 1 and c.rejections[RejectReason.TOO_MANY_PIXELS] == 1
    assert c.lost_inputs["masks.too_many_pixels"] == 1
    RefinerNode._on_input(node, DEPTH, _image(2, 3, 6, bytes(12)))
    assert len(stored) == 1
