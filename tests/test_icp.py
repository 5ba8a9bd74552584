"""Point-to-plane ICP baseline on frames rendered here from primitive meshes."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from spore_core.frame import YCBV_K, Frame
from spore_core.geometry import axis_angle_to_matrix, make_pose
from spore_core.icp.refiner import OPEN3D_THREADS, IcpRefiner
from spore_core.icp.settings import IcpSettings
from spore_core.metrics import pose_errors
from spore_core.objects.registry import ObjectRegistry, make_object_model
from spore_core.refine.backends import BackendError, load_backend_settings, make_backend
from spore_core.scene.render import render_scene

SIZE = (240, 320)
K = YCBV_K * np.array([[0.5], [0.5], [1.0]])  # half resolution keeps the test fast


@pytest.fixture(scope="module")
def registry() -> ObjectRegistry:
    reg = ObjectRegistry()
    reg.add(make_object_model(1, "box", trimesh.creation.box(extents=(0.12, 0.08, 0.05)), n_points=1024))
    # irregular convex hulls: no symmetry, so ADD measures every pose error
    rng = np.random.default_rng(7)
    for obj_id in (2, 3):
        hull = trimesh.convex.convex_hull(rng.uniform(-0.05, 0.05, (14, 3)) * (1.0, 0.8, 0.6))
        reg.add(make_object_model(obj_id, f"hull{obj_id}", hull, n_points=1024))
    return reg


def _scene(registry: ObjectRegistry, seed: int, t_err: float, r_err_deg: float) -> Frame:
    """Three objects at ~0.8 m rendered at their true poses; inits perturbed by t_err metres / r_err_deg."""
    rng = np.random.default_rng(seed)
    ids = np.array([1, 2, 3])
    gt = np.stack(
        [
            make_pose(axis_angle_to_matrix(rng.normal(size=3), rng.uniform(0, np.pi)), np.array([x, 0.02, 0.8]))
            for x in (-0.15, 0.0, 0.15)
        ]
    )
    render = render_scene([registry[i] for i in ids], gt, K, SIZE)
    init = gt.copy()
    for k in range(len(ids)):
        d = rng.normal(size=3)
        init[k, :3, 3] += t_err * d / np.linalg.norm(d)
        init[k, :3, :3] = axis_angle_to_matrix(rng.normal(size=3), np.deg2rad(r_err_deg)) @ gt[k, :3, :3]
    return Frame(depth=render.depth, K=K, labels=render.labels, object_ids=ids, init_poses=init, gt_poses=gt)


@pytest.mark.parametrize("seed,estimator", [(0, "generalized"), (1, "point_to_plane"), (1, "generalized")])
def test_icp_improves_small_perturbation(registry, seed, estimator):
    frame = _scene(registry, seed, t_err=0.01, r_err_deg=5.0)
    result = IcpRefiner(threshold_frac=0.1, estimator=estimator).refine(frame, registry)
    before = pose_errors(frame.init_poses, frame.gt_poses, frame.object_ids, registry).add
    after = pose_errors(result.poses, frame.gt_poses, frame.object_ids, registry).add
    assert result.refined_mask.all() and result.notes == ["", "", ""]
    assert np.all(after < 0.5 * before), (before, after)
    assert after.mean() < 0.003


def test_visible_source_beats_whole_model(registry):
    # the hidden back of the model has no observed counterpart and biases a whole-model fit
    frame = _scene(registry, 2, t_err=0.01, r_err_deg=5.0)
    err = {}
    for vis in (True, False):
        poses = IcpRefiner(threshold_frac=0.1, visible_only=vis).refine(frame, registry).poses
        err[vis] = pose_errors(poses, frame.gt_poses, frame.object_ids, registry).add.mean()
    assert err[True] < err[False]


def test_empty_mask_and_off_target_are_passed_through(registry):
    frame = _scene(registry, 3, t_err=0.01, r_err_deg=5.0)
    frame.labels[frame.labels == 2] = 0  # object 2 has no observed pixel
    frame.init_poses[2, :3, 3] += (0.0, 0.0, 5.0)  # object 3 initialised 5 m behind its observation
    result = IcpRefiner(threshold_frac=0.1).refine(frame, registry)
    assert result.refined_mask.tolist() == [True, False, False]
    assert "too few observed points (0 < 30)" in result.notes[1]
    assert "no correspondences" in result.notes[2]
    np.testing.assert_array_equal(result.poses[1:], frame.init_poses[1:])
    assert result.poses.shape == (3, 4, 4) and result.chosen_iteration.tolist()[1:] == [0, 0]


@pytest.mark.parametrize("estimator", ["generalized", "point_to_plane"])
def test_coarse_to_fine_recovers_what_a_fine_threshold_cannot(registry, estimator):
    # 3 cm / 10 deg off: a 5 % x diameter threshold (4-8 mm) sees no observed point; 4x, 2x, 1x pull it in
    frame = _scene(registry, 4, t_err=0.03, r_err_deg=10.0)
    before = pose_errors(frame.init_poses, frame.gt_poses, frame.object_ids, registry).add
    fine = IcpRefiner(threshold_frac=0.05, estimator=estimator, schedule=(1.0,)).refine(frame, registry)
    assert not fine.refined_mask.any() and all("no correspondences" in n for n in fine.notes)
    np.testing.assert_array_equal(fine.poses, frame.init_poses)
    ctf = IcpRefiner(threshold_frac=0.05, estimator=estimator, schedule=(4.0, 2.0, 1.0), centroid_init=True)
    result = ctf.refine(frame, registry)
    after = pose_errors(result.poses, frame.gt_poses, frame.object_ids, registry).add
    assert result.refined_mask.sum() >= 2, result.notes
    assert np.median(after) < 0.1 * np.median(before), (before, after)


@pytest.mark.parametrize(
    "make",
    [
        # a 3 cm error on a 9 cm object needs a first stage wider than it: 8 x 0.05 d = 3.6 cm (4 x is 1.8 cm, and
        # then whether an object is caught depends on float noise in its visible points)
        lambda: IcpRefiner(threshold_frac=0.05, schedule=(8.0, 4.0, 2.0, 1.0), estimator="generalized"),
        IcpRefiner,  # the tuned default (a schedule, no centroid init), whatever the tuning chose
    ],
)
def test_generalized_schedule_alone_recovers_the_same_error(registry, make):
    frame = _scene(registry, 4, t_err=0.03, r_err_deg=10.0)
    before = pose_errors(frame.init_poses, frame.gt_poses, frame.object_ids, registry).add
    result = make().refine(frame, registry)
    after = pose_errors(result.poses, frame.gt_poses, frame.object_ids, registry).add
    assert result.refined_mask.all() and np.all(after < 0.2 * before), (before, after, result.notes)


@pytest.mark.parametrize(
    "estimator,name", [("generalized", "registration_generalized_icp"), ("point_to_plane", "registration_icp")]
)
def test_schedule_is_honoured_and_an_empty_stage_is_skipped(registry, monkeypatch, estimator, name):
    frame = _scene(registry, 0, t_err=0.01, r_err_deg=5.0)
    reg = o3d.pipelines.registration
    real = getattr(reg, name)
    calls: list[tuple[float, int]] = []

    def spy(source, target, dist, init, estimation, criteria):
        calls.append((dist, criteria.max_iteration))
        if len(calls) == 1:  # the first (coarsest) stage "finds nothing": the later stages must still run
            return reg.RegistrationResult()
        return real(source, target, dist, init, estimation, criteria)

    monkeypatch.setattr(reg, name, spy)
    refiner = IcpRefiner(threshold_frac=0.1, iterations=31, schedule=(3.0, 1.5, 1.0), estimator=estimator)
    model = registry[2]  # an irregular hull: point-to-plane may slide along the box's single visible face
    T, note = refiner.refine_object(frame, model, frame.init_poses[1])
    assert note == ""
    assert refiner.stage_iterations() == [11, 10, 10]  # the total budget (31) split, remainder first
    expected = [(m * 0.1 * model.diameter, n) for m, n in zip((3.0, 1.5, 1.0), (11, 10, 10))]
    assert [c[1] for c in calls] == [e[1] for e in expected]
    np.testing.assert_allclose([c[0] for c in calls], [e[0] for e in expected])
    err = pose_errors(np.stack([frame.init_poses[1], T]), frame.gt_poses[[1, 1]], np.array([2, 2]), registry)
    assert err.add[1] < 0.5 * err.add[0]


@settings(max_examples=25, deadline=None)
@given(st.lists(st.floats(0.1, 10.0), min_size=1, max_size=5), st.integers(5, 60), st.floats(0.01, 0.5))
def test_stage_split_property(multipliers, iterations, frac):
    schedule = sorted(multipliers, reverse=True)
    r = IcpRefiner(threshold_frac=frac, iterations=iterations, schedule=schedule)
    its = r.stage_iterations()
    assert sum(its) == iterations and len(its) == len(schedule) and max(its) - min(its) <= 1
    assert r.schedule == tuple(schedule)


def test_backend_settings_loader(tmp_path):
    cfg = tmp_path / "backends.yaml"
    cfg.write_text("icp:\n  threshold_frac: 0.07\n  iterations: 12\n  visible_only: false\n")
    s = load_backend_settings(cfg)
    assert s["icp"] == IcpSettings(threshold_frac=0.07, iterations=12, visible_only=False)
    assert (s["icp"].estimator, s["icp"].schedule, s["icp"].centroid_init) == (
        "generalized",
        (8.0, 4.0, 2.0, 1.0),
        False,
    )
    r = make_backend("icp", {}, settings=s["icp"], iterations=5)
    assert (r.threshold_frac, r.iterations, r.visible_only) == (0.07, 5, False)
    with pytest.raises(BackendError, match="missing.yaml"):
        load_backend_settings(tmp_path / "missing.yaml")
    both = tmp_path / "both.yaml"
    both.write_text(
        "icp:\n  threshold_frac: 0.2\n  estimator: point_to_plane\n  schedule: [4, 2, 1]\n"
        "  centroid_init: true\nicp_p2pl: {threshold_frac: 0.03, visible_only: false}\n"
    )
    best = load_backend_settings(both)["icp"]
    assert (best.estimator, best.schedule, best.centroid_init) == ("point_to_plane", (4.0, 2.0, 1.0), True)
    # icp_p2pl is the single-threshold point-to-plane setting (the paper's P2Pl-ICP row) whatever the file adds
    p2pl = load_backend_settings(both)["icp_p2pl"]
    assert (p2pl.estimator, p2pl.threshold_frac, p2pl.visible_only) == ("point_to_plane", 0.03, False)
    assert (p2pl.schedule, p2pl.centroid_init) == ((1.0,), False)
    assert make_backend("icp_p2pl", {}, settings=p2pl).schedule == (1.0,)
    no_list = tmp_path / "no_list.yaml"
    no_list.write_text("icp: {schedule: 4}\n")
    with pytest.raises(BackendError, match="schedule must be a non-empty list"):
        load_backend_settings(no_list)
    bad = tmp_path / "bad.yaml"
    bad.write_text("- 1\n- 2\n")
    with pytest.raises(BackendError, match="mapping"):
        load_backend_settings(bad)
    typo = tmp_path / "typo.yaml"
    typo.write_text("icp: {threshold: 0.1}\n")
    with pytest.raises(BackendError, match=r"backend 'icp': unknown setting\(s\) \['threshold'\]"):
        load_backend_settings(typo)
    other = tmp_path / "other.yaml"
    other.write_text("icpp: {}\n")
    with pytest.raises(BackendError, match=r"unknown backend\(s\) \['icpp'\]"):
        load_backend_settings(other)


def test_the_shipped_backend_settings_are_the_tuned_defaults():
    """config/backends.yaml (what the node, the tools and bench read) holds the tuned ICP settings of
    IcpSettings' defaults, and the learned backends' defaults of RefineParams (spore_icp: with its polish)."""
    from spore_core.agent.refine_params import RefineParams
    from spore_core.refine.backends import (
        BACKENDS,
        SPORE_ICP_INIT_MARGIN,
        SPORE_ICP_INIT_SCHEDULE,
        SPORE_ICP_INIT_TOLERANCE,
    )

    shipped = load_backend_settings(Path(__file__).resolve().parents[1] / "config" / "backends.yaml")
    assert shipped["icp"] == IcpSettings()
    assert shipped["spore"].refine == RefineParams() and shipped["spore"].weights == ""
    assert shipped["spore_icp"].refine == RefineParams(
        polish_icp=True,
        init_icp_schedule=SPORE_ICP_INIT_SCHEDULE,
        init_icp_tolerance=SPORE_ICP_INIT_TOLERANCE,
        init_margin=SPORE_ICP_INIT_MARGIN,
    )
    assert BACKENDS["spore_icp"].settings().refine == shipped["spore_icp"].refine  # the file and the registry agree


@pytest.mark.parametrize(
    "kwargs",
    [
        {"threshold_frac": 0.0},
        {"threshold_frac": -1},
        {"iterations": 0},
        {"estimator": "p2p"},
        {"passes": 0},
        {"schedule": ()},
        {"schedule": (2.0, 0.0)},
        {"schedule": (1.0, 2.0)},
        {"schedule": (4.0, float("nan"))},
        {"schedule": (4.0, 2.0, 1.0), "iterations": 2},
        {"render_stride": 0},
    ],
)
def test_bad_arguments(kwargs):
    with pytest.raises(ValueError):
        IcpRefiner(**{"threshold_frac": 0.1, **kwargs})


def _bench_refine():
    """bench/refine.py as a module (it is a script, not a package member)."""
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "bench" / "refine.py"
    spec = importlib.util.spec_from_file_location("bench_refine", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    return bench


@pytest.mark.slow  # generates two full-resolution scenes with pybullet settling and runs plausibility
def test_bench_refine_end_to_end(tmp_path):
    import json

    bench = _bench_refine()
    out = tmp_path / "refine.json"
    assert bench.main(["--frames", "2", "--seed", "5", "--methods", "init,icp", "--out", str(out)]) == 0
    data = json.loads(out.read_text())
    assert set(data) == {"command", "machine", "date", "frames", "objects", "tail", "hypotheses", "methods"}
    assert data["frames"] == 2 and data["objects"] >= 2 and "cores" in data["machine"] and data["tail"] == "default"
    assert list(data["methods"]) == ["init", "icp"]
    keys = {
        "add_auc",
        "ad_auc",
        "adi_auc",
        "ad_recall_01d",
        "ad_recall_005d",
        "ad_recall_002d",
        "plausible_rate",
        "plausible_rate_gt",
        "ms_per_frame",
        "ms_per_object",
        "share_ad_over_01d",
    }
    for row in data["methods"].values():
        assert set(row) == keys
        assert all(0.0 <= row[k] <= 100.0 for k in keys - {"plausible_rate_gt", "ms_per_frame", "ms_per_object"})
        assert row["plausible_rate_gt"] is None or 0.0 <= row["plausible_rate_gt"] <= 100.0


# -- the batched generalized ICP (all objects of a frame at once: the spore_icp polish) ----------------------
def _rotation_deg(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    cos = (np.einsum("nij,nij->n", A[:, :3, :3], B[:, :3, :3]) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


@pytest.mark.parametrize(
    "seed,t_err,r_err,schedule", [(0, 0.01, 5.0, (2.0, 1.0)), (4, 0.03, 10.0, (8.0, 4.0, 2.0, 1.0))]
)
def test_batched_gicp_converges_and_agrees_with_the_per_object_path(registry, seed, t_err, r_err, schedule):
    frame = _scene(registry, seed, t_err=t_err, r_err_deg=r_err)
    models = [registry[int(i)] for i in frame.object_ids]
    icp = IcpRefiner(threshold_frac=0.05, iterations=30, schedule=schedule, estimator="generalized")
    batched, notes = icp.refine_objects(frame, models, frame.init_poses)
    per_object = np.stack([icp.refine_object(frame, m, T)[0] for m, T in zip(models, frame.init_poses)])
    assert notes == ["", "", ""]
    before = pose_errors(frame.init_poses, frame.gt_poses, frame.object_ids, registry).add
    after = pose_errors(batched, frame.gt_poses, frame.object_ids, registry).add
    assert np.all(after < 0.2 * before) and after.mean() < 0.003, (before, after)
    # the same estimator, correspondences and stopping rule: round-off apart (Open3D sums in thread order)
    assert np.abs(batched[:, :3, 3] - per_object[:, :3, 3]).max() < 2e-4
    assert _rotation_deg(batched, per_object).max() < 0.2


def test_batched_gicp_with_image_normals_for_the_targets_converges_like_the_radius_search(registry):
    """target_normals="image": the observed-normal image at the target pixels, averaged in the voxels, replaces the
    radius-search normals; from a close start it converges too, within a millimetre of the search's ADD (the image
    normals are blurred, so a box's edges pull a little)."""
    from spore_core.agent.observation import observed_normal_image

    frame = _scene(registry, 0, t_err=0.01, r_err_deg=5.0)
    models = [registry[int(i)] for i in frame.object_ids]
    normals = observed_normal_image(frame.depth, frame.K, roi=frame.labels > 0)
    pca = IcpRefiner(iterations=10, schedule=(1.0,))
    image = IcpRefiner(iterations=10, schedule=(1.0,), target_normals="image")
    T_pca, _ = pca.refine_objects(frame, models, frame.init_poses, normals)  # "pca" ignores the image
    T_img, notes = image.refine_objects(frame, models, frame.init_poses, normals)
    T_none, _ = image.refine_objects(frame, models, frame.init_poses)  # no image given: the radius search
    np.testing.assert_array_equal(T_none, T_pca)
    assert notes == ["", "", ""] and not np.allclose(T_img, T_pca)
    before = pose_errors(frame.init_poses, frame.gt_poses, frame.object_ids, registry).add
    after = pose_errors(T_img, frame.gt_poses, frame.object_ids, registry).add
    after_pca = pose_errors(T_pca, frame.gt_poses, frame.object_ids, registry).add
    assert np.all(after < 0.3 * before) and after.mean() < after_pca.mean() + 1e-3, (before, after, after_pca)
    cloud = image.target_cloud(
        frame,
        models[0].id,
        normals=normals[frame.labels == models[0].id][(frame.depth[frame.labels == models[0].id] > 0)],
    )
    n = np.asarray(cloud.normals)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-9)
    assert np.all(np.einsum("ij,ij->i", n, np.asarray(cloud.points)) < 0)  # facing the camera
    with pytest.raises(ValueError, match="target_normals"):
        IcpSettings(target_normals="mesh")


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 3), stride=st.integers(1, 4))
def test_a_strided_target_is_the_masks_pixels_on_every_nth_row_and_column(registry, seed, stride):
    frame = _scene(registry, seed, t_err=0.01, r_err_deg=5.0)
    icp = IcpRefiner(target_stride=stride)
    ids = [int(i) for i in frame.object_ids]
    for obj_id, (v, u), (v1, u1) in zip(ids, icp.target_pixels(frame, ids), frame.pixels_by_id(ids)):
        every = {(a, b) for a, b in zip(v1.tolist(), u1.tolist()) if a % stride == 0 and b % stride == 0}
        assert list(zip(v.tolist(), u.tolist())) == sorted(every)  # the same pixels, in row-major order
        np.testing.assert_array_equal(
            icp.target_points(frame, obj_id), frame.points_by_id([obj_id])[0][(v1 % stride == 0) & (u1 % stride == 0)]
        )
    if stride == 1:  # the target of the unstrided default is the frame's own points, bit for bit
        np.testing.assert_array_equal(
            np.asarray(icp.target_cloud(frame, ids[0]).points),
            np.asarray(icp.target_cloud(frame, ids[0], frame.points_of(ids[0])).points),
        )


