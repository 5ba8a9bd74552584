"""The grasping stack's messages, live: a separate rclpy process sends ``detections`` (vision_msgs/
Detection3DArray, built into the venv by ``make install``) to the refiner process and reads ``refined_detections``
and ``/tf`` back: the same ids and class ids, two instances of one class, an emptied mask costing only its object,
one transform per refined instance with the input stamp and the depth's frame, an empty frame giving empty outputs
with its stamp."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from ros_harness import now_ns, refiner_session, stamp_ns

from msg_bridge import contract
from msg_bridge.detections import detections_message
from msg_bridge.frame import mask_ids
from msg_bridge.images import image_to_labels, labels_to_image
from msg_bridge.poses import pose_to_matrix
from msg_bridge.types import RCLPY_TYPES
from spore_core.metrics import add
from spore_core.synthesis.scene_gen import generate_frame
from spore_ros.tools.bag_writer import frame_messages

pytestmark = [pytest.mark.ros, pytest.mark.slow]
TIMEOUT_S = 60.0
CLASS_NAMES = {5: "ycbv-obj_000005", 1001: "003_cracker_box", 1002: "003_cracker_box"}


@pytest.fixture(scope="module")
def scene(registry: Any) -> Any:
    """Two cracker boxes (instances 1001, 1002) and a mustard bottle (5), initial poses a few millimetres off."""
    instances = registry.instances([5, 1001, 1002], [5, 2, 2])
    frame = generate_frame(instances, np.random.default_rng(3), object_ids=[5, 1001, 1002], noise=False)
    rng = np.random.default_rng(4)
    frame.init_poses = frame.gt_poses.copy()
    frame.init_poses[:, :3, 3] += rng.normal(0.0, 0.006, (3, 3))
    return frame


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> Any:
    record = {
        contract.TOPIC_DETECTIONS: contract.OPTIONAL_OUTPUTS[contract.TOPIC_DETECTIONS],
        contract.TOPIC_TF: contract.OPTIONAL_OUTPUTS[contract.TOPIC_TF],
    }
    with refiner_session(
        tmp_path_factory.mktemp("detections"),
        ["-p", "inputs.objects:=detections", "-p", "outputs.marker_mode:=none"],
        objects="detections",
        record=record,
    ) as (harness, proc):
        yield harness, proc


def _send(harness: Any, frame: Any, stamp: int, keep: list[int] | None = None, labels: Any = None) -> None:
    """Publish ``frame`` stamped ``stamp`` as depth, camera_info, masks (``labels`` instead when given) and
    detections of the objects ``keep`` (default all)."""
    frame.stamp_ns = stamp
    bf = frame_messages(RCLPY_TYPES, frame)
    if labels is not None:
        bf.masks = labels_to_image(RCLPY_TYPES, labels, bf.masks.header, "mono16")
    idx = list(range(len(frame.object_ids))) if keep is None else keep
    ids = [int(frame.object_ids[i]) for i in idx]
    m = len(idx)
    det = detections_message(
        RCLPY_TYPES,
        bf.initial_poses.header,
        ids,
        [CLASS_NAMES[i] for i in ids],
        frame.init_poses[idx] if m else np.zeros((0, 4, 4)),
        np.full(m, 0.8),
        np.zeros((m, 3)),
        np.zeros((m, 3)),
    )
    harness.publish({"depth": bf.depth, "camera_info": bf.camera_info, "masks": bf.masks, "detections": det})


def _answer(harness: Any, topic: str, stamp: int) -> Any:
    msgs = harness.recorded[topic]
    return harness.wait(
        lambda: next((m for m in msgs if _stamp_of(m) == stamp), None), TIMEOUT_S, f"{topic} of frame {stamp}"
    )


def _stamp_of(msg: Any) -> int | None:
    if hasattr(msg, "header"):
        return stamp_ns(msg)
    return stamp_ns(msg.transforms[0]) if msg.transforms else None


def test_detections_come_back_with_their_ids_classes_and_a_tf_frame_each(session: Any, scene: Any, registry: Any):
    harness, _ = session
    stamp = now_ns()
    harness.publish_until(
        lambda: _send(harness, scene, stamp),
        lambda: any(_stamp_of(m) == stamp for m in harness.recorded[contract.TOPIC_DETECTIONS]),
        "refined_detections",
        every_s=5.0,
        timeout_s=TIMEOUT_S,
    )
    out = _answer(harness, contract.TOPIC_DETECTIONS, stamp)
    assert out.header.frame_id == scene.frame_id
    assert [d.id for d in out.detections] == ["5", "1001", "1002"]
    assert [d.results[0].hypothesis.class_id for d in out.detections] == [CLASS_NAMES[i] for i in (5, 1001, 1002)]
    classes = [5, 2, 2]
    for d, gt, init, c in zip(out.detections, scene.gt_poses, scene.init_poses, classes):
        assert d.results[0].hypothesis.score > 0.0
        refined = pose_to_matrix(d.results[0].pose.pose)
        assert add(refined, gt, registry[c].points) < add(init, gt, registry[c].points)
    tf = _answer(harness, contract.TOPIC_TF, stamp)
    assert [t.child_frame_id for t in tf.transforms] == [
        "ycbv-obj_000005_5",
        "003_cracker_box_1001",
        "003_cracker_box_1002",
    ]
    assert all(t.header.frame_id == scene.frame_id and stamp_ns(t) == stamp for t in tf.transforms)


def test_an_emptied_mask_costs_only_its_object(session: Any, scene: Any) -> None:
    harness, _ = session
    stamp = now_ns()
    labels = scene.labels.copy()
    labels[labels == 1001] = 0
    harness.publish_until(
        lambda: _send(harness, scene, stamp, labels=labels),
        lambda: any(_stamp_of(m) == stamp for m in harness.recorded[contract.TOPIC_DETECTIONS]),
        "refined_detections",
        every_s=5.0,
        timeout_s=TIMEOUT_S,
    )
    out = _answer(harness, contract.TOPIC_DETECTIONS, stamp)
    assert [d.id for d in out.detections] == ["5", "1001", "1002"]
    assert [d.results[0].hypothesis.score > 0.0 for d in out.detections] == [True, False, True]
    tf = _answer(harness, contract.TOPIC_TF, stamp)
    assert [t.child_frame_id for t in tf.transforms] == ["ycbv-obj_000005_5", "003_cracker_box_1002"]


def test_a_frame_with_nothing_detected_gives_empty_outputs_with_its_stamp(session: Any, scene: Any) -> None:
    harness, _ = session
    stamp = now_ns()
    empty = np.zeros_like(scene.labels)
    harness.publish_until(
        lambda: _send(harness, scene, stamp, keep=[], labels=empty),
        lambda: harness.poses_at(stamp) is not None,
        "refined_poses",
        every_s=5.0,
        timeout_s=TIMEOUT_S,
    )
    assert len(harness.poses_at(stamp).poses) == 0 and harness.poses_at(stamp).header.frame_id == scene.frame_id
    out = _answer(harness, contract.TOPIC_DETECTIONS, stamp)
    assert len(out.detections) == 0 and out.header.frame_id == scene.frame_id


def test_replay_bags_carry_refined_detections_and_tf(tmp_path: Path) -> None:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    from spore_ros.tools.cli import main

    out = tmp_path / "replayed.mcap"
    demo = Path(__file__).resolve().parents[1] / "bags" / "demo.mcap"
    assert main(["replay", str(demo), "--out", str(out), "--backend", "icp", "--max-frames", "2"]) == 0
    seen: dict[str, list[Any]] = {}
    with open(out, "rb") as fh:
        for _, channel, _, decoded in make_reader(fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            seen.setdefault(channel.topic, []).append(decoded)
    dets, tfs = seen["/refined_detections"], seen["/tf"]
    assert len(dets) == 2 and len(tfs) == 2
    for d, t in zip(dets, tfs):
        position = {x.id: x.results[0].pose.pose.position for x in d.detections}
        assert t.transforms
        for tr in t.transforms:  # the refined pose of that detection, stamped as it
            p, q = position[tr.child_frame_id.rsplit("_", 1)[1]], tr.transform.translation
            assert (p.x, p.y, p.z) == (q.x, q.y, q.z)
            assert (tr.header.stamp.sec, tr.header.stamp.nanosec) == (d.header.stamp.sec, d.header.stamp.nanosec)


def test_a_recording_of_detections_replays_with_inputs_objects_detections(tmp_path: Path, bag_frames: list) -> None:
    """A bag recorded from a detector that publishes vision_msgs/Detection3DArray on /detections (no
    /initial_poses): `spore replay --params` with inputs.objects: detections refines it, writes the detections back
    under /detections and the refined ones beside them, and scores against its ground truth."""
    from mcap.reader import make_reader

    from msg_bridge.poses import pose_array_to_matrices
    from msg_bridge.types import rosbags_types
    from spore_ros.tools.bag_writer import BagWriter
    from spore_ros.tools.cli import main

    types = rosbags_types()
    recorded = tmp_path / "detector.mcap"
    with BagWriter(recorded, types) as out:
        for bf in bag_frames[:2]:
            ids = mask_ids(image_to_labels(bf.masks))
            m = len(ids)
            det = detections_message(
                types,
                bf.initial_poses.header,
                ids.tolist(),
                [str(i) for i in ids],
                pose_array_to_matrices(bf.initial_poses),
                np.full(m, 0.7),
                np.zeros((m, 3)),
                np.zeros((m, 3)),
            )
            for topic, msg in (("/depth", bf.depth), ("/camera_info", bf.camera_info), ("/masks", bf.masks)):
                out.write(topic, msg, bf.stamp_ns)
            out.write("/detections", det, bf.stamp_ns)
            out.write("/ground_truth_poses", bf.ground_truth_poses, bf.stamp_ns)
    params = tmp_path / "detections.yaml"
    params.write_text("spore_refiner:\n  ros__parameters:\n    inputs.objects: detections\n")
    replayed = tmp_path / "replayed.mcap"
    argv = ["replay", str(recorded), "--out", str(replayed), "--backend", "icp", "--params", str(params)]
    assert main(argv) == 0
    counts: dict[str, int] = {}
    with open(replayed, "rb") as fh:
        for _, channel, _ in make_reader(fh).iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    assert counts["/detections"] == counts["/refined_detections"] == counts["/refined_poses"] == 2, counts
    assert "/initial_poses" not in counts
    assert main(["replay", str(recorded), "--out", str(tmp_path / "wrong.mcap"), "--backend", "init"]) == 1
