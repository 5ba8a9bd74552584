"""Evaluation from bags: ground truth as input scores AUC 100, numbers match metrics computed directly from the
frames, and `spore eval` writes its JSON and PNG plots."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from spore_core.datasets.bop_io import read_bop_results_csv, write_bop_results_csv, write_bop_scene
from spore_core.frame import Frame
from spore_core.metrics import YCBV_AD_SYMMETRIC_IDS, PoseErrors, ar_mspd, ar_mssd, auc, mean_class_auc, pose_errors
from spore_ros.tools.bop_convert import convert_bop
from spore_ros.tools.cli import main
from spore_ros.tools.eval_plots import accuracy_curve, project
from spore_ros.tools.eval_report import format_table, report, write_results_csv
from spore_ros.tools.evaluation import (
    MethodRecord,
    bop_image_ids,
    evaluate_bags,
)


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
    for key in ("ad_recall_01d", "ad_recall_005d", "ad_recall_002d", "ar_mssd", "ar_mspd"):
        assert m[key] == 100.0
    assert m["pooled"]["ar_mssd"] == m["pooled"]["ar_mspd"] == 100.0
    assert set(m["per_class"]) == {str(int(i)) for f in frames for i in f.object_ids}
    assert all(c["ar_mssd"] == c["ar_mspd"] == 100.0 for c in m["per_class"].values())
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
    err = PoseErrors.concatenate(
        [
            pose_errors(
                b.init_poses, f.gt_poses, f.object_ids, registry, YCBV_AD_SYMMETRIC_IDS, K=f.K, image_width=f.size[1]
            )
            for b, f in zip(back, frames)
        ]
    )
    assert m["add_auc"] == pytest.approx(mean_class_auc(err.add, err.object_ids), abs=1e-9)
    assert m["pooled"]["ad_auc"] == pytest.approx(auc(err.ad), abs=1e-9)
    assert m["pooled"]["add_auc"] < 100.0  # the perturbation is visible
    assert m["ad_recall_01d"] == pytest.approx(100.0 * np.mean(err.ad < 0.1 * err.diameters))
    assert m["pooled"]["ar_mssd"] == pytest.approx(ar_mssd(err.mssd, err.diameters), abs=1e-9)
    assert m["pooled"]["ar_mspd"] == pytest.approx(ar_mspd(err.mspd, err.image_widths), abs=1e-9)
    assert m["pooled"]["ar_mspd"] < 100.0
    classes = np.unique(err.object_ids)
    assert m["ar_mssd"] == pytest.approx(
        np.mean([ar_mssd(err.mssd[err.object_ids == c], err.diameters[err.object_ids == c]) for c in classes])
    )


def test_cli_eval_writes_json_and_plots(bags: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "ev"
    rc = main(
        [
            "eval",
            str(bags["noisy"].parent),
            "--backend",
            "icp",
            "--out",
            str(out),
            "--max-frames",
            "1",
            "--overlays",
            "1",
        ]
    )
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
    assert rep["results_csv"] == {n: str(out / f"results_{n}.csv") for n in ("init", "icp")}
    assert sorted(p.name for p in out.iterdir() if p.suffix in (".csv", ".tmp")) == [
        "results_icp.csv",
        "results_init.csv",
    ]


def _csv_rows(path: Path) -> list[dict[str, str]]:
    lines = path.read_text().splitlines()
    assert lines[0] == "scene_id,im_id,obj_id,score,R,t,time"
    assert all(len(line.split(",")) == 7 and '"' not in line for line in lines)  # load_bop_results splits on ","
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_bop_results_csv_rows(bags: dict[str, Path], registry, tmp_path: Path) -> None:
    """One row per object per frame, BOP ids of the converted scene, R row-major and orthonormal, t the returned
    pose in mm, one time per image; bop_io's reader (the format bop_toolkit's load_bop_results reads) takes it."""
    from spore_ros.tools.bag_io import bag_frame_to_frame, read_frames

    run = evaluate_bags([bags["noisy"]], registry, "icp", keep_frames=2)
    inputs = [bag_frame_to_frame(bf) for bf in read_frames(bags["noisy"])]
    np.testing.assert_array_equal(run.methods["init"].poses[1], inputs[1].init_poses)  # init returns the bag's
    for name, rec in run.methods.items():
        rows = _csv_rows(write_results_csv(rec, tmp_path / f"results_{name}.csv"))
        assert len(rows) == sum(len(f.object_ids) for f in inputs)
        k = 0
        for im, frame in enumerate(inputs):
            image_rows = rows[k : k + len(frame.object_ids)]
            k += len(frame.object_ids)
            assert {(r["scene_id"], r["im_id"]) for r in image_rows} == {("1", str(im))}  # scene 000001, image im
            assert [int(r["obj_id"]) for r in image_rows] == frame.object_ids.tolist()
            assert len({r["time"] for r in image_rows}) == 1 and float(image_rows[0]["time"]) > 0
            for r, T in zip(image_rows, rec.poses[im]):
                R = np.array([float(x) for x in r["R"].split(" ")]).reshape(3, 3)
                t = np.array([float(x) for x in r["t"].split(" ")])
                np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
                assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-9)
                np.testing.assert_array_equal(R, T[:3, :3])
                np.testing.assert_allclose(t, T[:3, 3] * 1000.0, rtol=0, atol=1e-9)
                assert 0.0 <= float(r["score"]) <= 1.0
        assert sorted(read_bop_results_csv(tmp_path / f"results_{name}.csv")) == [(1, 0), (1, 1)]
    assert not np.array_equal(run.methods["icp"].poses[0], run.methods["init"].poses[0])  # the refined poses


def test_bop_image_ids_and_an_empty_results_csv(tmp_path: Path) -> None:
    assert bop_image_ids({"scene_id": "000048", "image_id": "17"}, 3, 5) == (48, 17)  # convert bop / ycbv
    assert bop_image_ids({"scene_id": "generated-0", "image_id": "2"}, 3, 5) == (3, 2)  # make-bag: the bag's place
    assert bop_image_ids({}, 3, 5) == (3, 5)
    assert bop_image_ids({"scene_id": "-1", "image_id": "x"}, 0, 9) == (0, 9)
    path = write_results_csv(MethodRecord("init"), tmp_path / "results_init.csv")
    assert path.read_text().splitlines() == ["scene_id,im_id,obj_id,score,R,t,time"]
    assert [p.name for p in tmp_path.iterdir()] == ["results_init.csv"]


def test_cli_eval_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    (tmp_path / "empty").mkdir()
    assert main(["eval", str(tmp_path / "empty"), "--out", str(tmp_path / "o")]) == 2
    (tmp_path / "x.mcap").write_bytes(b"not a bag")
    assert main(["eval", str(tmp_path / "x.mcap"), "--backend", "init", "--out", str(tmp_path / "o")]) == 1
    assert "not an MCAP file" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="2"):  # refused by argparse (exit status 2)
        main(["eval", str(tmp_path / "x.mcap"), "--max-frames", "-1"])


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
