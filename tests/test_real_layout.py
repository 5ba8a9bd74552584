"""A YCB-Video frame set in the original layout, as real downloads are, end to end: `spore convert ycbv` with
PoseCNN results (a missed object, a duplicate low-score roi, an object seen only with a low score), `spore replay
--backend icp`, and `spore eval --backend init`, which must reproduce the init AUC computed directly from the
fixture's ground truth and initial poses.

What mimics the real files (docs/datasets.md, "Accepted layouts"):
- ``YCB_Video_Dataset/data/<seq>/<frame>-depth.png`` uint16 at ``factor_depth`` 10000, ``-label.png`` uint8,
  ``-meta.mat`` with ``cls_indexes`` (N, 1), ``poses`` (3, 4, N) whose rotations are orthonormal only to
  1.1e-6 .. 2e-6 (as measured on real frames), ``intrinsic_matrix`` (3, 3), ``factor_depth`` (1, 1), and the
  real files' other entries (``center``, ``rotation_translation_matrix``), plus ``-color.png`` and ``-box.txt``;
- ``image_sets/keyframe.txt`` (``<seq>/<frame>`` lines; a frame of the data folder that is not a key frame);
- ``models/<name>/points.xyz`` only (metres, 6 decimals; only the objects used, to keep the test short);
- ``YCB_Video_toolbox/results_PoseCNN_RSS2018/<k>.mat`` numbered by keyframe line: ``rois`` (N, 7) with the
  class in column 1 and the score in column 6, ``poses`` (N, 7) = quaternion w, x, y, z + translation in metres.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pytest
import scipy.io
from test_model_io import write_points_only_models
from test_ycbv_io import imprecise, orthonormality_error

from spore_core.datasets.ycbv_io import DEPTH_SUFFIX, LABEL_SUFFIX, META_SUFFIX, write_posecnn_result, write_ycbv_frame
from spore_core.metrics import YCBV_AD_SYMMETRIC_IDS, PoseErrors, pose_errors, summarize
from spore_core.objects.ycbv_models import YCBV_NAMES, ycbv_registry
from spore_core.synthesis.scene_gen import generate_scene_frames
from spore_ros.tools.bag_io import iter_messages, read_metadata
from spore_ros.tools.cli import main

#: object sets of the real test videos 0048 and 0049, frames per sequence
SEQUENCES = {"0048": ([1, 6, 14, 19, 20], 3), "0049": ([3, 6, 9, 13], 2)}
NOT_A_KEYFRAME = "0048/000003"
MIN_SCORE = 0.1


@dataclass
class RealLayout:
    """The fixture's folders and what a correct conversion keeps: per key frame the kept object ids with their
    ground truth and initial poses as written (imprecise matrices, before any projection)."""

    root: Path
    data: Path
    models: Path
    keyframes: Path
    posecnn: Path
    kept: dict[str, tuple[list[int], np.ndarray, np.ndarray]] = field(default_factory=dict)
    without_init: int = 0


def _write_real_extras(ref_folder: Path, name: str, labels: np.ndarray, ids: np.ndarray) -> None:
    """The real files' other entries and files, which readers must ignore."""
    meta_path = ref_folder / f"{name}{META_SUFFIX}"
    m = {k: v for k, v in scipy.io.loadmat(str(meta_path)).items() if not k.startswith("__")}
    ys, xs = [np.array([np.nonzero(labels == i)[a].mean() for i in ids]) for a in (0, 1)]
    m["center"] = np.c_[xs, ys]
    m["rotation_translation_matrix"] = np.eye(4)[:3]
    scipy.io.savemat(str(meta_path), m)
    cv2.imwrite(str(ref_folder / f"{name}-color.png"), np.zeros(labels.shape + (3,), np.uint8))
    (ref_folder / f"{name}-box.txt").write_text("".join(f"{YCBV_NAMES[int(i)]} 0 0 1 1\n" for i in ids))


