"""Every bag the project writes decodes with both ROS 2 decoders, topic by topic: ``mcap_ros2`` (the MCAP
project's, which parses the ``ros2msg`` schema text as Foxglove does) and ``rosbags`` (our reader), with equal
values. Bags: ``spore make-bag``, ``spore convert ycbv`` / ``bop``, ``spore replay`` outputs and the shipped
``bags/demo.mcap``."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from test_convert import _ycbv_folder

from msg_bridge import contract
from msg_bridge.diagnostics import diagnostics_to_dicts
from spore_core.datasets.bop_io import write_bop_scene
from spore_ros.tools.bag_io import BAG_TOPICS, OUTPUT_TOPICS, read_frames
from spore_ros.tools.cli import main

DEMO_BAG = Path(__file__).resolve().parents[1] / "bags" / "demo.mcap"
INPUT_TOPICS = {BAG_TOPICS[r] for r in (*contract.INPUTS, contract.GROUND_TRUTH)} | {contract.TF_STATIC}


def _typestore():
    """A Jazzy store of this test's own, plus the vision_msgs 4.1 definitions (no rosbags store has them)."""
    from rosbags.typesys import Stores, get_typestore

    from msg_bridge.vision_msgs_defs import register

    store = get_typestore(Stores.ROS2_JAZZY)
    assert register(store)
    return store


def _assert_same(mine: Any, theirs: Any, where: str, store: Any) -> None:
    """``mine`` (mcap_ros2) equals ``theirs`` (rosbags), field by field, arrays element by element."""
    msgtype = getattr(theirs, "__msgtype__", None)
    if msgtype is not None:
        names = [f[0] for f in store.fielddefs[msgtype][1]]  # fields without the constants
        assert list(mine.__slots__) == names, f"{where}: fields {mine.__slots__} != {names}"
        for name in names:
            _assert_same(getattr(mine, name), getattr(theirs, name), f"{where}.{name}", store)
    elif isinstance(theirs, np.ndarray):
        got = np.frombuffer(mine, theirs.dtype) if isinstance(mine, bytes) else np.asarray(mine, theirs.dtype)
        np.testing.assert_array_equal(got, theirs, err_msg=where)
    elif isinstance(theirs, list):
        assert len(mine) == len(theirs), f"{where}: {len(mine)} != {len(theirs)} elements"
        for i, (a, b) in enumerate(zip(mine, theirs)):
            _assert_same(a, b, f"{where}[{i}]", store)
    else:
        assert mine == theirs or (mine != mine and theirs != theirs), f"{where}: {mine!r} != {theirs!r}"


def decode_both(path: Path) -> dict[str, list[tuple[Any, Any]]]:
    """topic -> [(mcap_ros2 message, rosbags message)] of every message, after checking that each schema is
    ROS 2 ``ros2msg`` text, every channel decodes and both decoders agree on every value."""
    store = _typestore()
    out: dict[str, list[tuple[Any, Any]]] = {}
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
            assert channel.message_encoding == "cdr"
            theirs = store.deserialize_cdr(message.data, schema.name)
            _assert_same(decoded, theirs, f"{path.name} {channel.topic} @{message.log_time}", store)
            out.setdefault(channel.topic, []).append((decoded, theirs))
    for schema in summary.schemas.values():
        assert schema.encoding == "ros2msg", f"{path.name}: {schema.name} schema is {schema.encoding}"
        lines = [ln.split() for ln in schema.data.decode().splitlines()]
        types = {ln[0] for ln in lines if ln and not ln[0].startswith(("#", "=", "MSG:"))}
        assert not types & {"time", "duration"}, f"{path.name}: {schema.name} uses ROS 1 time/duration"
    assert sorted(out) == sorted(c.topic for c in summary.channels.values()), "a channel without messages"
    assert sum(map(len, out.values())) == summary.statistics.message_count
    return out


def _stamp(header: Any) -> int:
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


def _check_inputs(path: Path, decoded: dict[str, list[tuple[Any, Any]]]) -> None:
    """The input topics hold one message per frame, stamped as :func:`read_frames` groups them."""
    assert set(decoded) >= INPUT_TOPICS, f"{path.name}: topics {sorted(decoded)}"
    stamps = [bf.stamp_ns for bf in read_frames(path)]
    for role in (*contract.INPUTS, contract.GROUND_TRUTH):
        assert [_stamp(m.header) for m, _ in decoded[BAG_TOPICS[role]]] == stamps, role
    for (depth, _), (masks, _), (info, _) in zip(decoded["/depth"], decoded["/masks"], decoded["/camera_info"]):
        assert depth.encoding in ("16UC1", "32FC1") and masks.encoding == "mono16"
        assert (depth.height, depth.width) == (masks.height, masks.width) == (info.height, info.width)
        assert len(depth.data) == depth.step * depth.height
    ((tf, _),) = decoded[contract.TF_STATIC]
    assert tf.transforms[0].child_frame_id == decoded["/depth"][0][0].header.frame_id


