"""BOP scenes (one scene folder, or a split folder holding them) to one bag per scene (:func:`convert_bop`), with
initial poses from a BOP results CSV or perturbed ground truth; bags, manifest and checks as in
:mod:`spore_ros.tools.convert`.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import asdict
from pathlib import Path

import numpy as np

from spore_core.bounded_io import read_json, read_png
from spore_core.datasets.bop_io import read_bop_scene
from spore_core.datasets.pose_files import Estimates
from spore_core.distributed import RayTarget
from spore_core.frame import Frame
from spore_core.objects.registry import ObjectModel
from spore_ros.tools.convert import MAX_FRAMES_PER_BAG, convert_scenes
from spore_ros.tools.convert_init import InitSource, csv_init, init_function, result_file_options
from spore_ros.tools.convert_report import ConvertError, ConvertReport


def _load_bop_frame(scene_dir: Path, im_id: int) -> Frame:
    """One image of a BOP scene (read alone, so that a long scene never sits in memory whole)."""
    (f,) = read_bop_scene(scene_dir, im_ids=[im_id])
    f.meta["image_id"] = im_id
    f.meta["frame_name"] = f"{scene_dir.name}/{im_id:06d}"
    if not (scene_dir / "labels").is_dir() and not (scene_dir / "mask_visib").is_dir():
        _merge_full_masks(scene_dir, f)
    f.meta.pop("labels_gt", None)
    return f


def _bop_scene_dirs(root: Path) -> list[Path]:
    if (root / "scene_camera.json").is_file():
        return [root]
    dirs = (
        sorted(p for p in root.iterdir() if p.is_dir() and (p / "scene_camera.json").is_file()) if root.is_dir() else []
    )
    if not dirs:
        raise ConvertError(f"{root}: neither a BOP scene folder nor a split folder of them (no scene_camera.json)")
    return dirs


def _merge_full_masks(scene_dir: Path, frame: Frame) -> None:
    """Labels from ``mask/`` (full, overlapping instance masks) when the scene has no visible masks: nearer
    objects (smaller z) painted last, so that they win where masks overlap, as they would in the image."""
    if frame.gt_poses is None or not (scene_dir / "mask").is_dir():
        return
    labels = np.zeros(frame.size, np.int64)
    gt = read_json(scene_dir / "scene_gt.json", ConvertError)[str(frame.meta["im_id"])]
    for inst in sorted(range(len(gt)), key=lambda k: -float(gt[k]["cam_t_m2c"][2])):
        path = scene_dir / "mask" / f"{frame.meta['im_id']:06d}_{inst:06d}.png"
        m = read_png(path, "mask", ConvertError)
        if m.shape != frame.size:
            raise ConvertError(
                f"{path}: mask of {m.shape[1]} x {m.shape[0]} pixels, the depth image's are "
                f"{frame.size[1]} x {frame.size[0]}"
            )
        labels[m > 0] = int(gt[inst]["obj_id"])
    frame.labels = labels


def convert_bop(
    bop_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    registry: Mapping[int, ObjectModel] | None = None,
    results_csv: str | os.PathLike | None = None,
    seed: int = 0,
    skip_bad: bool = False,
    progress: bool = True,
    dataset: str = "bop",
    max_frames_per_bag: int = MAX_FRAMES_PER_BAG,
    missing_init: str = "keep",
    min_score: float | None = None,
    ray: RayTarget | None = None,
) -> ConvertReport:
    """Convert BOP scenes (one scene folder, or a split folder holding them) into one bag per scene.

    Labels: ``labels/`` (spore's own addition), else the merged ``mask_visib/``, else ``mask/`` (nearest
    object wins). Inits from ``results_csv`` when given, else perturbed ground truth (``seed``);
    ``missing_init``, ``min_score`` and ``ray`` as in :func:`spore_ros.tools.ycbv_convert.convert_ycbv`.
    """
    bop_dir, out_dir = Path(bop_dir), Path(out_dir)
    result_options = result_file_options(missing_init, min_score)
    dirs = _bop_scene_dirs(bop_dir)
    if results_csv is not None:
        table, init = csv_init(results_csv, min_score)
    else:
        table, init = {}, InitSource("perturbed", seed=int(seed))

    def lookup(frame: Frame, scene: str, index: int) -> Estimates | None:
        return table.get((int(frame.meta["scene_id"]), int(frame.meta["im_id"])))

    scenes = []
    for d in dirs:
        try:
            cams = read_json(d / "scene_camera.json")
            im_ids = sorted(int(k) for k in cams)
        except (OSError, ValueError) as err:
            raise ConvertError(f"{d}/scene_camera.json: cannot read the image list ({err})") from err
        loaders = [(f"{d}/depth/{i:06d}.png", lambda d=d, i=i: _load_bop_frame(d, i)) for i in im_ids]
        scenes.append((d.name, loaders))
    options = {"dataset": dataset, "init": asdict(init), "skip_bad": skip_bad, **result_options}
    return convert_scenes(
        dataset,
        scenes,
        out_dir,
        init_function(init, registry, lookup, missing_init),
        registry,
        options,
        init,
        skip_bad,
        progress,
        max_frames_per_bag,
        ray,
    )
