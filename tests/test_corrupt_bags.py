"""Damaged MCAP bags (cut in the middle, flipped bytes, wrong schema, missing topics) given to `spore replay`
and `spore eval`: a clear error naming the file, a non-zero exit, and what was processed before the damage is
written (replay: a finalised, readable output MCAP; eval: eval.json with the bag error)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from mcap.writer import Writer

from spore_ros.tools.bag_io import BAG_TOPICS, OUTPUT_TOPICS, BagError, iter_messages, read_frames
from spore_ros.tools.bag_writer import BagWriter
from spore_ros.tools.cli import main

DEMO_BAG = Path(__file__).resolve().parents[1] / "bags" / "demo.mcap"
FRAME_LINE = re.compile(r"^\d+ +objects +\d+ ")


@pytest.fixture(scope="module")
def demo_messages():
    msgs = list(iter_messages(DEMO_BAG))
    assert {m.topic for m in msgs} >= {BAG_TOPICS[r] for r in ("depth", "camera_info", "masks", "initial_poses")}
    return msgs


def _rewrite(path: Path, messages, skip_topics=(), retype: dict[str, object] | None = None) -> Path:
    """Copy ``messages`` into a new bag, dropping ``skip_topics`` and replacing the message of topic -> factory()."""
    with BagWriter(path) as bag:
        for m in messages:
            if m.topic in skip_topics:
                continue
            if retype and m.topic in retype:
                bag.write(m.topic, retype[m.topic](m), m.log_time_ns)
            else:
                bag.write(m.topic, m.msg, m.log_time_ns, m.typename)
    return path


def _replay(bag: Path, out: Path, capsys) -> tuple[int, str, str]:
    rc = main(["replay", str(bag), "--out", str(out), "--backend", "init"])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def _assert_output_readable(out: Path, n_frames: int) -> None:
    """The replay output is a finished MCAP with one /diagnostics per processed input frame."""
    topics = [m.topic for m in iter_messages(out)]  # raises BagError unless finalised and intact
    assert topics.count(OUTPUT_TOPICS["/diagnostics"]) == n_frames


@pytest.mark.parametrize("fraction", [0.02, 0.35, 0.6, 0.97])
def test_replay_of_a_bag_cut_anywhere_fails_clearly_and_keeps_what_it_processed(tmp_path, capsys, fraction):
    data = DEMO_BAG.read_bytes()
    bad = tmp_path / f"cut_{fraction}.mcap"
    bad.write_bytes(data[: int(len(data) * fraction)])
    out = tmp_path / "out.mcap"
    rc, text, err = _replay(bad, out, capsys)
    assert rc == 1, text
    assert str(bad) in err and ("truncated or corrupt" in err or "cannot read metadata" in err), err
    n_done = sum(1 for ln in text.splitlines() if FRAME_LINE.match(ln))
    if out.exists():
        _assert_output_readable(out, n_done)
        refined = sum(1 for _ in iter_messages(out, [OUTPUT_TOPICS["refined_poses"]]))
        assert refined == sum(1 for ln in text.splitlines() if FRAME_LINE.match(ln) and " ok" in ln)
    else:
        assert n_done == 0  # cut before the metadata: nothing to process, nothing written


def test_replay_of_a_bag_with_flipped_bytes_fails_clearly(tmp_path, capsys):
    data = bytearray(DEMO_BAG.read_bytes())
    mid = len(data) // 2
    data[mid : mid + 64] = bytes(b ^ 0xFF for b in data[mid : mid + 64])
    bad = tmp_path / "flipped.mcap"
    bad.write_bytes(bytes(data))
    out = tmp_path / "out.mcap"
    rc, text, err = _replay(bad, out, capsys)
    assert rc == 1 and str(bad) in err and "corrupt" in err, err
    _assert_output_readable(out, sum(1 for ln in text.splitlines() if FRAME_LINE.match(ln)))


def test_wrong_schema_on_an_input_topic_is_named(tmp_path, capsys, demo_messages):
    from msg_bridge.types import rosbags_types

    types = rosbags_types()
    bad = _rewrite(
        tmp_path / "wrong_type.mcap",
        demo_messages,
        retype={BAG_TOPICS["camera_info"]: lambda m: types.new("std_msgs/msg/String", data="hello")},
    )
    with pytest.raises(
        BagError, match=r"/camera_info carries std_msgs/msg/String, expected sensor_msgs/msg/CameraInfo"
    ):
        list(read_frames(bad))
    out = tmp_path / "out.mcap"
    rc, text, err = _replay(bad, out, capsys)
    assert rc == 1 and "wrong schema" in err and str(bad) in err, err
    _assert_output_readable(out, sum(1 for ln in text.splitlines() if FRAME_LINE.match(ln)))


def test_schema_that_does_not_match_the_data_is_a_corrupt_bag(tmp_path, capsys, demo_messages):
    """The channel claims sensor_msgs/Image, the bytes are a PoseArray: decoding fails, reported as corrupt."""
    from msg_bridge.types import rosbags_types

    store = rosbags_types().typestore
    bad = tmp_path / "lying_schema.mcap"
    poses = next(m for m in demo_messages if m.topic == BAG_TOPICS["initial_poses"])
    msgdef, _ = store.generate_msgdef("sensor_msgs/msg/Image")
    with open(bad, "wb") as fh:
        w = Writer(fh)
        w.start(profile="ros2", library="test")
        sid = w.register_schema("sensor_msgs/msg/Image", "ros2msg", msgdef.encode())
        cid = w.register_channel(BAG_TOPICS["depth"], "cdr", sid)
        data = bytes(store.serialize_cdr(poses.msg, poses.typename))
        w.add_message(cid, poses.log_time_ns, data[: len(data) // 3], poses.log_time_ns)
        w.finish()
    out = tmp_path / "out.mcap"
    rc, _text, err = _replay(bad, out, capsys)
    assert rc == 1 and "corrupt" in err and str(bad) in err, err
    _assert_output_readable(out, 0)


@pytest.mark.parametrize(
    "role,reason",
    [("camera_info", "missing_camera_info"), ("initial_poses", "missing_poses"), ("masks", "missing_mask")],
)
def test_missing_topic_is_an_error_after_every_frame_was_reported(tmp_path, capsys, demo_messages, role, reason):
    bad = _rewrite(tmp_path / f"no_{role}.mcap", demo_messages, skip_topics={BAG_TOPICS[role]})
    out = tmp_path / "out.mcap"
    rc, text, err = _replay(bad, out, capsys)
    assert rc == 1 and BAG_TOPICS[role] in err and "no messages on required topic" in err, err
    lines = [ln for ln in text.splitlines() if FRAME_LINE.match(ln)]
    n_frames = len({m.log_time_ns for m in demo_messages if m.topic == BAG_TOPICS["depth"]})
    assert len(lines) == n_frames and all(f"REJECTED {reason}" in ln for ln in lines), lines
    _assert_output_readable(out, n_frames)  # each rejection was published on /diagnostics


def test_eval_of_a_damaged_bag_writes_what_it_evaluated_and_exits_non_zero(tmp_path, capsys):
    data = DEMO_BAG.read_bytes()
    bad = tmp_path / "cut.mcap"
    bad.write_bytes(data[: int(len(data) * 0.6)])
    n_readable = 0
    with pytest.raises(BagError):
        for bf in read_frames(bad):
            n_readable += bf.complete
    out = tmp_path / "eval"
    rc = main(
        [
            "eval",
            str(bad),
            str(DEMO_BAG),
            "--backend",
            "init",
            "--out",
            str(out),
            "--overlays",
            "0",
            "--max-frames",
            str(n_readable + 1),
        ]
    )
    err = capsys.readouterr().err
    assert rc == 1 and str(bad) in err and "truncated or corrupt" in err, err
    rep = json.loads((out / "eval.json").read_text())
    assert len(rep["bag_errors"]) == 1 and str(bad) in rep["bag_errors"][0]
    assert rep["frames"] == n_readable + 1, rep["frames"]  # the readable frames, then the next bag went on
