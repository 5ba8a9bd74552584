"""Tracking instances (spore_core.tracking with ``Frame.class_ids``): two objects of one class keep their ids and
class between detections, and a detection that swaps their identities is flagged ``identity_swap`` (not reported
OK) until a detection agrees with the tracks again. On a generated sequence (spore_core.synthesis.sequence) of
two mugs and a sugar box, with a backend that returns each object's ground truth (what is tested is the tracking)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from test_tracking import _observation

from spore_core.frame import Frame
from spore_core.geometry import make_pose
from spore_core.refine.frame_refine import FLAG_IDENTITY_SWAP, refine_frame
from spore_core.refiner_api import RefineResult
from spore_core.tracking.identity import identity_swaps
from spore_core.tracking.stage import IDENTITY_SWAP, TrackingStage
from spore_core.tracking.state import REINITIALISED, TRACKING, TrackingParams
from spore_core.tracking.tracker import Tracker

MUG, SUGAR_BOX = 14, 3
INSTANCES, CLASSES = np.array([1001, 1002, 1003]), np.array([MUG, MUG, SUGAR_BOX])
NAMES = {1001: "mug", 1002: "mug", 1003: "sugar_box"}


@pytest.fixture(scope="module")
def mugs(registry):
    """12 frames (320 x 240) of two mugs (instances 1001, 1002) and a sugar box (1003), detections every 4th."""
    from spore_core.synthesis.sequence import SequenceConfig, generate_sequence

    cfg = SequenceConfig(n_frames=12, detect_every=4, scale=0.5, n_objects=(3, 3), orbit_deg_s=30.0)
    seq = generate_sequence(registry.instances(INSTANCES, CLASSES), 3, cfg)
    for f in seq.frames:
        assert f.object_ids.tolist() == INSTANCES.tolist()
    return seq


def _detection(f: Frame, swap: bool = False) -> Frame:
    """Frame ``f`` as a detections input gives it: its mask, poses at the ground truth, classes and names; with
    ``swap`` the two mugs' masks and poses swapped (:func:`spore_core.synthesis.sequence.swap_identities`)."""
    from spore_core.synthesis.sequence import swap_identities

    f = replace(f, init_poses=f.gt_poses.copy())
    if swap:
        f = swap_identities(f, 1001, 1002)
    out = _observation(f, f.stamp_ns)
    out.labels, out.object_ids, out.init_poses = f.labels, f.object_ids, f.init_poses
    out.class_ids, out.meta = CLASSES.copy(), {"class_names": dict(NAMES)}
    return out


class TruthRefiner:
    """Returns each object's ground truth of the current frame (:attr:`truth`), scored 0.9."""

    name = "truth"

    def __init__(self) -> None:
        self.truth: dict[int, np.ndarray] = {}

    def refine(self, frame: Frame, registry) -> RefineResult:
        m = len(frame.object_ids)
        return RefineResult(
            poses=np.stack([self.truth[int(i)] for i in frame.object_ids]),
            chosen_iteration=np.zeros(m, int),
            scores=np.full(m, 0.9),
            refined_mask=np.ones(m, bool),
            notes=[""] * m,
        )


def test_two_instances_of_one_class_keep_their_ids_class_and_masks_across_depth_only_frames(registry, mugs):
    tracker = Tracker(registry)
    f0 = mugs.frames[0]
    frame, detected, _ = tracker.compose(_detection(f0))
    tracker.update(frame, f0.gt_poses, ["plausible"] * 3, np.ones(3, bool), detected, scores=np.full(3, 0.9))
    for f in mugs.frames[1:4]:
        frame, detected, _ = tracker.compose(_observation(f, f.stamp_ns))
        assert frame.object_ids.tolist() == INSTANCES.tolist() and not detected.any()
        assert frame.class_ids.tolist() == CLASSES.tolist() and frame.meta["class_names"] == NAMES
        truth = f.meta["labels_gt"]
        for i in INSTANCES:  # each instance's mask is rendered with its class's model at its own place
            mine, true = frame.labels == i, (truth == i) & (f.depth > 0)
            assert np.sum(mine & true) >= 0.7 * np.sum(true) and np.sum(mine & true) >= 0.7 * np.sum(mine), i
        up = tracker.update(frame, f.gt_poses, ["plausible"] * 3, np.ones(3, bool), detected)  # scored here
        assert up.states == [TRACKING] * 3 and np.all(up.scores > 0.5), up.scores
    assert {i: (t.class_id, t.class_name) for i, t in tracker.tracks.items()} == {
        int(i): (int(c), NAMES[int(i)]) for i, c in zip(INSTANCES, CLASSES)
    }


def test_a_detection_is_a_swap_only_far_from_its_own_track_and_near_another(registry):
    models = registry.instances(INSTANCES[:2], CLASSES[:2])
    pred = {1001: make_pose(np.eye(3), np.array([0.0, 0.0, 0.8])), 1002: make_pose(np.eye(3), np.array([0.2, 0, 0.8]))}
    off = {i: make_pose(np.eye(3), np.array([dx, 0.0, 0.0])) @ T for i, T in pred.items() for dx in [0.03]}
    assert identity_swaps(off, pred, models) == {}  # a detector error of 3 cm
    assert identity_swaps({1001: pred[1002], 1002: pred[1001]}, pred, models) == {1001: 1002, 1002: 1001}
    assert identity_swaps({1001: pred[1002]}, pred, models) == {1001: 1002}  # one id onto the other's place
    near = {1001: make_pose(np.eye(3), np.array([0.05, 0.0, 0.8]))}  # between the two, nearer its own
    assert identity_swaps(near, pred, models) == {}


