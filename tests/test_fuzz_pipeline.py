"""Property-based fuzzing of RefinePipeline.process, the entry the node and `spore replay` share.

Every fuzzed input set (random encodings, sizes, NaN / inf / zero depth, empty / full / one-pixel masks,
unknown ids, pose counts off by one, bad quaternions, absurd intrinsics, stamps going backwards, no
background for the plane) must end in a refined result or one specific rejection reason; nothing raises,
``internal_error`` (our own bug) never appears, the outputs can always be built, and the next good frame is
refined. CI profile: 200 examples; ``bench/fuzz.py`` runs >= 10 000.
"""

from __future__ import annotations

import numpy as np
import pytest
from fuzz_strategies import BAD_VALUES, FuzzSpec, build_case, fuzz_specs, valid_specs
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from msg_bridge.contract import TOPIC_DIAGNOSTICS, TOPIC_REFINED_POSES
from msg_bridge.diagnostics import ERROR, diagnostics_to_dicts
from msg_bridge.types import RCLPY_TYPES, rosbags_types
from spore_core.refine.backends import make_backend
from spore_core.refine.frame_refine import FLAG_TINY_MASK, POSE_GRID
from spore_core.refiner_api import RejectReason
from spore_ros.pipeline import PipelineParams, RefinePipeline, build_outputs

FIRST_NS = 1_000_000_000
LATE_NS = 10**12  # later than any stamp a fuzzed case can carry: the recovery frame is never out of order
FUZZ = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@pytest.fixture(scope="module")
def pipelines(registry):
    """One pipeline per fast backend, plausibility on (plane fit on fuzzed depth included), point markers."""
    return {
        name: RefinePipeline(registry, make_backend(name, registry), PipelineParams(marker_mode="points"))
        for name in ("init", "icp")
    }


def _types(spec: FuzzSpec):
    return RCLPY_TYPES if spec.flavour == "rclpy" else rosbags_types()


def _check_result(pipe: RefinePipeline, res, spec: FuzzSpec) -> None:
    """A result is ok with usable poses, or a specific reason; the outputs build and say what happened."""
    assert res.ok or isinstance(res.reason, RejectReason), (res.reason, res.detail, spec)
    assert res.reason != "internal_error", (res.detail, spec)
    out = build_outputs(res, _types(spec))
    assert TOPIC_DIAGNOSTICS in out, spec  # every frame leaves a trace, refined or not
    node = diagnostics_to_dicts(out[TOPIC_DIAGNOSTICS])[0]
    if res.ok:
        m = len(res.object_ids)
        assert res.result.poses.shape == (m, 4, 4) and np.all(np.isfinite(res.result.poses))
        assert len(out[TOPIC_REFINED_POSES].poses) == m
        assert len(res.per_object_flags) == m
    else:
        assert res.detail, res.reason
        assert node["level"] == ERROR and node["message"].startswith(res.reason)


@FUZZ
@given(spec=fuzz_specs(), good=valid_specs(), backend=st.sampled_from(("init", "icp")))
@pytest.mark.slow
def test_fuzzed_inputs_end_in_a_result_or_a_reason_and_the_next_frame_is_refined(pipelines, spec, good, backend):
    for pipe in [pipelines[backend]]:
        pipe.reset()
        before = pipe.stats.frames_in, pipe.stats.frames_ok, sum(pipe.stats.rejected.values())
        first = build_case(good, previous_stamp_ns=FIRST_NS - 100_000_000)
        assert pipe.process(*first.messages()).ok
        case = build_case(spec, previous_stamp_ns=first.stamp_ns)
        _check_result(pipe, pipe.process(*case.messages()), spec)
        recovery = build_case(good, previous_stamp_ns=LATE_NS)
        after = pipe.process(*recovery.messages())
        assert after.ok, (after.reason, after.detail, "after", spec)
        # nothing lost silently: every frame is counted as refined or as rejected with a reason
        n_in, n_ok, n_rej = pipe.stats.frames_in, pipe.stats.frames_ok, sum(pipe.stats.rejected.values())
        assert n_in - before[0] == 3 and (n_ok - before[1]) + (n_rej - before[2]) == 3