def _detections(
    rng: np.random.Generator, k: int, ids: np.ndarray, init: np.ndarray
) -> tuple[list[int], list[np.ndarray], list[float], list[int]]:
    """PoseCNN-like rois of key frame k: (classes, poses, scores, ids left without an init at MIN_SCORE)."""
    cls, poses, scores = [int(i) for i in ids], list(init), list(rng.uniform(0.6, 1.0, len(ids)))
    lost: list[int] = []
    if k == 1:  # a duplicate low-score roi of the first object, 25 cm off: the better one wins
        far = init[0].copy()
        far[:3, 3] += 0.25
        cls, poses, scores = cls + [cls[0]], poses + [far], scores + [0.03]
    if k == 2:  # the detector missed an object
        lost, cls, poses, scores = [cls[1]], cls[:1] + cls[2:], poses[:1] + poses[2:], scores[:1] + scores[2:]
    if k == 3:  # an object seen only with a score below MIN_SCORE
        scores[-1] = 0.05
        lost = [cls[-1]]
    return cls, poses, scores, lost


def build_real_layout(root: Path, seed: int = 48) -> RealLayout:
    """Write the YCB-Video frame set of the module docstring under ``root``."""
    rng = np.random.default_rng(seed)
    stand_ins = ycbv_registry()
    ds = root / "YCB_Video_Dataset"
    lay = RealLayout(
        root,
        ds / "data",
        ds / "models",
        ds / "image_sets" / "keyframe.txt",
        root / "YCB_Video_toolbox" / "results_PoseCNN_RSS2018",
    )
    keys: list[str] = []
    for seq, (ids, n) in SEQUENCES.items():
        for j, f in enumerate(generate_scene_frames(stand_ins, rng, n_views=n, object_ids=ids, noise=True)):
            name = f"{j + 1:06d}"
            f.gt_poses = imprecise(f.gt_poses, rng)
            write_ycbv_frame(lay.data / seq, name, f)
            _write_real_extras(lay.data / seq, name, f.labels, f.object_ids)
            key = f"{seq}/{name}"
            if key == NOT_A_KEYFRAME:
                continue
            cls, poses, scores, lost = _detections(rng, len(keys), f.object_ids, f.init_poses)
            write_posecnn_result(lay.posecnn / f"{len(keys):06d}.mat", cls, np.stack(poses), scores)
            keep = np.isin(f.object_ids, lost, invert=True)
            lay.kept[key] = (f.object_ids[keep].tolist(), f.gt_poses[keep], f.init_poses[keep])
            lay.without_init += len(lost)
            keys.append(key)
    lay.keyframes.parent.mkdir(parents=True)
    lay.keyframes.write_text("".join(f"{k}\n" for k in keys))
    write_points_only_models(lay.models, sorted({i for ids, _ in SEQUENCES.values() for i in ids}))
    return lay


def direct_init_auc(lay: RealLayout, registry) -> dict[str, float]:
    """ADD / AD / ADI AUC (class mean) of the written initial poses against the written ground truth."""
    errors = [pose_errors(init, gt, ids, registry, YCBV_AD_SYMMETRIC_IDS) for ids, gt, init in lay.kept.values()]
    return summarize(PoseErrors.concatenate(errors), per_class=True)


def test_files_look_like_the_real_ones(tmp_path: Path) -> None:
    lay = build_real_layout(tmp_path)
    depth = cv2.imread(str(lay.data / "0048" / f"000001{DEPTH_SUFFIX}"), cv2.IMREAD_UNCHANGED)
    labels = cv2.imread(str(lay.data / "0048" / f"000001{LABEL_SUFFIX}"), cv2.IMREAD_UNCHANGED)
    assert depth.dtype == np.uint16 and labels.dtype == np.uint8 and depth.shape == labels.shape == (480, 640)
    m = scipy.io.loadmat(str(lay.data / "0048" / f"000001{META_SUFFIX}"))
    n = len(m["cls_indexes"])
    assert m["cls_indexes"].shape == (n, 1) and m["poses"].shape == (3, 4, n) and m["intrinsic_matrix"].shape == (3, 3)
    assert m["factor_depth"].tolist() == [[10000.0]]
    err = orthonormality_error(np.transpose(np.concatenate([m["poses"], np.zeros((1, 4, n))]), (2, 0, 1)))
    assert np.all((err >= 1.1e-6) & (err <= 2.0e-6 + 1e-9))
    r = scipy.io.loadmat(str(lay.posecnn / "000001.mat"))
    assert r["rois"].shape[1] == 7 and r["poses"].shape == (len(r["rois"]), 7)
    assert len(lay.keyframes.read_text().splitlines()) == 4 and NOT_A_KEYFRAME not in lay.keyframes.read_text()