def test_a_strided_target_converges_like_the_full_one(registry):
    frame = _scene(registry, 1, t_err=0.01, r_err_deg=5.0)
    models = [registry[int(i)] for i in frame.object_ids]
    before = pose_errors(frame.init_poses, frame.gt_poses, frame.object_ids, registry).add
    after = {}
    for stride in (1, 2):
        icp = IcpRefiner(iterations=10, schedule=(1.0,), voxel_m=0.004, target_stride=stride)
        poses, notes = icp.refine_objects(frame, models, frame.init_poses)
        assert notes == [""] * len(models)
        after[stride] = pose_errors(poses, frame.gt_poses, frame.object_ids, registry).add
    assert np.all(after[2] < 0.3 * before) and after[2].mean() < after[1].mean() + 1e-3, (before, after)
    with pytest.raises(ValueError, match="target_stride"):
        IcpSettings(target_stride=0)


def test_batched_gicp_passes_through_what_the_per_object_path_passes_through(registry):
    frame = _scene(registry, 3, t_err=0.01, r_err_deg=5.0)
    frame.labels[frame.labels == 2] = 0  # object 2 has no observed pixel
    frame.init_poses[2, :3, 3] += (0.0, 0.0, 5.0)  # object 3 initialised 5 m behind its observation
    icp = IcpRefiner(threshold_frac=0.1)
    models = [registry[int(i)] for i in frame.object_ids]
    poses, notes = icp.refine_objects(frame, models, frame.init_poses)
    assert notes == [icp.refine_object(frame, m, T)[1] for m, T in zip(models, frame.init_poses)]
    assert notes[0] == "" and "too few observed points (0 < 30)" in notes[1] and "no correspondences" in notes[2]
    np.testing.assert_array_equal(poses[1:], frame.init_poses[1:])
    with pytest.raises(ValueError, match="generalized ICP only"):
        IcpRefiner(estimator="point_to_plane").refine_objects(frame, models, frame.init_poses)