def expected_reason(spec: FuzzSpec, field: str) -> str | None:
    """The reason a valid spec with only ``field`` broken must give (None = refined)."""
    value = getattr(spec, field) if field not in ("ids", "size") else None
    if field in ("depth_encoding", "mask_encoding"):
        return "bad_encoding"
    if field in ("depth_data", "mask_data"):
        return "bad_data_length"
    if field == "size_mismatch":
        return "size_mismatch"
    if field == "intrinsics":
        return "bad_intrinsics"  # tiny_f (1e-9 px) and huge_f (1e12 px) included: outside [1, 1e7] px
    if field == "pose_count_delta":
        return "pose_count_mismatch"
    if field == "quat":
        return {"nan": "non_finite_pose", "inf": "non_finite_pose", "slightly_off": None}.get(value, "bad_quaternion")
    if field == "position":
        return "non_finite_pose" if value in ("nan", "inf") else None
    if field == "stamp":
        return {"backward": "stamp_out_of_order", "zero": "stamp_out_of_order", "same": None}.get(value, "bad_stamp")
    if field == "mask_kind":
        return "pose_count_mismatch" if value == "empty" else None  # its poses (1 or 2) name no mask id
    if field == "ids":
        return None  # an unknown id is passed through, flagged: not a rejection
    return None  # depth_fill (any values: unusable depth only flags objects), tiny images


@st.composite
def one_broken_field(draw):
    spec = draw(valid_specs())
    field = draw(st.sampled_from(sorted(BAD_VALUES)))
    if field == "ids":
        spec = FuzzSpec(
            **{**spec.__dict__, "ids": tuple(sorted(set(spec.ids) | {draw(st.sampled_from((22, 99, 255)))}))}
        )
    elif field == "size":
        spec = FuzzSpec(**{**spec.__dict__, "height": draw(st.integers(1, 3)), "width": draw(st.integers(1, 3))})
    else:
        spec = FuzzSpec(**{**spec.__dict__, field: draw(st.sampled_from(BAD_VALUES[field]))})
    return spec, field


@settings(max_examples=120, deadline=None)
@given(case=one_broken_field())
def test_each_single_corruption_gives_its_own_reason(registry, case):
    spec, field = case
    pipe = RefinePipeline(registry, make_backend("init", registry), PipelineParams(evaluate_plausibility=False))
    first = build_case(FuzzSpec(flavour=spec.flavour), previous_stamp_ns=FIRST_NS - 100_000_000)
    assert pipe.process(*first.messages()).ok
    fuzzed = build_case(spec, previous_stamp_ns=first.stamp_ns)
    res = pipe.process(*fuzzed.messages())
    if fuzzed.refused:  # the message class itself refused the corruption (rclpy field checks): a good frame
        assert res.ok, (res.reason, res.detail, spec)
        return
    want = expected_reason(spec, field)
    assert res.reason == want, (res.reason, res.detail, field, spec)
    if (
        field == "depth_fill"
        and spec.depth_fill in ("zeros", "nan", "inf", "neg_inf", "negative")
        and spec.depth_encoding == "32FC1"
    ):
        assert res.per_object_flags == [FLAG_TINY_MASK] * len(res.object_ids)  # no valid depth: nothing refined
        np.testing.assert_array_equal(res.result.poses, res.frame.init_poses)


