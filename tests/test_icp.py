"""Point-to-plane ICP baseline on frames rendered here from primitive meshes."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from spore_core.frame import YCBV_K, Frame
from spore_core.geometry import axis_angle_to_matrix, make_pose
from spore_core.icp import TUNED_ESTIMATOR, IcpRefiner, load_icp_config
from spore_core.metrics import pose_errors
from spore_core.registry import ObjectRegistry, make_object_model
from spore_core.render import render_scene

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
    gt = np.stack([
        make_pose(axis_angle_to_matrix(rng.normal(size=3), rng.uniform(0, np.pi)), np.array([x, 0.02, 0.8]))
        for x in (-0.15, 0.0, 0.15)
    ])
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


def test_config_loader(tmp_path):
    cfg = tmp_path / "icp.yaml"
    cfg.write_text("threshold_frac: 0.07\niterations: 12\nvisible_only: false\nsweep: []\n")
    assert load_icp_config(cfg) == {
        "threshold_frac": 0.07, "iterations": 12, "visible_only": False, "estimator": TUNED_ESTIMATOR,
        "passes": 1,
    }
    r = IcpRefiner.from_config(cfg, iterations=5)
    assert (r.threshold_frac, r.iterations, r.visible_only) == (0.07, 5, False)
    with pytest.raises(ValueError, match="does not exist"):
        load_icp_config(tmp_path / "missing.yaml")
    both = tmp_path / "both.yaml"
    both.write_text(
        "threshold_frac: 0.2\nestimator: generalized\n"
        "per_estimator:\n  point_to_plane: {threshold_frac: 0.03, visible_only: false, add_auc: 80.0}\n"
    )
    assert load_icp_config(both)["estimator"] == "generalized"
    p2pl = load_icp_config(both, estimator="point_to_plane")
    assert (p2pl["estimator"], p2pl["threshold_frac"], p2pl["visible_only"]) == ("point_to_plane", 0.03, False)
    assert load_icp_config(both, estimator="generalized")["threshold_frac"] == 0.2
    bad = tmp_path / "bad.yaml"
    bad.write_text("- 1\n- 2\n")
    with pytest.raises(ValueError, match="mapping"):
        load_icp_config(bad)


@pytest.mark.parametrize("kwargs", [{"threshold_frac": 0.0}, {"threshold_frac": -1}, {"iterations": 0}, {"estimator": "p2p"}, {"passes": 0}])
def test_bad_arguments(kwargs):
    with pytest.raises(ValueError):
        IcpRefiner(**{"threshold_frac": 0.1, **kwargs})


@pytest.mark.slow  # generates two full-resolution scenes with pybullet settling and runs plausibility
def test_bench_refine_end_to_end(tmp_path):
    import importlib.util
    import json
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "bench" / "refine.py"
    spec = importlib.util.spec_from_file_location("bench_refine", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    out = tmp_path / "refine.json"
    assert bench.main(["--frames", "2", "--seed", "5", "--methods", "init,icp", "--out", str(out)]) == 0
    data = json.loads(out.read_text())
    assert set(data) == {"machine", "frames", "objects", "methods"}
    assert data["frames"] == 2 and data["objects"] >= 2 and "cores" in data["machine"]
    assert list(data["methods"]) == ["init", "icp"]
    keys = {"add_auc", "ad_auc", "adi_auc", "ad_recall_01d", "ad_recall_005d", "ad_recall_002d",
            "plausible_rate", "ms_per_frame", "ms_per_object"}
    for row in data["methods"].values():
        assert set(row) == keys
        assert all(0.0 <= row[k] <= 100.0 for k in keys - {"plausible_rate", "ms_per_frame", "ms_per_object"})
        assert row["plausible_rate"] is None or 0.0 <= row["plausible_rate"] <= 100.0