def test_batched_normal_equations_match_a_direct_construction():
    """One Gauss-Newton step of batched_gicp = per object the solve of J^T M^-1 J x = -J^T M^-1 d built point by
    point; objects are summed apart (object 1 has no points and gets the identity)."""
    from spore_core.icp.batched import SceneTargets, _gauss_newton_step, plane_covariances, vector6_to_pose

    rng = np.random.default_rng(3)
    tgt = rng.normal(size=(300, 3)) * 0.05 + [0.0, 0.0, 0.7]
    n_t = rng.normal(size=(300, 3))
    n_t /= np.linalg.norm(n_t, axis=1, keepdims=True)
    p = tgt + rng.normal(size=tgt.shape) * 0.003
    n_s = rng.normal(size=(300, 3))
    n_s /= np.linalg.norm(n_s, axis=1, keepdims=True)
    seg = np.repeat([0, 2], [120, 180])
    idx = np.arange(300)
    idx[::7] = -1  # points without a correspondence do not count
    targets = SceneTargets([tgt[:120], np.zeros((0, 3)), tgt[120:]], [n_t[:120], np.zeros((0, 3)), n_t[120:]])
    update = _gauss_newton_step(p, n_s, seg, idx, targets, 3)
    A, b = np.zeros((3, 6, 6)), np.zeros((3, 6))
    for k in np.nonzero(idx >= 0)[0]:
        Minv = np.linalg.inv(plane_covariances(n_s[k : k + 1])[0] + plane_covariances(n_t[k : k + 1])[0])
        x, y, z = p[k]
        J = np.hstack([-np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]]), np.eye(3)])
        A[seg[k]] += J.T @ Minv @ J
        b[seg[k]] += J.T @ Minv @ (p[k] - tgt[k])
    for o in (0, 2):
        np.testing.assert_allclose(update[o], vector6_to_pose(-np.linalg.solve(A[o], b[o])[None])[0], atol=1e-12)
    np.testing.assert_array_equal(update[1], np.eye(4))
    np.testing.assert_allclose(
        vector6_to_pose(np.array([[0.0, 0.0, np.pi / 2, 1.0, 2.0, 3.0]]))[0],
        [[0, -1, 0, 1], [1, 0, 0, 2], [0, 0, 1, 3], [0, 0, 0, 1]],
        atol=1e-12,
    )


