"""`spore make-bag` and `spore replay` end to end on bags written into tmp_path and the bundled demo bag."""

from __future__ import annotations

import re
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from msg_bridge.diagnostics import diagnostics_to_dicts
from msg_bridge.poses import pose_array_to_matrices
from spore_ros.tools.bag_io import (
    BAG_TOPICS,
    OUTPUT_TOPICS,
    BagError,
    bag_frame_to_frame,
    iter_messages,
    read_frames,
    read_metadata,
)
from spore_ros.tools.bag_writer import write_frames
from spore_ros.tools.cli import main

DEMO_BAG = Path(__file__).resolve().parents[1] / "bags" / "demo.mcap"
FRAME_LINE = re.compile(r"^\d+ +objects +\d+ ")


def test_demo_bag_is_small_and_complete():
    assert DEMO_BAG.stat().st_size < 5e6
    meta = read_metadata(DEMO_BAG)
    assert meta["spore.bag"][0]["dataset"] == "ycbv-generated"
    frames = list(read_frames(DEMO_BAG))
    assert len(frames) == int(meta["spore.bag"][0]["frames"]) >= 2
    stamps = [f.stamp_ns for f in frames]
    assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)
    for bf in frames:
        f = bag_frame_to_frame(bf)
        assert f.gt_poses is not None and f.gt_poses.shape == f.init_poses.shape == (len(f.object_ids), 4, 4)
        assert bf.depth.encoding == "16UC1" and bf.masks.encoding == "mono16"
        assert bf.meta["object_ids"] == ",".join(map(str, f.object_ids))
    topics = Counter(m.topic for m in iter_messages(DEMO_BAG))
    assert topics[BAG_TOPICS["tf_static"]] == 1


def test_replay_writes_every_topic_and_reports_auc(tmp_path, capsys):
    out = tmp_path / "out.mcap"
    rc = main(
        [
            "replay",
            str(DEMO_BAG),
            "--out",
            str(out),
            "--backend",
            "icp",
            "--max-frames",
            "2",
            "--params",
            str(Path(__file__).resolve().parents[1] / "config" / "refiner.yaml"),
        ]
    )
    text = capsys.readouterr().out
    assert rc == 0, text
    lines = [ln for ln in text.splitlines() if FRAME_LINE.match(ln)]
    assert len(lines) == 2 and all(" ok" in ln and "mean AD change" in ln for ln in lines)
    assert "ADD" in text and "init" in text and "icp" in text
    counts = Counter(m.topic for m in iter_messages(out))
    for role in ("depth", "camera_info", "masks", "initial_poses", "ground_truth_poses"):
        assert counts[BAG_TOPICS[role]] == 2
    for topic in OUTPUT_TOPICS.values():
        assert counts[topic] == 2, (topic, counts)
    assert counts[BAG_TOPICS["tf_static"]] == 1
    inputs = {m.log_time_ns: m.msg for m in iter_messages(out, [BAG_TOPICS["initial_poses"]])}
    for m in iter_messages(out, [OUTPUT_TOPICS["refined_poses"]]):
        assert len(m.msg.poses) == len(inputs[m.log_time_ns].poses)
        assert m.msg.header.frame_id == inputs[m.log_time_ns].header.frame_id
        assert np.all(np.isfinite(pose_array_to_matrices(m.msg)))
    diags = [diagnostics_to_dicts(m.msg) for m in iter_messages(out, ["/diagnostics"])]
    assert all(d[0]["values"]["backend"] == "icp" for d in diags)
    assert "spore.replay" in read_metadata(out)


def test_replay_of_a_truncated_bag_keeps_what_it_processed(tmp_path, capsys):
    data = DEMO_BAG.read_bytes()
    # cut inside the last frame: the first frames stay readable
    bad = tmp_path / "truncated.mcap"
    bad.write_bytes(data[: int(len(data) * 0.9)])
    out = tmp_path / "out.mcap"
    rc = main(["replay", str(bad), "--out", str(out), "--backend", "init"])
    captured = capsys.readouterr()
    assert rc == 1
    assert str(bad) in captured.err and "truncated or corrupt" in captured.err
    n_done = sum(1 for ln in captured.out.splitlines() if FRAME_LINE.match(ln))
    assert n_done >= 1
    assert sum(1 for _ in iter_messages(out, [OUTPUT_TOPICS["refined_poses"]])) == n_done


def test_bag_errors_name_the_file(tmp_path):
    missing = tmp_path / "nope.mcap"
    with pytest.raises(BagError, match="nope.mcap: no such bag"):
        list(read_frames(missing))
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not a bag at all")
    with pytest.raises(BagError, match="junk.mcap: not an MCAP"):
        list(iter_messages(junk))
    assert main(["replay", str(junk), "--out", str(tmp_path / "o.mcap")]) == 1


def test_frames_round_trip_through_a_bag(tmp_path):
    frames = [bag_frame_to_frame(bf) for bf in read_frames(DEMO_BAG)][:2]
    path = tmp_path / "copy.mcap"
    write_frames(path, frames, dataset="t", scene="s", init_source="test")
    back = [bag_frame_to_frame(bf) for bf in read_frames(path)]
    assert len(back) == 2
    for a, b in zip(frames, back):
        np.testing.assert_array_equal(a.depth, b.depth)
        np.testing.assert_array_equal(a.labels, b.labels)
        np.testing.assert_allclose(a.init_poses, b.init_poses, atol=1e-12)
        np.testing.assert_allclose(a.gt_poses, b.gt_poses, atol=1e-12)
        assert a.stamp_ns == b.stamp_ns and a.frame_id == b.frame_id
    with pytest.raises(ValueError, match="strictly increase"):
        write_frames(tmp_path / "x.mcap", frames[::-1], dataset="t", scene="s", init_source="test")


@pytest.mark.slow
def test_make_bag_command(tmp_path, capsys):
    out = tmp_path / "made.mcap"
    assert main(["make-bag", "--out", str(out), "--frames", "1", "--seed", "3"]) == 0
    assert "wrote 1 frames" in capsys.readouterr().out
    (bf,) = list(read_frames(out))
    f = bag_frame_to_frame(bf)
    assert len(f.object_ids) >= 1 and f.gt_poses is not None
    assert set(np.unique(f.labels)) - {0} == set(f.object_ids.tolist())
    from test_rosbag2_bags import check_mcap

    check_mcap(out, frame_topics=6)  # every channel with rosbag2's QoS and type hash, a full summary


def test_reader_learns_unknown_types_from_the_bag_schemas():
    from rosbags.typesys import Stores, get_typestore

    from msg_bridge.types import MsgTypes

    empty = MsgTypes("rosbags", get_typestore(Stores.EMPTY))
    frames = list(read_frames(DEMO_BAG, types=empty))
    assert frames and all(bf.complete for bf in frames)
    np.testing.assert_array_equal(
        bag_frame_to_frame(frames[0]).labels, bag_frame_to_frame(next(read_frames(DEMO_BAG))).labels
    )


def test_demo_replays_the_bundled_bag_with_the_replay_defaults(tmp_path, capsys):
    """``spore demo`` (what ``make demo`` runs) is ``spore replay`` of the bundled bag with every replay option at
    its default: a replay option added later reaches it without the demo naming it."""
    out = tmp_path / "demo_refined.mcap"
    assert main(["demo", "--out", str(out), "--backend", "init"]) == 0
    printed = capsys.readouterr().out
    assert "backend 'init'" in printed and "Foxglove" in printed and out.stat().st_size > 0