@settings(max_examples=40, deadline=None)
@given(spec=valid_specs())
def test_valid_specs_decode_to_the_scene_they_describe(registry, spec):
    pipe = RefinePipeline(registry, make_backend("init", registry), PipelineParams(evaluate_plausibility=False))
    case = build_case(spec)
    res = pipe.process(*case.messages())
    assert res.ok, (res.reason, res.detail, spec)
    assert res.object_ids.tolist() == sorted(spec.ids)
    assert res.frame.depth.shape == (spec.height, spec.width)
    assert np.all((res.frame.depth > 0.8) & (res.frame.depth < 1.25))  # the generated table and objects, metres
    # the init backend returns what it was given, reported on the pipeline's 1e-7 pose grid
    np.testing.assert_allclose(res.result.poses, res.frame.init_poses, rtol=0, atol=5 * POSE_GRID)


def test_build_case_rejects_an_empty_image_size():
    with pytest.raises(ValueError, match="image size"):
        build_case(FuzzSpec(height=0))


@settings(max_examples=60, deadline=None)
@given(
    axis=st.lists(st.floats(-1, 1), min_size=3, max_size=3).filter(lambda v: np.linalg.norm(v) > 1e-3),
    angle=st.floats(-np.pi, np.pi),
    t=st.lists(st.floats(-5, 5), min_size=3, max_size=3),
)
@example(axis=[0.0, 1.0, 1.0], angle=1.0546875, t=[0.0, 0.0, 0.0])  # normalising moved the quaternion off grid
def test_snapped_poses_are_rigid_close_and_idempotent(axis, angle, t):
    from spore_core.geometry import axis_angle_to_matrix, make_pose
    from spore_core.refine.frame_refine import snap_poses

    T = make_pose(axis_angle_to_matrix(np.array(axis), angle), np.array(t))[None]
    S = snap_poses(T)
    np.testing.assert_allclose(S, T, rtol=0, atol=5 * POSE_GRID)
    np.testing.assert_allclose(S[0, :3, :3] @ S[0, :3, :3].T, np.eye(3), atol=1e-12)
    np.testing.assert_array_equal(snap_poses(S), S)  # a snapped pose is a fixed point: replays stay stable


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(spec=fuzz_specs(), good=valid_specs())
@example(  # an empty mask and no pose: a detection of nothing
    spec=FuzzSpec(height=24, width=24, ids=(1,), mask_kind="empty", pose_count_delta=-1),
    good=FuzzSpec(height=24, width=24, ids=(1,)),
)
def test_a_fuzzed_late_detection_never_costs_the_frame_it_comes_with(registry, spec, good):
    """Tracking on: whatever a late mask + initial_poses hold (any encoding, size, ids, poses, stamp), the depth-only
    frame they come with is tracked; a late detection that does not decode, or names an id the registry does not
    know, is counted as a warning."""
    from spore_core.tracking.state import TrackingParams

    pipe = RefinePipeline(
        registry, make_backend("init", registry), PipelineParams(evaluate_plausibility=False, tracking=TrackingParams())
    )
    first = build_case(good, previous_stamp_ns=FIRST_NS - 100_000_000)
    assert pipe.process(*first.messages()).ok
    late = build_case(spec, previous_stamp_ns=first.stamp_ns)
    depth_only = build_case(good, previous_stamp_ns=LATE_NS)
    warned = sum(v for k, v in pipe.stats.warnings.items() if k.startswith("late_detection_"))
    res = pipe.process(depth_only.depth, depth_only.info, None, None, late.mask, late.poses)
    assert res.ok, (res.reason, res.detail, spec)
    _check_result(pipe, res, spec)
    now_warned = sum(v for k, v in pipe.stats.warnings.items() if k.startswith("late_detection_"))
    # a detection of nothing (no id in its mask, no pose) is what a detector that saw nothing sends: no warning
    of_nothing = not late.poses.poses and (spec.mask_kind == "empty" or not spec.ids)
    if pipe.stage.tracker.late_reinits == 0:  # not used: did not decode, named unknown ids, or older than the track
        assert now_warned > warned or late.stamp_ns <= first.stamp_ns or of_nothing, (pipe.stats.warnings, spec)
