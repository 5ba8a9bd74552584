"""The ``detections`` input (vision_msgs/Detection3DArray) through the pipeline: instance ids from the mask, classes
by registry name, BOP name or number, any number of instances of a class, one bad object never costing the frame,
a frame of nothing detected giving empty outputs, the detector's other results as starting hypotheses; and the /tf
output (one transform per refined object)."""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from msg_bridge import contract
from msg_bridge.detections import detections_message
from msg_bridge.diagnostics import diagnostics_to_dicts
from msg_bridge.frame import frame_from_messages
from msg_bridge.headers import stamp_to_ns
from msg_bridge.images import labels_to_image
from msg_bridge.poses import object_frame, pose_array_to_matrices, pose_to_matrix
from msg_bridge.types import rosbags_types
from spore_core.frame import CLUTTER_LABEL_BASE
from spore_core.metrics import add
from spore_core.refine.backends import make_backend
from spore_core.refine.frame_refine import FLAG_TINY_MASK, FLAG_UNKNOWN_ID
from spore_core.synthesis.scene_gen import generate_frame
from spore_ros.pipeline import PipelineParams, RefinePipeline, build_outputs
from spore_ros.tools.bag_writer import frame_messages

ROSBAGS = rosbags_types()
CLASS = 2  # 003_cracker_box: two of them stand in the scene as instances 1001 and 1002
INSTANCES = (1001, 1002, 5)


@pytest.fixture(scope="module")
def scene(registry: Any) -> Any:
    """A generated frame of two cracker boxes (instances 1001, 1002) and a mustard bottle (5), labelled by instance,
    its initial poses a few millimetres and degrees off the ground truth."""
    instances = registry.instances(INSTANCES, (CLASS, CLASS, 5))
    frame = generate_frame(instances, np.random.default_rng(3), object_ids=list(INSTANCES), noise=False)
    assert frame.object_ids.tolist() == sorted(INSTANCES)
    rng = np.random.default_rng(4)
    init = frame.gt_poses.copy()
    for T in init:
        T[:3, 3] += rng.normal(0.0, 0.006, 3)
    frame.init_poses = init
    return frame


def _messages(frame: Any, names: list[str], scores: list[float] | None = None) -> list[Any]:
    """depth, camera_info, masks, detections of ``frame`` (instance ids = its object ids, classes ``names``)."""
    bf = frame_messages(ROSBAGS, frame)
    m = len(frame.object_ids)
    det = detections_message(
        ROSBAGS,
        bf.initial_poses.header,
        frame.object_ids.tolist(),
        names,
        frame.init_poses,
        np.full(m, 0.9) if scores is None else np.asarray(scores),
        np.zeros((m, 3)),
        np.zeros((m, 3)),
    )
    return [bf.depth, bf.camera_info, bf.masks, det]


def _pipeline(registry: Any, backend: str = "icp", **params: Any) -> RefinePipeline:
    return RefinePipeline(registry, make_backend(backend, registry), PipelineParams(**params))


def test_two_instances_of_one_class_are_refined_and_come_back_with_their_ids(registry: Any, scene: Any) -> None:
    names = ["5", "003_cracker_box", "ycbv-obj_000002"]  # number, registry name, BOP name
    pipe = _pipeline(registry, "spore_icp")  # the default backend: it scores its poses by rendering
    res = pipe.process(*_messages(scene, names))
    assert res.ok, (res.reason, res.detail)
    assert res.frame.object_ids.tolist() == [5, 1001, 1002]
    assert res.frame.model_ids.tolist() == [5, CLASS, CLASS]
    assert res.per_object_flags == ["", "", ""]
    pts = [registry[int(c)].points for c in res.frame.model_ids]
    before = [add(T, G, p) for T, G, p in zip(res.frame.init_poses, scene.gt_poses, pts)]
    after = [add(T, G, p) for T, G, p in zip(res.result.poses, scene.gt_poses, pts)]
    assert np.mean(after) < 0.5 * np.mean(before), (before, after)

    out = build_outputs(res, ROSBAGS)
    dets = out[contract.TOPIC_DETECTIONS].detections
    assert [d.id for d in dets] == ["5", "1001", "1002"]
    assert [d.results[0].hypothesis.class_id for d in dets] == ["5", "003_cracker_box", "ycbv-obj_000002"]
    assert all(0.0 < d.results[0].hypothesis.score <= 1.0 for d in dets)
    tf = out[contract.TOPIC_TF].transforms
    assert [t.child_frame_id for t in tf] == ["5_5", "003_cracker_box_1001", "ycbv-obj_000002_1002"]
    header = out[contract.TOPIC_REFINED_POSES].header
    for t, T in zip(tf, res.result.poses):
        assert (t.header.frame_id, stamp_to_ns(t.header.stamp)) == (scene.frame_id, scene.stamp_ns)
        assert stamp_to_ns(header.stamp) == scene.stamp_ns
        q = t.transform.rotation
        assert np.allclose(
            [t.transform.translation.x, t.transform.translation.y, t.transform.translation.z], T[:3, 3], atol=1e-12
        )
        assert abs(abs(np.dot([q.x, q.y, q.z, q.w], _quat(T))) - 1.0) < 1e-9
    diag = diagnostics_to_dicts(out[contract.TOPIC_DIAGNOSTICS])
    assert [d["values"]["object_id"] for d in diag[1:]] == ["5", "1001", "1002"]


