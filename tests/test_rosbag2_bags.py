"""The bags spore writes are bags rosbag2 (Jazzy) accepts: every channel carries ``offered_qos_profiles`` (the QoS
of the node's contract) and ``topic_type_hash``, the summary has statistics and message indexes, and
``spore replay --out DIR/`` writes a rosbag2 bag folder (``DIR/DIR_0.mcap`` + ``metadata.yaml``) that rosbags'
rosbag2 reader opens."""

from __future__ import annotations

import shutil
from collections import Counter
from pathlib import Path

import pytest
import yaml
from mcap.reader import make_reader
from rosbags.interfaces import QosDurability, QosReliability
from rosbags.rosbag2 import Reader

from msg_bridge import contract
from msg_bridge.types import rosbags_types
from spore_ros.param_specs import RELIABILITIES, SPEC_BY_NAME
from spore_ros.tools.bag_io import BAG_TOPICS, OUTPUT_TOPICS, bag_frame_to_frame, read_frames
from spore_ros.tools.bag_writer import BagWriter, write_frames
from spore_ros.tools.cli import main
from spore_ros.tools.rosbag2_meta import DEFAULT_QOS, qos_profile, recorded_profiles

ROOT = Path(__file__).resolve().parents[1]
DEMO_BAG = ROOT / "bags" / "demo.mcap"
BE, REL = QosReliability.BEST_EFFORT, QosReliability.RELIABLE
VOL, TL = QosDurability.VOLATILE, QosDurability.TRANSIENT_LOCAL
#: what each topic must offer when played: (reliability, durability, depth)
EXPECTED_QOS = {
    "/depth": (BE, VOL, 5),
    "/camera_info": (BE, VOL, 5),
    "/masks": (BE, VOL, 5),
    "/initial_poses": (REL, VOL, 5),
    "/detections": (REL, VOL, 5),
    "/ground_truth_poses": (REL, VOL, 5),
    "/tf_static": (REL, TL, 1),
    "/diagnostics": (REL, VOL, 5),
    **dict.fromkeys(OUTPUT_TOPICS.values(), (REL, VOL, 5)),
    "/tf": (REL, VOL, 100),
}
#: sensor_msgs/msg/Image's hash as a Jazzy system reports it (`ros2 topic info -v`)
IMAGE_HASH = "RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47"


def check_mcap(path: Path, frame_topics: int) -> dict[str, int]:
    """Assert the rosbag2 channel metadata and the summary of the MCAP ``path``; topic -> message count."""
    typestore = rosbags_types().typestore
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        counts = Counter(ch.topic for _, ch, _ in reader.iter_messages())
    assert summary is not None and summary.statistics is not None
    stats = summary.statistics
    assert stats.message_count == sum(counts.values()) and stats.channel_count == len(summary.channels)
    by_id = {cid: summary.channels[cid].topic for cid in stats.channel_message_counts}
    assert {by_id[c]: n for c, n in stats.channel_message_counts.items()} == dict(counts)
    assert summary.chunk_indexes and all(ci.message_index_offsets for ci in summary.chunk_indexes)
    indexed = {cid for ci in summary.chunk_indexes for cid in ci.message_index_offsets}
    assert indexed == set(summary.channels)
    assert "rosbag2" in {m.name for m in summary.metadata_indexes}
    assert len(summary.channels) == frame_topics
    for ch in summary.channels.values():
        schema = summary.schemas[ch.schema_id]
        assert schema.encoding == "ros2msg" and ch.message_encoding == "cdr"
        (profile,) = yaml.safe_load(ch.metadata["offered_qos_profiles"])
        rel, dur, depth = EXPECTED_QOS[ch.topic]
        assert (profile["reliability"], profile["durability"], profile["depth"]) == (rel.value, dur.value, depth)
        assert profile["history"] == 1 and profile["deadline"] == {"sec": 0, "nsec": 0}
        assert ch.metadata["topic_type_hash"].startswith("RIHS01_")
        assert ch.metadata["topic_type_hash"] == typestore.hash_rihs01(schema.name)
        if schema.name == "sensor_msgs/msg/Image":
            assert ch.metadata["topic_type_hash"] == IMAGE_HASH
    return dict(counts)