def _step(stage: TrackingStage, refiner: TruthRefiner, f: Frame, obs: Frame):
    """One frame through the stage: ``obs`` refined to ``f``'s truth -> (frame result, states, levels by id)."""
    from msg_bridge.diagnostics import OK, object_level
    from msg_bridge.outputs import OutputBuilder

    refiner.truth = {int(i): T for i, T in zip(f.object_ids, f.gt_poses)}
    step = stage.before_refine(obs)
    fr = refine_frame(step.frame, step.backend, stage.registry, evaluate_plausibility=False, unjudged=step.unjudged)
    states = stage.after_refine(step, fr, {})
    objs = OutputBuilder(stage.registry, node_name="spore").object_diagnostics(fr, states)
    return fr, states, {o.obj_id: object_level(o) == OK for o in objs}


def test_a_swapped_detection_is_flagged_until_a_detection_agrees_with_the_tracks(registry, mugs):
    """The second detection swaps the two mugs (masks and poses): it is not taken, both mugs are flagged
    identity_swap (not OK) at their tracked, right poses until the third detection, which agrees, clears them."""
    warned = []
    refiner = TruthRefiner()
    stage = TrackingStage(registry, TrackingParams(), refiner, warn=lambda code, n, text: warned.append((code, n)))
    flagged = {}
    for j, f in enumerate(mugs.frames):
        obs = _observation(f, f.stamp_ns) if j % 4 else _detection(f, swap=j == 4)
        fr, states, ok = _step(stage, refiner, f, obs)
        flagged[j] = [i for i, flag in zip(fr.frame.object_ids.tolist(), fr.flags) if flag == FLAG_IDENTITY_SWAP]
        assert [ok[i] for i in flagged[j]] == [False] * len(flagged[j]), (j, fr.flags, fr.result.notes)
        assert all(ok[i] for i in INSTANCES.tolist() if i not in flagged[j]), (j, ok, fr.flags, fr.result.notes)
        np.testing.assert_allclose(fr.result.poses, f.gt_poses, atol=1e-5)  # the tracks kept their identities
        assert fr.frame.class_ids.tolist() == CLASSES.tolist()
        detected = [REINITIALISED] * 3 if j in (0, 8) else [TRACKING, TRACKING, REINITIALISED] if j == 4 else []
        assert states == (detected or [TRACKING] * 3), (j, states)
    assert flagged == {j: [1001, 1002] if 4 <= j < 8 else [] for j in range(12)}
    assert warned == [(IDENTITY_SWAP, 2)]


def test_a_second_swapped_detection_in_a_row_is_taken(registry, mugs):
    """The tracks may be the wrong ones: a swap the next detection repeats re-initialises the ids from it (still
    flagged); a detection agreeing with those tracks then clears them."""
    tracker = Tracker(registry)
    for j in (0, 4, 8):
        f = mugs.frames[j]
        frame, detected, _ = tracker.compose(_detection(f, swap=j > 0))
        assert detected.tolist() == ([True] * 3 if j != 4 else [False, False, True]), j
        assert tracker.in_doubt(INSTANCES).tolist() == ([False] * 3 if j == 0 else [True, True, False]), j
        tracker.update(frame, frame.init_poses, ["plausible"] * 3, np.ones(3, bool), detected, np.full(3, 0.9))
    frame, detected, _ = tracker.compose(_detection(mugs.frames[11], swap=True))
    assert detected.all() and not tracker.in_doubt(INSTANCES).any()


def test_a_late_detection_given_as_detections_reinitialises_its_instances(registry, mugs):
    """The node's path with tracking on: a Detection3DArray (and its mask) of an earlier frame that comes with a
    later one is decoded with its classes and re-initialises its instances, which keep their classes."""
    from msg_bridge.detections import detections_message
    from msg_bridge.types import rosbags_types
    from spore_ros.pipeline import PipelineParams, RefinePipeline
    from spore_ros.tools.bag_writer import frame_messages

    types = rosbags_types()
    refiner = TruthRefiner()
    pipe = RefinePipeline(registry, refiner, PipelineParams(tracking=TrackingParams(), evaluate_plausibility=False))

    def messages(f: Frame) -> tuple:
        bf = frame_messages(types, replace(f, init_poses=f.gt_poses))
        names = [registry[int(c)].name for c in CLASSES]  # as the registry names them
        z = np.zeros((len(names), 3))
        det = detections_message(types, bf.masks.header, f.object_ids, names, f.gt_poses, None, z, z)
        return bf.depth, bf.camera_info, bf.masks, det

    for j, late in ((0, None), (1, None), (2, 1)):
        f = mugs.frames[j]
        refiner.truth = {int(i): T for i, T in zip(f.object_ids, f.gt_poses)}
        depth, info, mask, det = messages(f)
        late_msgs = messages(mugs.frames[late])[2:] if late is not None else (None, None)
        res = pipe.process(depth, info, mask if j == 0 else None, det if j == 0 else None, *late_msgs)
        assert res.ok, (j, res.reason, res.detail)
        assert res.frame.class_ids.tolist() == CLASSES.tolist(), j
    assert not [k for k in pipe.stats.warnings if k.startswith("late_detection")], pipe.stats.warnings
    values = pipe.stage.values(res.track_states)
    assert values["track.late_reinits"] == 3, values  # the three instances of the late detection