def test_strided_visible_source_is_every_other_pixel_of_the_full_rendering(registry):
    from spore_core.scene.render import project_bbox, raycaster_for

    frame = _scene(registry, 0, t_err=0.01, r_err_deg=5.0)
    model, T = registry[2], frame.init_poses[1]
    window = project_bbox(model, T, frame.K, frame.size)
    rc = raycaster_for(model)
    full = rc.cast(T, frame.K, window, frame.size)[0][0]
    np.testing.assert_array_equal(rc.cast_depth(T, frame.K, window, frame.size), full)  # the same rays
    np.testing.assert_array_equal(rc.cast_depth(T, frame.K, window, frame.size, 2), full[::2, ::2])
    dense = IcpRefiner(voxel_m=0.0).source_points(model, T, frame)
    strided = IcpRefiner(voxel_m=0.0, render_stride=2).source_points(model, T, frame)
    # a subset of the same surface points (the hits of every 2nd row and column), a quarter of them
    assert 0.2 * len(dense) < len(strided) < 0.3 * len(dense)
    assert (np.abs(dense[None, :, :] - strided[:, None, :]).max(axis=2).min(axis=1) < 1e-12).all()


def test_refining_twice_gives_the_same_bits_whatever_open3d_was_allowed(registry, monkeypatch):
    """Open3D on every core: a refiner runs its ICP on one thread, whose sums come in one order; the raw poses
    (before any grid) of two runs agree bit for bit (on several threads generalized ICP gave poses ~1e-14 apart),
    and the process's limit is given back afterwards."""
    frame = _scene(registry, 0, t_err=0.01, r_err_deg=5.0)
    seen = []
    icp_call = o3d.pipelines.registration.registration_icp
    monkeypatch.setattr(
        o3d.pipelines.registration,
        "registration_icp",
        lambda *a, **k: seen.append(o3d.utility.get_max_threads()) or icp_call(*a, **k),
    )
    for estimator in ("generalized", "point_to_plane"):
        o3d.utility.set_max_threads(0)  # no limit: all cores
        limit = o3d.utility.get_max_threads()
        runs = [IcpRefiner(threshold_frac=0.1, estimator=estimator).refine(frame, registry).poses for _ in range(3)]
        assert o3d.utility.get_max_threads() == limit
        assert all(r.tobytes() == runs[0].tobytes() for r in runs[1:]), estimator
        assert not np.array_equal(runs[0], frame.init_poses)
    assert seen and set(seen) == {OPEN3D_THREADS}  # the point-to-plane calls ran on one thread


