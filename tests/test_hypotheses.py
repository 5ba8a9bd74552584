"""Multi-hypothesis refinement: the hypotheses, the scene-level choice, the wrapper and its parameter."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from spore_core.geometry import axis_angle_to_matrix, euler_xyz_to_matrix, make_pose, rotation_angle
from spore_core.objects.registry import ObjectRegistry, make_object_model
from spore_core.refine.hypotheses import (
    HYPOTHESIS_MARGIN,
    MAX_HYPOTHESES,
    MultiHypothesisRefiner,
    choose_combination,
    hypotheses,
    object_alternatives,
    with_hypotheses,
)
from spore_core.refiner_api import InitRefiner
from spore_core.scene.plane import plane_from_param

ELL = make_object_model(
    1,
    "ell",
    trimesh.util.concatenate(
        [
            trimesh.creation.box((0.12, 0.04, 0.03)),
            trimesh.creation.box((0.04, 0.08, 0.03)).apply_translation([0.04, 0.06, 0]),
        ]
    ),
    "none",
    n_points=512,
)
CAN = make_object_model(
    2, "can", trimesh.creation.cylinder(0.03, 0.1).apply_translation([0, 0, 0.05]), "cylinder", n_points=512
)
BOX = make_object_model(3, "box", trimesh.creation.box((0.16, 0.06, 0.21)), "box", n_points=512)
BOWL = make_object_model(4, "bowl", trimesh.creation.cone(0.06, 0.05), "rotational", n_points=512)
CLAMP = make_object_model(5, "clamp", trimesh.creation.box((0.12, 0.05, 0.02)), "front_back", n_points=512)
MODELS = [ELL, CAN, BOX, BOWL, CLAMP]


def _min_angle_to(R: np.ndarray, group: np.ndarray) -> float:
    """Smallest rotation angle (degrees) between R (3, 3) and any of ``group`` (S, 3, 3)."""
    return float(np.rad2deg(rotation_angle(np.swapaxes(group, -1, -2) @ R).min()))


@settings(max_examples=25, deadline=None)
@given(
    k=st.integers(1, 8),
    euler=st.lists(st.floats(-3.1, 3.1), min_size=3, max_size=3),
    t=st.lists(st.floats(-0.3, 0.3), min_size=2, max_size=2),
    order=st.permutations(range(len(MODELS))),
)
def test_hypotheses_are_rigid_distinct_up_to_symmetry_and_start_with_the_init(k, euler, t, order) -> None:
    models = [MODELS[i] for i in order]
    T0 = np.stack(
        [
            make_pose(euler_xyz_to_matrix(np.array(euler) + 0.1 * i), np.array([*t, 0.8 + 0.05 * i]))
            for i in range(len(models))
        ]
    )
    H = hypotheses(T0, models, k)
    assert H.shape == (k, len(models), 4, 4)
    np.testing.assert_array_equal(H[0], T0)  # row 0 is the init exactly (k = 1: nothing else)
    R = H[..., :3, :3]
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-9)
    np.testing.assert_array_equal(H[..., 3, :], np.broadcast_to([0.0, 0.0, 0.0, 1.0], H.shape[:2] + (4,)))
    for i, m in enumerate(models):
        c0 = T0[i, :3, :3] @ m.centroid + T0[i, :3, 3]
        starts = [T0[i]] + [H[j, i] for j in range(1, k) if not np.array_equal(H[j, i], T0[i])]
        for a, Ta in enumerate(starts):  # rotations about the centroid, no two alike up to the class's symmetries
            np.testing.assert_allclose(Ta[:3, :3] @ m.centroid + Ta[:3, 3], c0, atol=1e-9)
            for Tb in starts[:a]:
                looks = (Tb[None] @ m.symmetries)[:, :3, :3]
                assert _min_angle_to(Ta[:3, :3], looks) > 10.0


def test_alternatives_follow_the_symmetry_class() -> None:
    n_flips = {}
    for m in MODELS:
        alt = object_alternatives(m)
        angles = np.rad2deg(rotation_angle(alt[:, :3, :3]))
        n_flips[m.symmetry] = int(np.sum(angles > 179.0))
        assert len(alt) >= 2 and np.all((np.abs(angles - 180) < 1e-6) | (np.abs(angles - 90) < 1e-6))
    # asymmetric: all three flips; front-back / bowl: upside down only (one flip up to symmetry); can / box: every
    # flip is a symmetry, so only quarter turns (lying vs standing, face swaps)
    assert n_flips == {"none": 3, "front_back": 1, "rotational": 1, "cylinder": 0, "box": 0}


def test_bad_hypothesis_counts_are_rejected() -> None:
    with pytest.raises(ValueError, match="hypotheses"):
        hypotheses(np.eye(4)[None], [ELL], 0)
    with pytest.raises(ValueError, match="hypotheses"):
        with_hypotheses(InitRefiner(), 17)
    with pytest.raises(ValueError, match="k in"):
        MultiHypothesisRefiner(InitRefiner(), 1)


# Two boxes on a table (camera 0.8 m away, looking down at 45 degrees; table z up).
T_CAM_TABLE = make_pose(axis_angle_to_matrix(np.array([1.0, 0.0, 0.0]), np.deg2rad(-135.0)), np.array([0.0, 0.1, 0.8]))
PLANE = plane_from_param(T_CAM_TABLE[:3, 2], -float(T_CAM_TABLE[:3, 2] @ T_CAM_TABLE[:3, 3])).plane
CUBE = make_object_model(6, "cube", trimesh.creation.box((0.08, 0.08, 0.08)), "box", n_points=1024)


def _on_table(x: float, y: float, z: float = 0.04) -> np.ndarray:
    return T_CAM_TABLE @ make_pose(np.eye(3), np.array([x, y, z]))


def test_choice_rejects_candidates_that_intersect_the_table_or_a_fixed_object() -> None:
    models = [CUBE, CUBE]
    # (K = 2 candidates, M = 2 objects): object 0's candidate 0 overlaps object 1 by 4 cm and scores best, its
    # candidate 1 stands apart; both hypotheses of object 1 refined to one pose (fixed)
    cands = np.stack([[_on_table(0.04, 0.0), _on_table(0.0, 0.0)], [_on_table(0.2, 0.0), _on_table(0.0, 0.0)]])
    scores = np.array([[0.9, 0.8], [0.7, 0.8]])
    assert list(choose_combination(scores, cands, models, PLANE)) == [1, 0]
    # apart: the best scores win
    apart = cands.copy()
    apart[0, 0] = _on_table(-0.2, 0.0)  # object 0's best candidate, now apart
    assert list(choose_combination(scores, apart, models, PLANE)) == [0, 0]
    # sunk 3 cm into the table loses against standing on it, though it scores better
    sunk = np.stack([[_on_table(0.0, 0.0, 0.01)], [_on_table(0.0, 0.0)]])
    assert list(choose_combination(np.array([[0.9], [0.6]]), sunk, [CUBE], PLANE)) == [1]
    # a candidate that may not be chosen is not, however it scores
    allowed = np.array([[True, True], [False, True]])  # (K, M): object 0 may not take candidate 1
    assert list(choose_combination(scores, cands, models, PLANE, allowed)) == [0, 0]
    # object 1 left at its init by the backend (its other candidate not allowed): the detector's pose, never
    # fitted to the depth, is no reason for object 0 to leave its best score
    left = cands.copy()
    left[1, 1] = _on_table(0.0, 0.2)
    assert list(choose_combination(scores, left, models, PLANE, np.array([[True, True], [True, False]]))) == [0, 0]
    assert list(choose_combination(scores, left, models, PLANE)) == [0, 0]  # or with a choice of its own


def test_intersections_between_objects_with_a_choice_never_cost_a_better_score() -> None:
    """Three cubes standing on the table, three candidates each, packed into a 12 cm square so that they often
    overlap, random scores: every object takes its best score (rows 1.. a margin less) whatever it intersects,
    since every other object's pose is itself a choice. In some of the cases the best-scoring combination does
    intersect (the plausibility classes say so), where a penalty on the pair would have moved one of them."""
    from spore_core.assessment.plausibility import evaluate_poses

    rng = np.random.default_rng(0)
    models, idx, overlapping = [CUBE] * 3, np.arange(3), 0
    for _ in range(20):
        xy = rng.uniform(-0.06, 0.06, size=(3, 3, 2))  # (K, M, 2) table coordinates, metres
        cands = np.stack([[_on_table(x, y) for x, y in row] for row in xy])
        scores = rng.uniform(0.0, 1.0, size=(3, 3))
        by_score = np.argmax(scores - HYPOTHESIS_MARGIN * (np.arange(3) > 0)[:, None], axis=0)
        assert list(choose_combination(scores, cands, models, PLANE)) == list(by_score)
        overlapping += any(o.intersecting for o in evaluate_poses(models, cands[by_score, idx], PLANE).objects)
    assert overlapping >= 5


def test_a_wrongly_placed_neighbour_with_a_choice_does_not_push_an_object_off_its_best_pose() -> None:
    """A generated frame of a cracker box and a mug: the box's candidates are its ground truth and its three
    alternatives, the mug's its four hypotheses about its ground truth moved 40 % of the way to the box (a
    detector's miss: all wrong), scored by rendering. The mug's best candidate intersects the box's ground
    truth, and a lower-scoring alternative of the box is clear of it and of the table: penalising that pair
    would take the alternative. The box keeps its ground truth, the mug its best score."""
    from spore_core.assessment.plausibility import evaluate_poses
    from spore_core.assessment.scoring import score_candidates
    from spore_core.objects.ycbv_models import ycbv_registry
    from spore_core.synthesis.scene_gen import generate_frames

    registry = ycbv_registry()
    frame = generate_frames(registry, 1, 3, n_objects=(2, 2), object_ids=[2, 14], noise=False)[0]
    box, mug = (int(np.nonzero(frame.object_ids == i)[0][0]) for i in (2, 14))
    models = [registry[int(i)] for i in frame.object_ids]
    gt = frame.gt_poses
    centre = [gt[k, :3, :3] @ models[k].centroid + gt[k, :3, 3] for k in range(2)]
    init = gt.copy()
    init[mug, :3, 3] += 0.4 * (centre[box] - centre[mug])
    cands = hypotheses(init, models, 4)  # (K = 4, M = 2, 4, 4); the box's candidate 0 is its ground truth
    scores = score_candidates(frame, models, cands)
    plane = frame.meta["plane_cam"]
    mug_best = int(np.argmax(scores[:, mug] - HYPOTHESIS_MARGIN * (np.arange(4) > 0)))

    def intersect(box_k: int, mug_k: int) -> bool:
        pair = np.zeros_like(gt)
        pair[box], pair[mug] = cands[box_k, box], cands[mug_k, mug]
        return any(o.intersecting for o in evaluate_poses(models, pair, plane).objects)

    assert int(np.argmax(scores[:, box])) == 0 and scores[0, box] > scores[1:, box].max() + 0.3
    assert intersect(0, mug_best)  # the mug's best candidate intersects the box's ground truth
    assert any(not intersect(k, m) for k in range(1, 4) for m in range(4))  # a way out for the box
    choice = choose_combination(scores, cands, models, plane)
    assert choice[box] == 0 and choice[mug] == mug_best


def test_one_hypothesis_is_the_backend_itself_and_unrefined_objects_keep_their_init() -> None:
    from spore_core.refine.backends import make_backend
    from spore_ros.params import params_from_values

    backend = InitRefiner()
    assert with_hypotheses(backend, 1) is backend
    assert params_from_values({}).hypotheses == 1
    registry = ObjectRegistry({1: ELL})
    assert type(make_backend("icp", registry)) is type(make_backend("icp", registry, hypotheses=1))
    assert make_backend("init", registry, hypotheses=3).name == "init_mh"


@pytest.mark.slow
def test_a_flipped_init_is_recovered_by_its_flip_hypothesis() -> None:
    """A generated frame, one asymmetric object's init flipped: ICP alone stays flipped; with 2 hypotheses the
    flip of the flip (its ground truth) is refined and chosen; the other objects keep a good pose."""
    from spore_core.metrics import pose_errors
    from spore_core.objects.ycbv_models import ycbv_registry
    from spore_core.refine.backends import make_backend
    from spore_core.synthesis.scene_gen import generate_frames

    registry = ycbv_registry()
    frame = generate_frames(registry, 1, 3, n_objects=(4, 4), object_ids=[10, 14, 2, 4])[0]  # banana, mug, box, can
    i = int(np.nonzero(frame.object_ids == 14)[0][0])  # the mug: no symmetry
    init = frame.gt_poses.copy()
    init[i] = frame.gt_poses[i] @ object_alternatives(registry[14])[0]
    frame.init_poses = init
    single = make_backend("icp", registry).refine(frame, registry)
    multi = make_backend("icp", registry, hypotheses=2).refine(frame, registry)
    err = [
        pose_errors(r.poses, frame.gt_poses, frame.object_ids, registry).ad / registry[14].diameter
        for r in (single, multi)
    ]
    assert err[0][i] > 0.1 and err[1][i] < 0.05
    assert multi.hypothesis[i] == 1 and np.all(err[1] < 0.1)


@pytest.mark.slow
def test_the_chosen_hypothesis_comes_back_as_the_equivalent_nearest_the_init() -> None:
    """Depth cannot tell a can's turn about its axis, the detector's pose can: a hypothesis scene that ended at the
    ground truth turned 90 deg about the can's axis wins by its score and comes back turned as the init is, or as
    the detector's own further hypothesis is where that one was chosen; an object without symmetry comes back as
    refined."""
    from spore_core.objects.ycbv_models import ycbv_registry
    from spore_core.refiner_api import RefineResult
    from spore_core.synthesis.scene_gen import generate_frames

    registry = ycbv_registry()
    frame = generate_frames(registry, 1, 3, n_objects=(2, 2), object_ids=[1, 14])[0]  # master chef can, mug
    frame.init_poses = frame.gt_poses.copy()
    quarter = int(np.nonzero(np.isclose(np.rad2deg(rotation_angle(registry[1].symmetries[:, :3, :3])), 90.0))[0][0])
    ended = frame.gt_poses @ np.stack([registry[1].symmetries[quarter], make_pose(np.eye(3), [0.0, 0.0, 0.002])])

    class Ended:
        name = "ended"

        def refine(self, f, reg) -> RefineResult:
            first = np.array_equal(f.init_poses, frame.init_poses)
            poses = f.init_poses.copy() if first else ended.copy()
            return RefineResult(
                poses=poses, chosen_iteration=np.zeros(2, np.int64), scores=np.full(2, 0.5 + 0.4 * (not first))
            )

    result = MultiHypothesisRefiner(Ended(), 2).refine(frame, registry)
    np.testing.assert_array_equal(result.hypothesis, [1, 1])
    np.testing.assert_allclose(result.poses[0], frame.gt_poses[0], atol=1e-9)
    np.testing.assert_allclose(result.poses[1], ended[1], atol=1e-12)
    np.testing.assert_allclose(result.scores, [0.9, 0.9])
    # a hypothesis the detector gave itself (its second result) keeps the detector's turn of that one
    frame.init_alternatives = np.full((2, 1, 4, 4), np.nan)
    frame.init_alternatives[0, 0] = ended[0]
    given = MultiHypothesisRefiner(Ended(), 2).refine(frame, registry)
    np.testing.assert_array_equal(given.hypothesis, [1, 1])
    np.testing.assert_allclose(given.poses, ended, atol=1e-12)


def test_refiner_hypotheses_reaches_the_pipeline_the_node_and_tools_build(tmp_path) -> None:
    from spore_ros.params import tool_params
    from spore_ros.pipeline import make_pipeline

    registry = ObjectRegistry({1: ELL})
    path = tmp_path / "p.yaml"
    path.write_text("/**:\n  ros__parameters:\n    refiner: {backend: init, hypotheses: 3}\n")
    pipe = make_pipeline(tool_params(path), "n", registry=registry)
    assert isinstance(pipe.refiner, MultiHypothesisRefiner) and pipe.refiner.k == 3
    assert pipe.refiner.name == "init_mh"
    assert type(make_pipeline(tool_params(None), "n", registry=registry).refiner) is not MultiHypothesisRefiner
    assert tool_params(path, hypotheses=2).hypotheses == 2  # a tool's --hypotheses wins over the file
    with pytest.raises(ValueError, match="refiner.hypotheses"):
        tool_params(None, hypotheses=MAX_HYPOTHESES + 1)
    path.write_text("/**:\n  ros__parameters:\n    refiner: {hypotheses: 0}\n")
    with pytest.raises(ValueError, match="refiner.hypotheses"):
        tool_params(path)


DEMO_BAG = Path(__file__).resolve().parents[1] / "bags" / "demo.mcap"


@pytest.mark.slow
def test_replay_and_eval_refine_k_hypotheses_and_name_the_method_as_the_benchmark(tmp_path, capsys) -> None:
    """``--hypotheses 2`` reaches the pipeline of `spore replay` (its diagnostics name the refiner icp_mh) and
    of `spore eval` (the method icp_mh next to init); without it the backend is the backend itself."""
    import json

    from msg_bridge.diagnostics import diagnostics_to_dicts
    from spore_ros.tools.bag_io import iter_messages
    from spore_ros.tools.cli import main

    out = tmp_path / "out.mcap"
    assert (
        main(["replay", str(DEMO_BAG), "--out", str(out), "--backend", "icp", "--hypotheses", "2", "--max-frames", "1"])
        == 0
    )
    text = capsys.readouterr().out
    assert "backend icp_mh" in text and any(ln.split()[:1] == ["icp_mh"] for ln in text.splitlines())
    diags = [diagnostics_to_dicts(m.msg) for m in iter_messages(out, ["/diagnostics"])]
    assert diags and all(d[0]["values"]["backend"] == "icp_mh" for d in diags)
    assert (
        main(
            [
                "eval",
                str(DEMO_BAG),
                "--backend",
                "icp",
                "--hypotheses",
                "2",
                "--max-frames",
                "1",
                "--overlays",
                "0",
                "--out",
                str(tmp_path / "ev"),
            ]
        )
        == 0
    )
    assert set(json.loads((tmp_path / "ev" / "eval.json").read_text())["methods"]) == {"init", "icp_mh"}
    assert (
        main(
            [
                "eval",
                str(DEMO_BAG),
                "--backend",
                "init",
                "--max-frames",
                "1",
                "--overlays",
                "0",
                "--out",
                str(tmp_path / "ev1"),
            ]
        )
        == 0
    )
    assert set(json.loads((tmp_path / "ev1" / "eval.json").read_text())["methods"]) == {"init"}


@pytest.mark.parametrize("command", ["replay", "eval"])
@pytest.mark.parametrize("value", ["0", "-2", str(MAX_HYPOTHESES + 1), "two"])
def test_replay_and_eval_refuse_hypothesis_counts_out_of_range(command, value, tmp_path, capsys) -> None:
    from spore_ros.tools.cli import main

    with pytest.raises(SystemExit) as exc:
        main([command, str(DEMO_BAG), "--out", str(tmp_path / "o.mcap"), "--hypotheses", value])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == (
        f"spore {command}: error: argument --hypotheses: expected an integer in [1, {MAX_HYPOTHESES}], got '{value}'"
    )
    assert not (tmp_path / "o.mcap").exists()


def test_the_hypothesis_scenes_share_the_observation_and_give_the_poses_of_separate_calls(monkeypatch) -> None:
    """spore_icp with 3 hypotheses on a generated frame: the observed normals and the table plane are computed
    once for the 3 scenes (not 3 times), no scene evaluates plausibility, and every chosen pose is bit for bit the
    pose the backend gives for that hypothesis set called on its own, with the score it returned for it."""
    from dataclasses import replace

    import spore_core.agent.refiner as agent
    import spore_core.scene.plane as plane_mod
    from spore_core.objects.ycbv_models import ycbv_registry
    from spore_core.refine.backends import make_backend
    from spore_core.synthesis.scene_gen import generate_frames

    registry = ycbv_registry()
    frame = generate_frames(registry, 1, 5, n_objects=(3, 3))[0]
    base = make_backend("spore_icp", registry)
    H = hypotheses(frame.init_poses, [registry[int(i)] for i in frame.object_ids], 3)
    alone = [base.refine(replace(frame, init_poses=H[k]), registry) for k in range(3)]  # fresh frames each
    calls = {"normals": 0, "plane": 0, "plausibility": 0}

    def counted(name, f):
        def g(*a, **kw):
            calls[name] += 1
            return f(*a, **kw)

        return g

    monkeypatch.setattr(agent, "observed_normal_image", counted("normals", agent.observed_normal_image))
    monkeypatch.setattr(plane_mod, "fit_plane", counted("plane", plane_mod.fit_plane))
    import spore_core.assessment.plausibility as plaus

    monkeypatch.setattr(plaus, "evaluate_frame", counted("plausibility", plaus.evaluate_frame))
    multi = MultiHypothesisRefiner(base, 3).refine(frame, registry)
    assert calls == {"normals": 1, "plane": 1, "plausibility": 0}
    assert base.params.evaluate_plausibility  # the wrapped backend itself is left as it was
    idx = np.arange(len(frame.object_ids))
    P = np.stack([r.poses for r in alone])
    np.testing.assert_array_equal(multi.poses, P[multi.hypothesis, idx])
    np.testing.assert_array_equal(multi.scores, np.stack([r.scores for r in alone])[multi.hypothesis, idx])
    assert frame._memo is None  # the caller's frame keeps nothing


def test_a_remembering_frame_makes_a_value_once_per_key_and_again_for_new_arrays() -> None:
    from spore_core.objects.ycbv_models import ycbv_registry
    from spore_core.synthesis.scene_gen import generate_frames

    frame = generate_frames(ycbv_registry(), 1, 5, n_objects=(2, 2))[0]
    made = []
    make = lambda: made.append(1) or len(made)  # noqa: E731
    assert frame.memo("a", make) == 1 and frame.memo("a", make) == 2  # a plain frame keeps nothing
    shared = frame.remembering()
    assert shared.memo("a", make) == 3
    assert shared.with_poses(frame.init_poses[::-1]).memo("a", make) == 3  # another set of poses: kept
    assert shared.subset(np.array([True, False])).memo("a", make) == 3
    assert shared.memo("b", make) == 4  # another key
    shared.labels = shared.labels.copy()  # replaced arrays: made again
    assert shared.memo("a", make) == 5 and frame._memo is None