def test_contract_qos_covers_every_topic_as_the_node_offers_it():
    topics = {*contract.INPUTS, *contract.OBJECT_INPUTS, *contract.OUTPUTS, *contract.OPTIONAL_OUTPUTS}
    topics |= set(contract.BAG_EXTRAS)
    assert set(contract.TOPIC_QOS) == topics
    assert {contract.bag_topic(t) for t in topics} == set(EXPECTED_QOS)
    assert {q.reliability for q in contract.TOPIC_QOS.values()} <= set(RELIABILITIES)
    depth = SPEC_BY_NAME["outputs.qos_depth"].default  # the node's publishers: reliable, volatile, this depth
    for t in (*contract.OUTPUTS, *contract.OPTIONAL_OUTPUTS):
        want = ("reliable", "volatile", 100 if t == contract.TOPIC_TF else depth)  # /tf as tf2's broadcaster
        assert contract.TOPIC_QOS[t] == want, t


def test_written_bags_carry_rosbag2_channel_metadata_and_a_full_summary(bag_frames, tmp_path):
    """What `spore make-bag` and `spore convert` write (write_frames)."""
    path = tmp_path / "made.mcap"
    write_frames(path, [bag_frame_to_frame(bf) for bf in bag_frames[:2]], dataset="t", scene="s", init_source="t")
    counts = check_mcap(path, frame_topics=6)
    assert counts == {**{BAG_TOPICS[r]: 2 for r in contract.INPUTS}, "/ground_truth_poses": 2, "/tf_static": 1}


def _rosbag2_topics(folder: Path) -> dict[str, tuple]:
    """topic -> (type, message count, reliability, durability, depth) as rosbags' rosbag2 reader sees them."""
    with Reader(folder) as reader:
        out = {}
        for c in reader.connections:
            (q,) = c.ext.offered_qos_profiles
            out[c.topic] = (c.msgtype, c.msgcount, q.reliability, q.durability, q.depth)
        assert reader.message_count == sum(v[1] for v in out.values())
    return out