def as_from_an_object_store(obj):
    """``obj`` after pickle protocol 5 with its buffers handed back read-only: the read-only arrays a Ray worker
    gets from the object store (``ray.get`` maps them without a copy)."""
    buffers = []
    data = pickle.dumps(obj, protocol=5, buffer_callback=buffers.append)
    return pickle.loads(data, buffers=[memoryview(b.raw()).toreadonly() for b in buffers])


def test_a_read_only_registry_refines_as_a_writable_one(registry):
    """Object 3 initialised 5 m behind its observation shows too few rendered points: its whole model is the
    source, a read-only array in a registry from the object store; Open3D needs a writable one."""
    frame = _scene(registry, 3, t_err=0.01, r_err_deg=5.0)
    frame.init_poses[2, :3, 3] += (0.0, 0.0, 5.0)
    shared = as_from_an_object_store(registry)
    assert not shared[3].points.flags.writeable
    for estimator in ("generalized", "point_to_plane"):
        icp = IcpRefiner(threshold_frac=0.1, estimator=estimator)
        whole = IcpRefiner(threshold_frac=0.1, estimator=estimator, visible_only=False)
        assert np.array_equal(*(r.source_points(registry[3], frame.init_poses[2], frame) for r in (icp, whole)))
        a, b = icp.refine(frame, registry), icp.refine(frame, shared)
        assert a.notes == b.notes and a.poses.tobytes() == b.poses.tobytes(), estimator


@pytest.mark.slow  # generates a full-resolution scene with pybullet settling
def test_bench_refine_detector_tail_reports_the_worse_shares(tmp_path):
    """``--tail detector``: both mask kinds as rows, the baseline's and the init's AD as references."""
    import json

    bench = _bench_refine()
    out = tmp_path / "detector.json"
    assert (
        bench.main(
            [
                "--frames",
                "1",
                "--seed",
                "5",
                "--tail",
                "detector",
                "--methods",
                "init,icp_c2f",
                "--no-plausibility",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    data = json.loads(out.read_text())
    assert data["tail"] == "detector" and data["missed_objects"] >= 0
    assert list(data["methods"]) == ["init", "icp_c2f", "init_rendered_masks", "icp_c2f_rendered_masks"]
    for name, row in data["methods"].items():
        assert row["share_worse_init_5mm"] is not None and 0.0 <= row["share_worse_best_5mm"] <= 100.0
        if name.startswith("init"):
            assert row["share_worse_init_5mm"] == 0.0
        else:  # the better of the init and itself is never more than 5 mm below itself
            assert row["share_worse_best_5mm"] == 0.0
    assert data["methods"]["init"]["mean_ad_mm"] == data["methods"]["init_rendered_masks"]["mean_ad_mm"]