@pytest.fixture(scope="module")
def made_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("make_bag") / "made.mcap"
    assert main(["make-bag", "--out", str(out), "--frames", "2", "--seed", "3", "--max-objects", "4"]) == 0
    return out


def test_make_bag_decodes_with_both(made_bag: Path) -> None:
    decoded = decode_both(made_bag)
    assert set(decoded) == INPUT_TOPICS
    _check_inputs(made_bag, decoded)


def test_demo_bag_decodes_with_both() -> None:
    decoded = decode_both(DEMO_BAG)
    assert set(decoded) == INPUT_TOPICS
    _check_inputs(DEMO_BAG, decoded)


def test_convert_ycbv_and_bop_decode_with_both(ycbv_frames, tmp_path: Path) -> None:
    data, posecnn = _ycbv_folder(tmp_path / "ycbv", ycbv_frames)
    assert (
        main(["convert", "ycbv", str(data), "--out", str(tmp_path / "y"), "--posecnn", str(posecnn), "--no-progress"])
        == 0
    )
    write_bop_scene(tmp_path / "bop" / "000048", ycbv_frames)
    assert main(["convert", "bop", str(tmp_path / "bop"), "--out", str(tmp_path / "b"), "--no-progress"]) == 0
    bags = sorted((tmp_path / "y").glob("*.mcap")) + sorted((tmp_path / "b").glob("*.mcap"))
    assert [b.name for b in bags] == ["0001.mcap", "0002.mcap", "000048.mcap"]
    for bag in bags:
        decoded = decode_both(bag)
        assert set(decoded) == INPUT_TOPICS
        _check_inputs(bag, decoded)
    ((_, depth),) = decode_both(bags[1])["/depth"]  # 0002: one frame, YCB-V's 0.1 mm depth kept in 32FC1
    assert depth.encoding == "32FC1" and (depth.height, depth.width) == ycbv_frames[2].size


@pytest.mark.parametrize("backend", ["icp", "init"])
@pytest.mark.slow
def test_replay_outputs_decode_with_both(made_bag: Path, backend: str, tmp_path: Path) -> None:
    out = tmp_path / f"replayed_{backend}.mcap"
    assert main(["replay", str(made_bag), "--out", str(out), "--backend", backend]) == 0
    decoded = decode_both(out)
    every_output = {**contract.OUTPUTS, **contract.OPTIONAL_OUTPUTS}  # replays build the optional ones too
    if backend == "init":  # /tf carries refined objects only
        every_output.pop(contract.TOPIC_TF)
    outputs = {OUTPUT_TOPICS[t] for t in every_output}
    assert set(decoded) == INPUT_TOPICS | outputs, sorted(decoded)
    _check_inputs(out, decoded)
    for topic, typename in every_output.items():  # typed as the contract says, one message per frame
        msgs = decoded[OUTPUT_TOPICS[topic]]
        assert len(msgs) == len(decoded["/depth"]), topic
        assert all(type(m).__name__ == typename.rsplit("/", 1)[1] and r.__msgtype__ == typename for m, r in msgs)
    stamps = [_stamp(m.header) for m, _ in decoded["/depth"]]
    for topic in (
        OUTPUT_TOPICS[contract.TOPIC_REFINED_POSES],
        OUTPUT_TOPICS[contract.TOPIC_DIAGNOSTICS],
        OUTPUT_TOPICS[contract.TOPIC_DETECTIONS],
    ):
        assert [_stamp(m.header) for m, _ in decoded[topic]] == stamps, topic
    for (pose_in, _), (pose_out, _) in zip(decoded["/initial_poses"], decoded["/refined_poses"]):
        assert len(pose_in.poses) == len(pose_out.poses) >= 1
    for (pose_in, _), (diag, theirs) in zip(decoded["/initial_poses"], decoded["/diagnostics"]):
        dicts = diagnostics_to_dicts(diag)
        assert dicts == diagnostics_to_dicts(theirs)
        assert [d["name"] for d in dicts].count(contract.NODE_NAME) == 1 and len(dicts) == 1 + len(pose_in.poses)
        node = next(d for d in dicts if d["name"] == contract.NODE_NAME)["values"]
        assert node["backend"] == backend
        assert all(
            {"object_id", "plausibility", "score"} <= set(d["values"]) for d in dicts if d["name"] != contract.NODE_NAME
        )
    assert all(m.markers for m, _ in decoded[OUTPUT_TOPICS[contract.TOPIC_MARKERS]])
    assert all(m.header.frame_id and m.ns for m, _ in decoded[OUTPUT_TOPICS[contract.TOPIC_PLANE]])
