"""Evaluation from bags: ground truth as input scores AUC 100, numbers match metrics computed directly from the
frames, and `spore eval` writes its JSON and PNG plots."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from spore_core.datasets.bop_io import write_bop_results_csv, write_bop_scene
from spore_core.frame import Frame
from spore_core.metrics import YCBV_AD_SYMMETRIC_IDS, PoseErrors, auc, mean_class_auc, pose_errors
from spore_ros.tools.cli import main
from spore_ros.tools.convert import convert_bop
from spore_ros.tools.eval_plots import accuracy_curve, project
from spore_ros.tools.evaluation import evaluate_bags, format_table, report


@pytest.fixture(scope="module")
def registry():
    from spore_core.objects.ycbv_models import ycbv_registry

    return ycbv_registry()


@pytest.fixture(scope="module")
def frames(registry) -> list[Frame]:
    from spore_core.synthesis.scene_gen import generate_frames

    return generate_frames(registry, 2, 21, n_objects=(3, 4), noise=False)


@pytest.fixture(scope="module")
def bags(frames: list[Frame], registry, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """One BOP scene converted twice: inits = ground truth (results CSV) and inits perturbed with seed 3."""
    root = tmp_path_factory.mktemp("eval")
    write_bop_scene(root / "000001", frames)
    csv = root / "gt.csv"
    write_bop_results_csv(csv, [(i, f.object_ids, f.gt_poses) for i, f in enumerate(frames)], 1)
    convert_bop(root / "000001", root / "gt", registry=registry, results_csv=csv, progress=False)
    convert_bop(root / "000001", root / "noisy", registry=registry, seed=3, progress=False)
    return {"gt": root / "gt" / "000001.mcap", "noisy": root / "noisy" / "000001.mcap"}


def test_ground_truth_as_input_scores_100(bags: dict[str, Path], registry, frames: list[Frame]) -> None:
    run = evaluate_bags([bags["gt"]], registry, "init")
    rep = report(run, registry)
    m = rep["methods"]["init"]
    n_obj = sum(len(f.object_ids) for f in frames)
    assert list(rep["methods"]) == ["init"] and rep["frames"] == 2 and m["objects_with_gt"] == n_obj
    for key in ("add_auc", "ad_auc", "adi_auc"):
        assert m[key] == pytest.approx(100.0, abs=1e-6)
        assert m["pooled"][key] == pytest.approx(100.0, abs=1e-6)
    for key in ("ad_recall_01d", "ad_recall_005d", "ad_recall_002d"):
        assert m[key] == 100.0
    assert set(m["per_class"]) == {str(int(i)) for f in frames for i in f.object_ids}
    assert run.methods["init"].all_errors().add.max() < 1e-6  # CSV stores mm as text: sub-micrometre
    assert sum(m["plausibility"]["counts"].values()) == n_obj
    assert m["latency_ms"]["total"]["mean"] > 0
    assert "init" in format_table(rep)


def test_numbers_match_metrics_on_the_frames(bags: dict[str, Path], registry, frames: list[Frame]) -> None:
    run = evaluate_bags([bags["noisy"]], registry, "init")
    m = report(run, registry)["methods"]["init"]
    # independent path: errors of the bag's init poses against the generated ground truth
    from spore_ros.tools.bag_io import bag_frame_to_frame, read_frames

    back = [bag_frame_to_frame(bf) for bf in read_frames(bags["noisy"])]
    err = PoseErrors.concatenate([pose_errors(b.init_poses, f.gt_poses, f.object_ids, registry,
                                              YCBV_AD_SYMMETRIC_IDS) for b, f in zip(back, frames)])
    assert m["add_auc"] == pytest.approx(mean_class_auc(err.add, err.object_ids), abs=1e-9)
    assert m["pooled"]["ad_auc"] == pytest.approx(auc(err.ad), abs=1e-9)
    assert m["pooled"]["add_auc"] < 100.0  # the perturbation is visible
    assert m["ad_recall_01d"] == pytest.approx(100.0 * np.mean(err.ad < 0.1 * err.diameters))


def test_cli_eval_writes_json_and_plots(bags: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "ev"
    rc = main(["eval", str(bags["noisy"].parent), "--backend", "icp", "--out", str(out), "--max-frames", "1",
               "--overlays", "1"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "ADD" in text and "icp" in text
    rep = json.loads((out / "eval.json").read_text())
    assert rep["backend"] == "icp" and rep["frames"] == 1 and set(rep["methods"]) == {"init", "icp"}
    for name in ("init", "icp"):
        assert 0.0 <= rep["methods"][name]["ad_auc"] <= 100.0
        assert rep["methods"][name]["latency_ms"]["refine"]["mean"] >= 0.0
    assert sorted(Path(p).name for p in rep["plots"]) == ["accuracy_curves.png", "overlay_0.png"]
    for p in rep["plots"]:
        img = cv2.imread(p)
        assert img is not None and img.shape[0] > 200 and img.std() > 5  # drawn, not blank


def test_cli_eval_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    (tmp_path / "empty").mkdir()
    assert main(["eval", str(tmp_path / "empty"), "--out", str(tmp_path / "o")]) == 2
    (tmp_path / "x.mcap").write_bytes(b"not a bag")
    assert main(["eval", str(tmp_path / "x.mcap"), "--backend", "init", "--out", str(tmp_path / "o")]) == 1
    assert "not an MCAP file" in capsys.readouterr().err
    assert main(["eval", str(tmp_path / "x.mcap"), "--max-frames", "-1"]) == 2


@settings(max_examples=30, deadline=None)
@given(errors=st.lists(st.floats(0.0, 0.2), min_size=1, max_size=30))
def test_accuracy_curve_is_monotone_and_reaches_100(errors: list[float]) -> None:
    th = np.linspace(0.0, 0.2, 50)
    curve = accuracy_curve(np.array(errors), th)
    assert np.all(np.diff(curve) >= 0) and curve[-1] == 100.0
    assert curve[0] == pytest.approx(100.0 * np.mean(np.array(errors) <= 0.0))


def test_project_matches_intrinsics() -> None:
    K = np.array([[500.0, 0, 320], [0, 510.0, 240], [0, 0, 1]])
    uv, front = project(K, np.array([[0.1, -0.2, 1.0], [0.0, 0.0, -1.0]]))
    np.testing.assert_allclose(uv[0], [370.0, 138.0])
    assert front.tolist() == [True, False]
    with pytest.raises(ValueError, match="empty"):
        accuracy_curve(np.zeros(0), np.zeros(3))