@pytest.mark.slow
def test_convert_replay_and_eval_end_to_end(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    lay = build_real_layout(tmp_path)
    bags = tmp_path / "bags" / "ycbv_test"
    convert = [
        "convert",
        "ycbv",
        str(lay.data),
        "--out",
        str(bags),
        "--keyframes",
        str(lay.keyframes),
        "--posecnn",
        str(lay.posecnn),
        "--objects",
        str(lay.models),
        "--no-progress",
    ]
    # with --missing-init error, the missed object stops the conversion, naming the frame and the result file
    assert main(convert + ["--missing-init", "error"]) == 1
    err = capsys.readouterr().err
    assert "0049/000001" in err and "000002.mat has no pose for objects" in err and "--missing-init keep" in err
    # by default it stays in its frame as clutter
    assert main(convert + ["--min-score", str(MIN_SCORE)]) == 0
    assert "4 frames in 2 bag(s)" in capsys.readouterr().out
    manifest = json.loads((bags / "manifest.json").read_text())
    assert sum(e["objects_without_init"] for e in manifest["scenes"].values()) == lay.without_init == 2
    assert 1e-7 < manifest["rotation_deviation"] <= 2e-6 and manifest["rotation_tolerance"] == 1e-3
    names = {b.stem: json.loads(read_metadata(b)["spore.bag"][0]["frame_names"]) for b in sorted(bags.glob("*.mcap"))}
    assert names == {"0048": ["0048/000001", "0048/000002"], "0049": ["0049/000001", "0049/000002"]}  # key frames

    out = tmp_path / "out" / "0049_refined.mcap"
    assert (
        main(["replay", str(bags / "0049.mcap"), "--out", str(out), "--backend", "icp", "--objects", str(lay.models)])
        == 0
    )
    refined = [m.msg for m in iter_messages(out, ["/refined_poses"])]
    assert [len(m.poses) for m in refined] == [len(lay.kept[k][0]) for k in ("0049/000001", "0049/000002")]

    assert (
        main(
            [
                "eval",
                str(bags),
                "--backend",
                "init",
                "--objects",
                str(lay.models),
                "--overlays",
                "0",
                "--out",
                str(tmp_path / "eval"),
            ]
        )
        == 0
    )
    rep = json.loads((tmp_path / "eval" / "eval.json").read_text())
    init = rep["methods"]["init"]
    from spore_core.objects import model_io

    direct = direct_init_auc(lay, model_io.load_registry(lay.models))
    assert rep["frames"] == 4 and init["objects_with_gt"] == sum(len(ids) for ids, _, _ in lay.kept.values())
    assert rep["objects_without_init"] == lay.without_init  # the missed objects: clutter, not scored
    for k in ("add_auc", "ad_auc", "adi_auc"):
        assert init[k] == pytest.approx(direct[k], abs=1e-4), k  # bags hold the projected poses: 1e-6 apart
    print(
        f"init AUC direct {direct['add_auc']:.4f} / {direct['ad_auc']:.4f} / {direct['adi_auc']:.4f}, via eval "
        f"{init['add_auc']:.4f} / {init['ad_auc']:.4f} / {init['adi_auc']:.4f} (ADD / AD / ADI), largest difference "
        f"{max(abs(init[k] - direct[k]) for k in ('add_auc', 'ad_auc', 'adi_auc')):.2g}"
    )
