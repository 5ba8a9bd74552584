"""The learned refiner end to end: the shipped checkpoint on generated held-out frames."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from spore_core.agent.refine_params import RefineParams
from spore_core.agent.refiner import DEFAULT_WEIGHTS, SporeRefiner, keep_better_scoring, refine
from spore_core.metrics import auc, pose_errors
from spore_core.refiner_api import Refiner


@pytest.fixture(scope="module")
def heldout():
    """Frames the shipped policy never saw (another seed than its training and validation scenes), YCB-V
    stand-ins, PoseCNN-like initial errors."""
    from spore_core.synthesis.scene_gen import generate_frames, registry_for

    reg = registry_for("ycbv", 0)
    return reg, generate_frames(reg, 3, seed=424242, n_objects=(3, 5))


@pytest.fixture(scope="module")
def refiner():
    return SporeRefiner()


def test_shipped_weights_are_small_safetensors_with_config():
    assert DEFAULT_WEIGHTS.exists() and DEFAULT_WEIGHTS.stat().st_size <= 20 * 2**20
    meta = json.loads(DEFAULT_WEIGHTS.with_name(DEFAULT_WEIGHTS.name + ".json").read_text())
    assert {"widths", "n_points"} <= set(meta["policy"])


def test_is_a_refiner_backend(refiner):
    backend: Refiner = refiner  # structural: a name and refine(frame, registry) -> RefineResult
    assert backend.name == "spore" and callable(backend.refine)


def test_shipped_checkpoint_beats_init(heldout, refiner):
    reg, frames = heldout
    e_init, e_ref = [], []
    for f in frames:
        r = refiner.refine(f, reg)
        e_init.append(pose_errors(f.init_poses, f.gt_poses, f.object_ids, reg).ad)
        e_ref.append(pose_errors(r.poses, f.gt_poses, f.object_ids, reg).ad)
    e_init, e_ref = np.concatenate(e_init), np.concatenate(e_ref)
    assert auc(e_ref) > auc(e_init) + 2.0, (auc(e_init), auc(e_ref))
    assert np.median(e_ref) < np.median(e_init)


def test_result_contract_and_best_score_choice(heldout, refiner):
    reg, frames = heldout
    f = frames[0]
    M = len(f.object_ids)
    r = refiner.refine(f, reg)
    assert r.poses.shape == (M, 4, 4) and r.iteration_scores.shape == (11, M)
    np.testing.assert_allclose(r.poses[:, 3], np.tile([0, 0, 0, 1.0], (M, 1)))
    np.testing.assert_allclose(np.linalg.det(r.poses[:, :3, :3]), 1.0, atol=1e-6)
    # the chosen iteration is the best-scoring one, and iteration 0 is the initial pose
    np.testing.assert_array_equal(r.chosen_iteration, np.argmax(r.iteration_scores, axis=0))
    np.testing.assert_allclose(r.scores, r.iteration_scores.max(axis=0))
    zero = r.chosen_iteration == 0
    np.testing.assert_allclose(r.poses[zero], f.init_poses[zero])
    assert r.plausibility is not None and len(r.plausibility) == M
    assert {"policy", "surface_distance", "scoring", "total"} <= set(r.timings_ms)


def test_each_pose_comes_back_as_its_symmetric_equivalent_nearest_the_initial_pose(heldout, refiner):
    """Depth cannot tell symmetric equivalents apart, the initial pose can: no equivalent of a returned pose
    (``pose @ S``, the same geometry) is nearer its initial pose in rotation, so a box or a can keeps the turn its
    detector gave it. Heavy-tail inits: from gross rotations the policy reaches the geometry at any equivalent."""
    from spore_core.geometry import rotation_angle
    from spore_core.synthesis.init_error import with_init_profile

    reg, frames = heldout
    symmetric = 0
    for f in with_init_profile(frames, lambda f: [reg[int(i)] for i in f.object_ids], "heavy", 5):
        r = refiner.refine(f, reg)
        for T, T0, i in zip(r.poses, f.init_poses, f.object_ids):
            equivalents = T @ reg[int(i)].symmetries
            angles = rotation_angle(np.swapaxes(equivalents[:, :3, :3], 1, 2) @ T0[:3, :3])
            assert angles[0] <= angles.min() + 1e-9, (int(i), np.rad2deg(angles[0]), np.rad2deg(angles.min()))
            symmetric += len(equivalents) > 1
    assert symmetric >= 3


def test_ablations_and_point_counts_run(heldout, refiner):
    reg, frames = heldout
    f = frames[1]
    for params in (
        RefineParams(use_scoring=False, evaluate_plausibility=False),
        RefineParams(use_plausibility_channel=False, iterations=2, evaluate_plausibility=False),
        RefineParams(n_points=512, iterations=2, evaluate_plausibility=False),
        RefineParams(iterations=0, evaluate_plausibility=False),
    ):
        r = refine(f, reg, params=params, policy=refiner.policy)
        assert r.poses.shape == f.init_poses.shape and np.all(np.isfinite(r.poses))
        if params.iterations == 0:
            np.testing.assert_allclose(r.poses, f.init_poses)
        if not params.use_scoring:
            assert r.iteration_scores is None and np.all(r.chosen_iteration == params.iterations)


def test_deterministic(heldout, refiner):
    reg, frames = heldout
    a = refiner.refine(frames[2], reg)
    b = refiner.refine(frames[2], reg)
    np.testing.assert_array_equal(a.poses, b.poses)


def test_objects_without_observation_pass_through(heldout, refiner):
    reg, frames = heldout
    f = frames[0]
    labels = f.labels.copy()
    labels[labels == f.object_ids[0]] = 0  # the first object loses its mask
    g = replace(f, labels=labels)
    r = refine(g, reg, params=RefineParams(iterations=2, evaluate_plausibility=False), policy=refiner.policy)
    assert not r.refined_mask[0] and "too few" in r.notes[0]
    np.testing.assert_allclose(r.poses[0], f.init_poses[0])
    assert r.refined_mask[1:].all()


def test_bad_input_raises(heldout, refiner):
    reg, frames = heldout
    f = frames[0]
    with pytest.raises(ValueError, match="initial_poses"):
        refine(f, reg, initial_poses=np.eye(4)[None], policy=refiner.policy)
    with pytest.raises(ValueError, match="finite"):
        refine(f, reg, initial_poses=np.full_like(f.init_poses, np.nan), policy=refiner.policy)
    with pytest.raises(ValueError, match="iterations"):
        RefineParams(iterations=-1)


def test_icp_polish_keeps_the_better_scoring_pose_per_object(heldout, refiner):
    """spore_icp: each object ends at its polished pose only when the polish does not lower its rendering
    score; without the selection every polished object moves."""
    reg, frames = heldout
    f = frames[0]
    base = refine(f, reg, params=RefineParams(evaluate_plausibility=False), policy=refiner.policy)
    sel = refine(f, reg, params=RefineParams(polish_icp=True, evaluate_plausibility=False), policy=refiner.policy)
    raw = refine(
        f,
        reg,
        params=RefineParams(polish_icp=True, polish_select=False, evaluate_plausibility=False),
        policy=refiner.policy,
    )
    assert np.all(sel.scores >= base.scores - 1e-12)
    # open3d's generalized ICP differs run to run by ~1e-13 (see the pipeline's pose snapping)
    kept = np.all(np.isclose(sel.poses, base.poses, atol=1e-9, rtol=0), axis=(1, 2))
    took = np.all(np.isclose(sel.poses, raw.poses, atol=1e-9, rtol=0), axis=(1, 2))
    assert np.all(kept | took)
    assert not np.allclose(raw.poses, base.poses)  # the polish does move the poses
    assert raw.scores is None  # its poses were not scored (their starts were): not reported as theirs
    with pytest.raises(ValueError, match="polish_iterations"):
        RefineParams(polish_iterations=1, polish_schedule=(2.0, 1.0))


def test_the_polish_alone_builds_no_clouds_and_refines_from_the_initial_poses(heldout, refiner):
    """iterations=0 with the polish (spore_icp between detections): no observed clouds, no network; the ICP
    polish starts at the initial poses, objects without observation pass through with a note."""
    reg, frames = heldout
    f = frames[1]
    labels = f.labels.copy()
    labels[labels == f.object_ids[0]] = 0  # the first object loses its mask
    g = replace(f, labels=labels)
    params = RefineParams(
        iterations=0, polish_icp=True, polish_iterations=10, polish_schedule=(1.0,), evaluate_plausibility=False
    )
    r = refine(g, reg, params=params, policy=refiner.policy)
    assert not {"targets", "policy", "surface_distance"} & set(r.timings_ms) and "icp_polish" in r.timings_ms
    assert not r.refined_mask[0] and "too few" in r.notes[0] and r.refined_mask[1:].all()
    np.testing.assert_allclose(r.poses[0], f.init_poses[0])
    assert np.all(r.chosen_iteration == 0) and r.iteration_scores is None
    moved = ~np.all(np.isclose(r.poses, f.init_poses, atol=1e-9, rtol=0), axis=(1, 2))
    assert moved[1:].any()
    e0 = pose_errors(f.init_poses, f.gt_poses, f.object_ids, reg).add
    e1 = pose_errors(r.poses, f.gt_poses, f.object_ids, reg).add
    assert e1[1:].mean() < e0[1:].mean(), (e0, e1)
    assert np.all(e1[moved] <= e0[moved] + 0.002)  # the score selection: kept only where it scores better
    img = refine(g, reg, params=replace(params, polish_target_normals="image"), policy=refiner.policy)
    assert pose_errors(img.poses, f.gt_poses, f.object_ids, reg).add[1:].mean() < e0[1:].mean()


def test_the_normals_margin_bounds_the_observed_normals_and_the_strides_are_checked(heldout, refiner, monkeypatch):
    """normals_margin_px is the margin of the box the observed normals are computed in (zeros beyond it); inside
    the masks a smaller box changes them only near its border."""
    import spore_core.agent.refiner as ar
    from spore_core.frame import mask_window

    reg, frames = heldout
    f = frames[0]
    seen = []  # (roi, margin_px, normals) of each call
    real = ar.observed_normal_image

    def spy(*args, **kwargs):
        seen.append((kwargs["roi"], kwargs["margin_px"], real(*args, **kwargs)))
        return seen[-1][2]

    monkeypatch.setattr(ar, "observed_normal_image", spy)
    for margin in (16, 48):
        refine(
            f,
            reg,
            params=RefineParams(
                iterations=0,
                polish_icp=True,
                polish_iterations=2,
                polish_schedule=(1.0,),
                polish_target_normals="image",
                normals_margin_px=margin,
                evaluate_plausibility=False,
            ),
            policy=refiner.policy,
        )
    (roi, m16, n16), (_, m48, n48) = seen
    assert (m16, m48) == (16, 48)
    v0, v1, u0, u1 = mask_window(roi, 16)
    outside = np.ones(roi.shape, bool)
    outside[v0:v1, u0:u1] = False
    assert not n16[outside].any() and n48[outside].any()
    same = np.all(np.isclose(n16[roi], n48[roi], atol=1e-4), axis=-1)
    assert same.mean() > 0.99, same.mean()
    for bad in ({"normals_margin_px": -1}, {"polish_target_stride": 0}):
        with pytest.raises(ValueError, match="normals_margin_px"):
            RefineParams(**bad)


def test_plausibility_points_are_the_samples_the_records_count(heldout, refiner):
    """plausibility_points is the number of model samples per object the plausibility classifies: every count of
    a record is over that many (with the default 1024, some object touches the table with more than 64)."""
    reg, frames = heldout
    f = frames[0]
    counts = {}
    for n in (64, RefineParams().plausibility_points):
        r = refine(f, reg, params=RefineParams(iterations=0, plausibility_points=n), policy=refiner.policy)
        counts[n] = [(p.n_contact, p.n_supported) for p in r.plausibility if p.status != "unknown"]
    assert counts[64] and all(c <= 64 for pair in counts[64] for c in pair)
    assert max(c for pair in counts[RefineParams().plausibility_points] for c in pair) > 64
    with pytest.raises(ValueError, match="plausibility_points"):
        RefineParams(plausibility_points=2)


class _OnThisThread:
    """A stand-in for the refiner's helper thread that runs each submitted call at once, on the caller's thread."""

    def submit(self, fn, *args, **kwargs):
        from concurrent.futures import Future

        done = Future()
        try:
            done.set_result(fn(*args, **kwargs))
        except Exception as err:  # noqa: BLE001 - handed to result(), as a thread pool does
            done.set_exception(err)
        return done


@pytest.mark.parametrize("iterations, polish", [(3, True), (0, True), (3, False)])
def test_the_helper_thread_changes_nothing_and_hands_its_errors_on(heldout, refiner, monkeypatch, iterations, polish):
    """The observed normals computed on the helper thread beside the plane fit and the polish's source casting:
    the same poses, scores and plausibility as all on one thread; an error there is raised by refine()."""
    import spore_core.agent.refiner as ar

    reg, frames = heldout
    f = frames[0]
    params = RefineParams(
        iterations=iterations,
        polish_icp=polish,
        polish_iterations=4,
        polish_schedule=(1.0,),
        polish_target_normals="image",
    )
    threaded = refine(f, reg, params=params, policy=refiner.policy)
    monkeypatch.setattr(ar, "_second_core", _OnThisThread)
    inline = refine(f, reg, params=params, policy=refiner.policy)
    np.testing.assert_array_equal(threaded.poses, inline.poses)
    np.testing.assert_array_equal(threaded.scores, inline.scores)
    assert [p.status for p in threaded.plausibility] == [p.status for p in inline.plausibility]
    monkeypatch.undo()

    def broken(*args, **kwargs):
        raise RuntimeError("normals failed")

    monkeypatch.setattr(ar, "observed_normal_image", broken)
    with pytest.raises(RuntimeError, match="normals failed"):
        refine(f, reg, params=params, policy=refiner.policy)


def test_score_selection_keeps_the_better_pose_per_object(heldout):
    """Candidates: ground truth for the first object (scores higher than the init), the init moved 5 cm for the
    second (scores lower); the selection takes the first, keeps the init for the second."""
    from spore_core.agent.observation import observed_normal_image
    from spore_core.assessment.scoring import ObservedScene, score_candidates

    reg, frames = heldout
    f = frames[1]
    models = [reg[int(i)] for i in f.object_ids]
    obs = ObservedScene(f.depth, f.K, f.labels, observed_normal_image(f.depth, f.K))
    cand = f.init_poses.copy()
    cand[0] = f.gt_poses[0]
    cand[1, :3, 3] += [0.05, 0.0, 0.0]
    kept, scores = keep_better_scoring(obs, models, f.init_poses, cand)
    np.testing.assert_array_equal(kept[0], f.gt_poses[0])
    np.testing.assert_array_equal(kept[1], f.init_poses[1])
    np.testing.assert_array_equal(kept[2:], cand[2:])  # the objects left alone stay where they were
    assert scores.shape == (len(models),)
    # with the starts' scores known (the chosen iteration's), only the candidates are scored: the same choice
    start = score_candidates(obs, models, f.init_poses)[0]
    again, again_scores = keep_better_scoring(obs, models, f.init_poses, cand, start)
    np.testing.assert_array_equal(again, kept)
    np.testing.assert_array_equal(again_scores, scores)
    lowered, _ = keep_better_scoring(obs, models, f.init_poses, cand, start - 1.0)  # the given scores are used
    np.testing.assert_array_equal(lowered, cand)
    # a tolerance keeps a candidate that scores less by at most that much: object 1's move, and no worse one
    loss = start[1] - score_candidates(obs, models, cand)[0][1]
    assert loss > 0
    tolerant, tolerant_scores = keep_better_scoring(obs, models, f.init_poses, cand, start, tolerance=loss + 1e-9)
    np.testing.assert_array_equal(tolerant[1], cand[1])
    assert tolerant_scores[1] == pytest.approx(start[1] - loss)
    strict, _ = keep_better_scoring(obs, models, f.init_poses, cand, start, tolerance=0.5 * loss)
    np.testing.assert_array_equal(strict[1], f.init_poses[1])


def test_an_icp_from_the_initial_poses_competes_so_a_policy_that_moves_off_costs_nothing(heldout, refiner, monkeypatch):
    """With ``init_icp_schedule`` every object ends at a score at least that of its initial pose and of the ICP
    from it; a policy that walks away from good detector poses (here: every step 6 cm sideways, beyond the
    polish's reach) then costs nothing: the result is as close to the truth as the ICP from the inits, where
    without the second ICP it is not (no scoring of the policy's iterations: its last step is taken)."""
    import spore_core.agent.refiner as agent_refiner
    from spore_core.agent.observation import observed_normal_image
    from spore_core.assessment.scoring import ObservedScene, score_candidates
    from spore_core.synthesis.detector import detector_frame

    reg, frames = heldout
    f = detector_frame(frames[1], reg, np.random.default_rng(3), miss_share=0.0)
    walk = agent_refiner._policy_candidates

    def walking_off(*args, **kwargs):
        history = walk(*args, **kwargs).copy()
        history[1:, :, 0, 3] += 0.06
        return history

    monkeypatch.setattr(agent_refiner, "_policy_candidates", walking_off)
    common = dict(
        polish_icp=True,
        use_scoring=False,
        evaluate_plausibility=False,
        init_icp_schedule=(8.0, 4.0, 2.0, 1.0),
        init_icp_iterations=12,
    )
    both = refine(f, reg, params=RefineParams(**common), policy=refiner.policy)
    alone = refine(f, reg, params=RefineParams(**{**common, "init_icp_schedule": ()}), policy=refiner.policy)
    icp_only = refine(
        f, reg, params=RefineParams(**{**common, "iterations": 0, "polish_icp": False}), policy=refiner.policy
    )
    models = [reg[int(i)] for i in f.object_ids]
    obs = ObservedScene(f.depth, f.K, f.labels, observed_normal_image(f.depth, f.K))
    s_init, s_icp, s_both = score_candidates(obs, models, np.stack([f.init_poses, icp_only.poses, both.poses]))
    assert np.all(s_both >= s_init - 1e-9) and np.all(s_both >= s_icp - 1e-9)
    err = lambda r: pose_errors(r.poses, f.gt_poses, f.object_ids, reg).ad  # noqa: E731
    assert err(both).mean() <= err(icp_only).mean() + 1e-3
    assert err(alone).mean() > err(both).mean() + 0.01
    with pytest.raises(ValueError, match="init_icp_iterations"):
        RefineParams(init_icp_schedule=(8.0, 4.0, 2.0, 1.0), init_icp_iterations=3)


def test_a_refined_pose_replaces_the_initial_one_only_by_the_margin(heldout, refiner):
    """``init_margin``: an object keeps its initial pose exactly unless its refined pose (the one returned without
    a margin) scores at least the margin above it, and then that pose is returned; the scores returned are those
    of the returned poses. The margin is set between the objects' gains so that both cases occur."""
    from spore_core.agent.observation import observed_normal_image
    from spore_core.assessment.scoring import ObservedScene, score_candidates
    from spore_core.synthesis.detector import detector_frame

    reg, frames = heldout
    f = detector_frame(frames[1], reg, np.random.default_rng(5), miss_share=0.0)
    params = dict(polish_icp=True, evaluate_plausibility=False, init_icp_schedule=(8.0, 4.0, 2.0, 1.0))
    free = refine(f, reg, params=RefineParams(**params), policy=refiner.policy)
    models = [reg[int(i)] for i in f.object_ids]
    obs = ObservedScene(f.depth, f.K, f.labels, observed_normal_image(f.depth, f.K))
    s_init, s_free = score_candidates(obs, models, np.stack([f.init_poses, free.poses]))
    gain = np.sort(s_free - s_init)
    assert len(gain) >= 2 and gain[-1] > gain[0] + 1e-3, "the frame must give the objects different gains"
    margin = 0.5 * (gain[0] + gain[-1])
    held = refine(f, reg, params=RefineParams(**params, init_margin=margin), policy=refiner.policy)
    kept = s_free < s_init + margin
    assert kept.any() and not kept.all()
    np.testing.assert_array_equal(held.poses[kept], f.init_poses[kept])
    np.testing.assert_array_equal(held.poses[~kept], free.poses[~kept])
    np.testing.assert_allclose(held.scores, np.where(kept, s_init, s_free), atol=1e-9)
    with pytest.raises(ValueError, match="init_margin"):
        RefineParams(init_margin=-0.1)


def test_an_icp_from_the_initial_poses_that_turns_past_the_limit_leaves_the_policys_pose(heldout, refiner, monkeypatch):
    """``init_icp_max_turn_deg``: a result of the ICP from the inits turned farther than the limit from its start
    never replaces the policy's pose, however well it scores (here: the ground truth, 20 degrees from inits turned
    off it); with a wider limit it competes and wins."""
    import spore_core.agent.refiner as agent_refiner
    from spore_core.geometry import axis_angle_to_matrix

    reg, frames = heldout
    turn = np.eye(4)
    turn[:3, :3] = axis_angle_to_matrix(np.array([0.0, 0.0, 1.0]), np.deg2rad(20.0))
    f = replace(frames[0], init_poses=frames[0].gt_poses @ turn)
    polish = agent_refiner._polish

    def to_the_truth(frame, models, poses, active, params, normal_image, from_init=False):
        return frame.gt_poses.copy() if from_init else polish(frame, models, poses, active, params, normal_image)

    monkeypatch.setattr(agent_refiner, "_polish", to_the_truth)
    params = dict(polish_icp=True, evaluate_plausibility=False, init_icp_schedule=(8.0, 4.0, 2.0, 1.0))
    gated = refine(f, reg, params=RefineParams(**params, init_icp_max_turn_deg=10.0), policy=refiner.policy)
    off = refine(f, reg, params=RefineParams(**{**params, "init_icp_schedule": ()}), policy=refiner.policy)
    wide = refine(f, reg, params=RefineParams(**params, init_icp_max_turn_deg=30.0), policy=refiner.policy)
    np.testing.assert_allclose(gated.poses, off.poses, atol=1e-9)
    at_truth = lambda r: np.all(np.isclose(r.poses, f.gt_poses, atol=1e-12), axis=(1, 2))  # noqa: E731
    assert at_truth(wide).any() and not at_truth(gated).any()