def test_replay_into_a_folder_writes_a_rosbag2_bag(tmp_path, capsys):
    folder = tmp_path / "rb"
    argv = ["replay", str(DEMO_BAG), "--backend", "init", "--max-frames", "2", "--out"]
    assert main([*argv, f"{folder}/"]) == 0, capsys.readouterr().err
    assert sorted(p.name for p in folder.iterdir()) == ["metadata.yaml", "rb_0.mcap"]
    # every topic but the other objects input and /tf ('init' refines nothing, so no object gets a frame)
    counts = check_mcap(folder / "rb_0.mcap", frame_topics=len(EXPECTED_QOS) - 2)
    topics = _rosbag2_topics(folder)
    typestore = rosbags_types().typestore
    for topic, (typename, n, rel, dur, depth) in topics.items():
        assert (n, rel, dur, depth) == (counts[topic], *EXPECTED_QOS[topic]), topic
        assert typename in typestore.types
    assert set(topics) == set(EXPECTED_QOS) - {"/detections", "/tf"}
    assert topics["/tf_static"][1] == 1 and topics["/depth"][1] == 2
    info = yaml.safe_load((folder / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["version"] == 9 and info["storage_identifier"] == "mcap" and info["ros_distro"] == "jazzy"
    assert info["relative_file_paths"] == ["rb_0.mcap"] and info["files"][0]["path"] == "rb_0.mcap"
    assert info["message_count"] == sum(counts.values()) == info["files"][0]["message_count"]
    listed = {t["topic_metadata"]["name"]: t["topic_metadata"] for t in info["topics_with_message_count"]}
    assert listed["/depth"]["type_description_hash"] == IMAGE_HASH
    assert len(list(read_frames(folder / "rb_0.mcap"))) == 2
    # an existing bag folder (named without the /) is replaced whole, nothing left beside it
    assert main([*argv[:-2], "1", "--out", str(folder)]) == 0
    assert _rosbag2_topics(folder)["/depth"][1] == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rb"]


def test_replay_folder_output_refuses_other_folders_and_its_input(tmp_path, capsys):
    other = tmp_path / "notes"
    other.mkdir()
    (other / "keep.txt").write_text("mine")
    rc = main(["replay", str(DEMO_BAG), "--out", str(other), "--backend", "init"])
    err = capsys.readouterr().err
    assert rc == 1 and err.count("\n") == 1 and "not a rosbag2 bag" in err and str(other) in err, err
    assert [p.name for p in other.iterdir()] == ["keep.txt"]
    bag_dir = tmp_path / "bag"
    bag_dir.mkdir()
    (bag_dir / "metadata.yaml").write_text("x")
    shutil.copyfile(DEMO_BAG, bag_dir / "bag_0.mcap")
    rc = main(["replay", str(bag_dir / "bag_0.mcap"), "--out", f"{bag_dir}/", "--backend", "init"])
    err = capsys.readouterr().err
    assert rc == 2 and "is the input" in err, err
    assert (bag_dir / "bag_0.mcap").read_bytes() == DEMO_BAG.read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bag", "notes"]


def test_a_copied_topic_keeps_the_qos_its_bag_recorded(bag_frames, tmp_path):
    types = rosbags_types()
    src = tmp_path / "in.mcap"
    latched = yaml.safe_dump([qos_profile(contract.TopicQos("best_effort", "transient_local", 3))])
    String = types.cls("std_msgs/msg/String")
    with BagWriter(src, types) as bag:
        bag.write("/recorded", String(data="a"), bag_frames[0].stamp_ns, recorded={"offered_qos_profiles": latched})
        bag.write("/unknown", String(data="b"), bag_frames[0].stamp_ns)
        for role, msg in bag_frames[0].messages():
            bag.write(BAG_TOPICS[role], msg, bag_frames[0].stamp_ns)
    out = tmp_path / "out"
    assert main(["replay", str(src), "--out", f"{out}/", "--backend", "init"]) == 0
    topics = _rosbag2_topics(out)
    assert topics["/recorded"][2:] == (BE, TL, 3)
    assert topics["/unknown"][2:] == (REL, VOL, DEFAULT_QOS.depth)
    assert topics["/depth"][2:] == EXPECTED_QOS["/depth"]


@pytest.mark.parametrize(
    "text", ["a: &x [1]\nb: *x", "just text", "- {history: 1}", "[" * 100 + "]" * 100, "- " + "x" * 10]
)
def test_recorded_qos_that_is_not_a_profile_list_is_not_kept(text):
    assert recorded_profiles(text) is None
    good = yaml.safe_dump([qos_profile(DEFAULT_QOS)])
    assert recorded_profiles(good) == [qos_profile(DEFAULT_QOS)]


def test_a_bag_folder_is_replaced_only_when_complete(tmp_path):
    from spore_ros.tools.output_paths import AtomicFolder, OutputError

    target = tmp_path / "bag"
    target.mkdir()
    (target / "metadata.yaml").write_text("previous")
    leftover = tmp_path / "bag.tmp"  # a killed run's temporary folder: plain files, written over
    leftover.mkdir()
    (leftover / "bag_0.mcap.tmp").write_bytes(b"partial")
    out = AtomicFolder(target)
    (out.tmp / "metadata.yaml").write_text("new")
    out.discard()  # an aborted write leaves the previous bag as it was
    assert (target / "metadata.yaml").read_text() == "previous" and not leftover.exists()
    out = AtomicFolder(target)
    (out.tmp / "metadata.yaml").write_text("new")
    out.commit()
    assert (target / "metadata.yaml").read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bag"]
    (tmp_path / "bag.tmp" / "sub").mkdir(parents=True)  # not something this tool leaves: refused, kept
    with pytest.raises(OutputError, match="bag.tmp exists and is not a folder this tool left"):
        AtomicFolder(target)
    assert (tmp_path / "bag.tmp" / "sub").is_dir()