def _quat(T: np.ndarray) -> np.ndarray:
    from spore_core.geometry import matrix_to_quaternion

    return matrix_to_quaternion(T[:3, :3])


def test_an_instance_with_an_empty_mask_passes_through_and_the_others_are_refined(registry: Any, scene: Any) -> None:
    msgs = _messages(scene, ["006_mustard_bottle"] + ["003_cracker_box"] * 2)
    labels = scene.labels.copy()
    labels[labels == 1002] = 0  # a segmentation dropout
    msgs[2] = labels_to_image(ROSBAGS, labels, msgs[2].header, "mono16")
    res = _pipeline(registry).process(*msgs)
    assert res.ok, (res.reason, res.detail)
    assert res.per_object_flags == ["", "", FLAG_TINY_MASK]
    out = build_outputs(res, ROSBAGS)
    dets = out[contract.TOPIC_DETECTIONS].detections
    assert [d.id for d in dets] == ["5", "1001", "1002"]
    assert dets[2].results[0].hypothesis.score == 0.0  # not refined: no rendering score
    np.testing.assert_allclose(pose_to_matrix(dets[2].results[0].pose.pose), scene.init_poses[2], atol=1e-9)
    assert [t.child_frame_id for t in out[contract.TOPIC_TF].transforms] == [
        "006_mustard_bottle_5",
        "003_cracker_box_1001",
    ]


def test_a_mask_label_without_a_detection_is_clutter_and_an_unknown_class_passes_through(
    registry: Any, scene: Any
) -> None:
    msgs = _messages(scene.subset(np.array([False, True, True])), ["003_cracker_box", "no_such_object"])
    msgs[2] = labels_to_image(ROSBAGS, scene.labels, msgs[2].header, "mono16")  # 5 still in the mask
    res = _pipeline(registry).process(*msgs)
    assert res.ok, (res.reason, res.detail)
    assert res.frame.object_ids.tolist() == [1001, 1002]
    assert res.per_object_flags == ["", FLAG_UNKNOWN_ID]
    assert res.frame.clutter_ids.tolist() == [0]  # clutter of no known id
    assert not np.any(res.frame.labels == 5) and np.any(res.frame.labels == CLUTTER_LABEL_BASE)
    dets = build_outputs(res, ROSBAGS)[contract.TOPIC_DETECTIONS].detections
    assert [d.results[0].hypothesis.class_id for d in dets] == ["003_cracker_box", "no_such_object"]


@pytest.mark.parametrize(
    "change,needle",
    [
        (lambda d: setattr(d.detections[0], "id", "cracker"), "expected its integer label"),
        (lambda d: setattr(d.detections[0], "id", "0"), "expected its integer label"),
        (lambda d: setattr(d.detections[0], "id", str(CLUTTER_LABEL_BASE)), "expected its integer label"),
        (lambda d: setattr(d.detections[1], "id", d.detections[0].id), "more than once"),
        (lambda d: setattr(d.detections[2], "results", []), "has no results"),
    ],
)
def test_a_detection_without_a_usable_id_or_result_is_rejected_with_a_clear_reason(
    registry: Any, scene: Any, change: Any, needle: str
) -> None:
    msgs = _messages(scene, ["006_mustard_bottle"] + ["003_cracker_box"] * 2)
    change(msgs[3])
    pipe = _pipeline(registry, "init")
    res = pipe.process(*msgs)
    assert not res.ok and res.reason == "bad_detection" and needle in res.detail, (res.reason, res.detail)
    good = pipe.process(*_messages(scene, ["006_mustard_bottle"] + ["003_cracker_box"] * 2))
    assert good.ok, good.detail


@pytest.mark.parametrize("objects", ["detections", "initial_poses"])
def test_a_frame_with_nothing_detected_gives_empty_outputs_with_its_header(
    registry: Any, scene: Any, objects: str
) -> None:
    empty = scene.subset(np.zeros(3, bool))
    empty.labels = np.zeros_like(scene.labels)
    msgs = _messages(empty, [])
    if objects == "initial_poses":
        msgs[3] = frame_messages(ROSBAGS, empty).initial_poses
    res = _pipeline(registry).process(*msgs)
    assert res.ok, (res.reason, res.detail)
    out = build_outputs(res, ROSBAGS)
    for topic in (contract.TOPIC_REFINED_POSES, contract.TOPIC_DETECTIONS):
        assert (stamp_to_ns(out[topic].header.stamp), out[topic].header.frame_id) == (scene.stamp_ns, scene.frame_id)
    assert len(out[contract.TOPIC_REFINED_POSES].poses) == 0 and len(out[contract.TOPIC_DETECTIONS].detections) == 0
    assert contract.TOPIC_TF not in out


def test_further_results_are_starting_hypotheses_and_the_best_score_is_the_init(registry: Any, scene: Any) -> None:
    msgs = _messages(scene, ["006_mustard_bottle"] + ["003_cracker_box"] * 2)
    first = msgs[3].detections[1]  # instance 1001
    worse = copy.deepcopy(first.results[0])
    worse.hypothesis.score = 0.2
    worse.pose.pose.position.x += 0.05
    other_class = copy.deepcopy(worse)
    other_class.hypothesis.class_id = "006_mustard_bottle"
    first.results = [worse, first.results[0], other_class]  # the best is not first
    frame = frame_from_messages(*msgs, resolve_class=registry.resolve_class)
    assert frame.init_alternatives.shape == (3, 1, 4, 4)
    np.testing.assert_allclose(frame.init_poses[1], scene.init_poses[1], atol=1e-9)
    np.testing.assert_allclose(frame.init_alternatives[1, 0], pose_to_matrix(worse.pose.pose), atol=1e-12)
    assert np.isnan(frame.init_alternatives[[0, 2]]).all()
    assert frame.meta["detection_scores"][1001] == 0.9
    res = RefinePipeline(registry, make_backend("icp", registry, hypotheses=2), PipelineParams()).process(*msgs)
    assert res.ok and res.per_object_flags == ["", "", ""], (res.reason, res.detail)


def test_refined_poses_of_a_detections_frame_follow_its_object_order(registry: Any, scene: Any) -> None:
    res = _pipeline(registry, "init").process(*_messages(scene, ["006_mustard_bottle"] + ["003_cracker_box"] * 2))
    out = build_outputs(res, ROSBAGS)
    np.testing.assert_allclose(pose_array_to_matrices(out[contract.TOPIC_REFINED_POSES]), scene.init_poses, atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(st.integers(1, CLUTTER_LABEL_BASE - 1))
def test_classes_are_found_by_name_bop_name_and_number(registry: Any, number: int) -> None:
    known = number in registry
    for text in (str(number), f"obj_{number:06d}", f"ycbv-obj_{number:06d}", f" {number} "):
        assert registry.resolve_class(text) == (number if known else None), text
    if known:
        assert registry.resolve_class(registry[number].name) == number
    assert registry.resolve_class(f"obj_{number}x") is None


def test_object_frames_are_valid_tf_names() -> None:
    assert object_frame("003_cracker_box", 1001) == "003_cracker_box_1001"
    assert object_frame("my mug/blue", 7) == "my_mug_blue_7"
