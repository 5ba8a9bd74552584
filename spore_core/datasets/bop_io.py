"""Scenes and results in the BOP format (https://github.com/thodan/bop_toolkit/blob/master/docs/bop_datasets_format.md).

A scene folder holds:
- ``scene_camera.json``: per image id ``cam_K`` (9 values, row-major) and ``depth_scale`` (depth PNG value x
  depth_scale = millimetres); for generated scenes also ``cam_R_w2c`` / ``cam_t_w2c`` (world -> camera, mm) and,
  our addition, ``plane_cam_mm`` (the table plane ``[nx, ny, nz, d]`` in the camera frame, d in mm).
- ``scene_gt.json``: per image a list of ``{"obj_id", "cam_R_m2c" (9, row-major), "cam_t_m2c" (3, mm)}``.
- ``scene_gt_info.json``: per image and instance ``visib_fract`` and ``px_count_visib``.
- ``depth/{im_id:06d}.png``: uint16 depth, value x depth_scale = mm (0 = missing).
- ``mask_visib/{im_id:06d}_{inst:06d}.png``: uint8 visible mask of each instance (255 inside), in scene_gt order.
- ``labels/{im_id:06d}.png`` (our addition, absent from BOP datasets): uint16 label image (pixel = object id,
  0 = background) as seen by the refiner, i.e. with segmentation errors; without it, readers merge the
  ground-truth ``mask_visib`` masks.

A frame holds each object id at most once (ids are label values), so instances are sorted by ``obj_id`` and a
repeated id is an error. Results CSV (BOP challenge): ``scene_id,im_id,obj_id,score,R,t,time`` with R 9
space-separated values row-major, t 3 values in mm, time in seconds per image (-1 if unknown); real ones print
R with 6 to 9 decimals, hold several instances of an object (low-score false positives) and miss objects.
Every rotation read (``cam_R_m2c``, ``cam_R_w2c``, the CSV's R) is projected onto SO(3) at reading
(:mod:`spore_core.datasets.pose_files`).
"""

from __future__ import annotations

import csv
import json
import os
import re
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import cv2
import numpy as np

from spore_core.bounded_io import pinhole_from_file, read_json, read_png, scale_from_file
from spore_core.datasets.pose_files import Estimates, pose_from_file, results_csv_rows, warn_rejected
from spore_core.frame import Frame
from spore_core.text import short_repr


class BopFormatError(ValueError):
    """A BOP file is missing or malformed."""


def encode_depth(depth: np.ndarray, depth_scale: float) -> np.ndarray:
    """(H, W) metres -> (H, W) uint16 PNG values (value x depth_scale = mm); raises if out of range."""
    if depth_scale <= 0:
        raise ValueError(f"depth_scale must be > 0, got {depth_scale}")
    d = np.nan_to_num(np.asarray(depth, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    v = np.round(d * 1000.0 / depth_scale)
    if v.min(initial=0) < 0 or v.max(initial=0) > 65535:
        raise ValueError(f"depth up to {d.max():.3f} m does not fit uint16 at depth_scale {depth_scale} mm")
    return v.astype(np.uint16)


def decode_depth(png: np.ndarray, depth_scale: float) -> np.ndarray:
    """(H, W) uint16 PNG values -> (H, W) float32 metres."""
    return (np.asarray(png, dtype=np.float64) * (depth_scale / 1000.0)).astype(np.float32)


def quantize_depth(depth: np.ndarray, depth_scale: float = 0.1) -> np.ndarray:
    """What ``depth`` (metres) reads back as after a BOP write at ``depth_scale``: (H, W) float32."""
    return decode_depth(encode_depth(depth, depth_scale), depth_scale)


def _pose_entry(T: np.ndarray, obj_id: int) -> dict:
    return {
        "cam_R_m2c": [float(x) for x in T[:3, :3].reshape(-1)],
        "cam_t_m2c": [float(x) * 1000.0 for x in T[:3, 3]],
        "obj_id": int(obj_id),
    }


def _pose_from(R: Sequence[float], t_mm: Sequence[float], where: str) -> tuple[np.ndarray, float]:
    """(4, 4) pose in metres (rotation projected onto SO(3)) and its rotation deviation; ``where`` names it."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t_mm, dtype=np.float64)
    if R.size != 9 or t.size != 3:
        raise BopFormatError(f"{where}: R needs 9 and t 3 values, got {R.size} and {t.size}")
    return pose_from_file(R.reshape(3, 3), t / 1000.0, where, BopFormatError)


def _write_png(path: Path, img: np.ndarray) -> None:
    if not cv2.imwrite(str(path), img):
        raise OSError(f"could not write {path}")


def write_bop_scene(scene_dir: str | os.PathLike, frames: Sequence[Frame], depth_scale: float = 0.1) -> None:
    """Write frames as images 0..N-1 of one BOP scene folder (created if needed; files overwritten).

    Ground-truth poses and masks are written when the frames have ``gt_poses``; ``mask_visib`` comes from
    ``meta["labels_gt"]`` when present (generated frames), else from ``labels``.
    """
    scene_dir = Path(scene_dir)
    for sub in ("depth", "mask_visib", "labels"):
        (scene_dir / sub).mkdir(parents=True, exist_ok=True)
    cams, gts, infos = {}, {}, {}
    for im_id, f in enumerate(frames):
        ids = np.asarray(f.object_ids)
        if len(np.unique(ids)) != len(ids):
            raise ValueError(f"frame {im_id}: object ids must be distinct, got {ids.tolist()}")
        cam = {"cam_K": [float(x) for x in np.asarray(f.K).reshape(-1)], "depth_scale": float(depth_scale)}
        if "T_cam_world" in f.meta:
            Tcw = np.asarray(f.meta["T_cam_world"], dtype=np.float64)
            cam["cam_R_w2c"] = [float(x) for x in Tcw[:3, :3].reshape(-1)]
            cam["cam_t_w2c"] = [float(x) * 1000.0 for x in Tcw[:3, 3]]
        if "plane_cam" in f.meta:
            p = np.asarray(f.meta["plane_cam"], dtype=np.float64)
            cam["plane_cam_mm"] = [float(p[0]), float(p[1]), float(p[2]), float(p[3]) * 1000.0]
        cams[str(im_id)] = cam
        _write_png(scene_dir / "depth" / f"{im_id:06d}.png", encode_depth(f.depth, depth_scale))
        _write_png(scene_dir / "labels" / f"{im_id:06d}.png", np.asarray(f.labels).astype(np.uint16))
        if f.gt_poses is not None:
            gts[str(im_id)] = [_pose_entry(T, i) for T, i in zip(f.gt_poses, ids)]
            vis_labels = np.asarray(f.meta.get("labels_gt", f.labels))
            info = []
            for inst, obj_id in enumerate(ids):
                mask = vis_labels == obj_id
                _write_png(scene_dir / "mask_visib" / f"{im_id:06d}_{inst:06d}.png", mask.astype(np.uint8) * 255)
                vf = float(f.visib_fract[inst]) if f.visib_fract is not None else -1.0
                info.append({"visib_fract": vf, "px_count_visib": int(mask.sum())})
            infos[str(im_id)] = info
    (scene_dir / "scene_camera.json").write_text(json.dumps(cams, indent=1))
    if gts:
        (scene_dir / "scene_gt.json").write_text(json.dumps(gts, indent=1))
        (scene_dir / "scene_gt_info.json").write_text(json.dumps(infos, indent=1))


#: image ids as BOP spells them: JSON keys of digits
_IMAGE_ID = re.compile(r"0|[1-9][0-9]{0,8}")


def _load_json(path: Path, entry: type) -> dict[str, Any]:
    """A BOP per-image JSON file: an object from image ids to entries of type ``entry`` (dict or list)."""
    doc = read_json(path, BopFormatError)
    if not isinstance(doc, dict):
        raise BopFormatError(f"{path}: expected a JSON object keyed by image id, got a {type(doc).__name__}")
    for key, value in doc.items():
        if not _IMAGE_ID.fullmatch(key):
            raise BopFormatError(f"{path}: image id {short_repr(key)} is not a non-negative integer in canonical form")
        if not isinstance(value, entry):
            kind = "object" if entry is dict else "list"
            raise BopFormatError(f"{path} image {key}: expected a JSON {kind}, got a {type(value).__name__}")
    return doc


def _gt_pose(gt_path: Path, im_id: int, inst: int, entry: dict) -> tuple[np.ndarray, float]:
    where = f"{gt_path} image {im_id} instance {inst} (object {entry.get('obj_id')})"
    try:
        return _pose_from(entry["cam_R_m2c"], entry["cam_t_m2c"], where)
    except (KeyError, TypeError, ValueError) as err:
        if isinstance(err, BopFormatError):
            raise
        raise BopFormatError(f"{where}: needs cam_R_m2c (9 values) and cam_t_m2c (3 values)") from err


class _SceneFiles(NamedTuple):
    """The JSON files of a scene folder, read and checked: ``gts`` / ``infos`` None when the file is absent."""

    scene_dir: Path
    cams: dict[str, Any]
    gts: dict[str, Any] | None
    infos: dict[str, Any] | None

    @property
    def cam_path(self) -> Path:
        return self.scene_dir / "scene_camera.json"

    @property
    def gt_path(self) -> Path:
        return self.scene_dir / "scene_gt.json"

    @property
    def info_path(self) -> Path:
        return self.scene_dir / "scene_gt_info.json"


def _scene_files(scene_dir: Path) -> _SceneFiles:
    files = _SceneFiles(scene_dir, {}, None, None)
    gts = _load_json(files.gt_path, list) if files.gt_path.exists() else None
    infos = _load_json(files.info_path, list) if gts is not None and files.info_path.exists() else None
    return files._replace(cams=_load_json(files.cam_path, dict), gts=gts, infos=infos)


def _instances(files: _SceneFiles, im_key: str) -> tuple[list[dict], np.ndarray, list[dict] | None]:
    """(scene_gt entries, their object ids, scene_gt_info entries or None) of one image, checked against each other."""
    if files.gts is None:
        return [], np.zeros(0, np.int64), None
    if im_key not in files.gts:
        raise BopFormatError(f"{files.gt_path} has no image {im_key} (scene_camera.json lists it)")
    insts = files.gts[im_key]
    ids = []
    for inst, e in enumerate(insts):
        obj_id = e.get("obj_id") if isinstance(e, dict) else None
        if isinstance(obj_id, bool) or not isinstance(obj_id, int) or obj_id < 1:
            raise BopFormatError(f"{files.gt_path} image {im_key} instance {inst}: needs a positive integer obj_id")
        ids.append(obj_id)
    info = None
    if files.infos is not None:
        info = files.infos.get(im_key)
        if info is None or len(info) != len(insts):
            n = "no entry" if info is None else f"{len(info)} entries"
            raise BopFormatError(f"{files.info_path} image {im_key}: {n}, scene_gt.json has {len(insts)} instances")
    return insts, np.array(ids, np.int64), info


def _visib(files: _SceneFiles, im_key: str, info: list | None, order: np.ndarray) -> np.ndarray | None:
    if not info:
        return None
    try:
        return np.array([float(info[i]["visib_fract"]) for i in order])
    except (KeyError, TypeError, ValueError) as err:
        raise BopFormatError(f"{files.info_path} image {im_key}: every instance needs a number visib_fract") from err


def _image_png(files: _SceneFiles, sub: str, name: str, what: str, shape: tuple | None) -> np.ndarray | None:
    """One PNG of the scene (None if absent, except depth); its size must be ``shape`` when given."""
    path = files.scene_dir / sub / name
    img = read_png(path, what, BopFormatError, missing_ok=shape is not None)
    if img is not None and shape is not None and img.shape != shape:
        raise BopFormatError(f"{path}: size {img.shape} differs from the depth image's {shape}")
    return img


def _camera(files: _SceneFiles, im_id: int) -> tuple[np.ndarray, float, dict]:
    """K, depth_scale and the extra entries (T_cam_world, plane_cam, their rotation deviation) of one image."""
    cam, where = files.cams[str(im_id)], f"{files.cam_path} image {im_id}"
    if "cam_K" not in cam:
        raise BopFormatError(f"{where}: bad camera entry (no cam_K)")
    K = pinhole_from_file(cam["cam_K"], f"{where}: cam_K", BopFormatError)
    depth_scale = scale_from_file(cam.get("depth_scale", 1.0), f"{where}: depth_scale", BopFormatError)
    extra: dict[str, Any] = {"rotation_deviation": 0.0}
    if "cam_R_w2c" in cam and "cam_t_w2c" in cam:
        try:
            extra["T_cam_world"], extra["rotation_deviation"] = _pose_from(
                cam["cam_R_w2c"], cam["cam_t_w2c"], f"{where} camera"
            )
        except (TypeError, ValueError) as err:
            if isinstance(err, BopFormatError):
                raise
            raise BopFormatError(f"{where} camera: cam_R_w2c needs 9 and cam_t_w2c 3 numbers") from err
    if "plane_cam_mm" in cam:
        try:
            p = np.asarray(cam["plane_cam_mm"], dtype=np.float64).reshape(4)
        except (TypeError, ValueError):
            p = np.full(4, np.nan)
        if not np.all(np.isfinite(p)):
            raise BopFormatError(f"{where}: plane_cam_mm needs 4 finite numbers")
        extra["plane_cam"] = np.array([p[0], p[1], p[2], p[3] / 1000.0])
    return K, depth_scale, extra


def _read_image(
    files: _SceneFiles, im_id: int, scene_id: int, init_results: dict[tuple[int, int], Estimates] | None
) -> Frame:
    im_key = str(im_id)
    K, depth_scale, extra = _camera(files, im_id)
    png = _image_png(files, "depth", f"{im_id:06d}.png", "depth", None)
    depth = decode_depth(png, depth_scale)
    insts, obj_ids, info = _instances(files, im_key)
    if len(np.unique(obj_ids)) != len(obj_ids):
        raise BopFormatError(
            f"{files.scene_dir} image {im_id}: repeated object ids {obj_ids.tolist()} (a Frame holds each object once)"
        )
    order = np.argsort(obj_ids, kind="stable")
    read = [_gt_pose(files.gt_path, im_id, i, insts[i]) for i in order]
    gt = np.stack([T for T, _ in read]) if read else np.zeros((0, 4, 4))
    deviation = max([d for _, d in read] + [extra.pop("rotation_deviation")])
    labels_gt = None
    if len(insts):
        labels_gt = np.zeros(depth.shape, np.int32)
        for inst in range(len(insts)):
            m = _image_png(files, "mask_visib", f"{im_id:06d}_{inst:06d}.png", "mask", depth.shape)
            if m is not None:
                labels_gt[m > 0] = obj_ids[inst]
    lab_png = _image_png(files, "labels", f"{im_id:06d}.png", "label", depth.shape)
    if lab_png is not None:
        labels = lab_png.astype(np.int32)
    elif labels_gt is not None:
        labels = labels_gt.copy()
    else:
        labels = np.zeros(depth.shape, np.int32)
    meta: dict = {"scene_id": scene_id, "im_id": im_id}
    if labels_gt is not None:
        meta["labels_gt"] = labels_gt
    meta.update(extra)
    meta["rotation_deviation"] = deviation
    ids_sorted = obj_ids[order]
    if init_results is not None:
        est = init_results[(scene_id, im_id)].poses if (scene_id, im_id) in init_results else {}
        missing = [int(i) for i in ids_sorted if int(i) not in est]
        if missing:
            raise BopFormatError(f"scene {scene_id} image {im_id}: no initial pose for objects {missing}")
        init = np.stack([est[int(i)] for i in ids_sorted]) if len(ids_sorted) else np.zeros((0, 4, 4))
        meta["init_source"] = "results csv"
    else:
        init = gt.copy()
        meta["init_source"] = "ground truth (no results given)"
    return Frame(
        depth=depth,
        K=K,
        labels=labels,
        object_ids=ids_sorted,
        init_poses=init,
        gt_poses=gt if files.gts is not None else None,
        visib_fract=_visib(files, im_key, info, order),
        meta=meta,
    )


def read_bop_scene(
    scene_dir: str | os.PathLike,
    init_results: dict[tuple[int, int], Estimates] | None = None,
    im_ids: Iterable[int] | None = None,
) -> list[Frame]:
    """Read every image of a BOP scene folder (or those in ``im_ids``) into :class:`Frame` objects (ordered by
    image id).

    Args:
        scene_dir: the scene folder (its name, if numeric, is the scene id).
        init_results: optional ``read_bop_results_csv`` output; the frames' ``init_poses`` come from it (a
            missing object raises). Without it, ``init_poses`` is a copy of the ground truth and
            ``meta["init_source"]`` says so.
        im_ids: only these image ids (an id the scene lacks raises), so that long scenes can be read in parts.
    Returns:
        frames with ``meta`` keys "scene_id", "im_id", "rotation_deviation" (largest of the image's rotations),
        "labels_gt" (merged mask_visib, when present) and, when written by :func:`write_bop_scene` from
        generated frames, "T_cam_world" and "plane_cam".
    Raises:
        BopFormatError: naming the file (and image): a missing or malformed file, scene_gt.json without an
        image of scene_camera.json, scene_gt_info.json not matching scene_gt.json, an image over the size limit
        of :func:`spore_core.bounded_io.read_png`.
    """
    scene_dir = Path(scene_dir)
    files = _scene_files(scene_dir)
    scene_id = int(scene_dir.name) if scene_dir.name.isdigit() else -1
    keys = sorted(int(k) for k in files.cams)
    if im_ids is not None:
        wanted = sorted({int(i) for i in im_ids})
        missing = [i for i in wanted if str(i) not in files.cams]
        if missing:
            raise BopFormatError(f"{files.cam_path} has no image ids {missing}")
        keys = wanted
    return [_read_image(files, im_id, scene_id, init_results) for im_id in keys]


def _num(x: float, decimals: int | None) -> str:
    return repr(x) if decimals is None else f"{x:.{int(decimals)}f}"


def write_bop_results_csv(
    path: str | os.PathLike,
    frames_and_poses: Iterable[tuple],
    scene_id: int,
    method_time: float | Sequence[float] = -1.0,
    append: bool = False,
    decimals: int | None = None,
) -> int:
    """Write pose estimates in the BOP challenge CSV format.

    Args:
        path: output file.
        frames_and_poses: items ``(frame, poses)`` (the image id is ``frame.meta["im_id"]`` or the item's
            index; object ids from ``frame.object_ids``) or ``(im_id, object_ids (M,), poses (M, 4, 4))``,
            optionally followed by ``scores (M,)`` (default 1.0).
        scene_id: BOP scene id of every row.
        method_time: seconds per image (one value for all, or one per item); -1 = unknown.
        append: add rows to an existing file (the header is written only to a new or empty file).
        decimals: print R and t (mm) with this many decimals, as real method outputs do (R then is orthonormal
            only to about 10**-decimals); None: exactly (``repr``).
    Returns:
        number of rows written.
    """
    path = Path(path)
    new = not (append and path.exists() and path.stat().st_size > 0)
    rows = 0
    with open(path, "w" if not append else "a", newline="") as fh:
        w = csv.writer(fh)
        if new:
            w.writerow(["scene_id", "im_id", "obj_id", "score", "R", "t", "time"])
        for k, item in enumerate(frames_and_poses):
            if isinstance(item[0], Frame):
                f, poses = item[0], item[1]
                im_id, ids, scores = int(f.meta.get("im_id", k)), f.object_ids, (item[2] if len(item) > 2 else None)
            else:
                im_id, ids, poses = int(item[0]), item[1], item[2]
                scores = item[3] if len(item) > 3 else None
            poses = np.asarray(poses, dtype=np.float64)
            ids = np.asarray(ids)
            if poses.shape != (len(ids), 4, 4):
                raise ValueError(f"item {k}: poses must be (M={len(ids)}, 4, 4), got {poses.shape}")
            t_img = method_time[k] if isinstance(method_time, Sequence) else method_time
            for j, (obj_id, T) in enumerate(zip(ids, poses)):
                score = 1.0 if scores is None else float(scores[j])
                R = " ".join(_num(float(x), decimals) for x in T[:3, :3].reshape(-1))
                t = " ".join(_num(float(x) * 1000.0, decimals) for x in T[:3, 3])
                w.writerow([int(scene_id), im_id, int(obj_id), repr(score), R, t, repr(float(t_img))])
                rows += 1
    return rows


def read_bop_results_csv(path: str | os.PathLike, min_score: float | None = None) -> dict[tuple[int, int], Estimates]:
    """Read a BOP results CSV -> {(scene_id, im_id): the image's estimates (obj_id -> (4, 4) pose in metres)}.

    Per object and image the highest-scoring row at or above ``min_score`` is kept (see
    :class:`~spore_core.datasets.pose_files.Estimates`); every R is projected onto SO(3). A row with a non-finite
    score or pose, an R that is no rotation or a translation beyond ``MAX_TRANSLATION_M`` is dropped, counted in
    its image's ``rejected`` and warned about once per file; a malformed row, an overlong line or file raise
    (:func:`~spore_core.datasets.pose_files.results_csv_rows`), naming the line.
    """
    out: dict[tuple[int, int], Estimates] = {}
    rejected, first = 0, ""
    for line, row in results_csv_rows(path, ("scene_id", "im_id", "obj_id", "score", "R", "t"), BopFormatError):
        try:
            key = (int(row["scene_id"]), int(row["im_id"]))
            obj_id = int(row["obj_id"])
            score = float(row["score"])
            R = np.array([float(x) for x in row["R"].split()])
            t = np.array([float(x) for x in row["t"].split()])
        except (AttributeError, TypeError, ValueError) as err:
            raise BopFormatError(f"{path}:{line}: malformed row") from err
        where = f"{path}:{line}: scene {key[0]} image {key[1]} object {obj_id}"
        if R.size != 9 or t.size != 3:
            raise BopFormatError(f"{where}: R needs 9 and t 3 values, got {R.size} and {t.size}")
        est = out.setdefault(key, Estimates(source=str(path), min_score=min_score))
        problem = est.offer_read(obj_id, score, R.reshape(3, 3), t / 1000.0, where)
        if problem is not None:
            rejected, first = rejected + 1, first or problem
    warn_rejected(str(path), rejected, first)
    return out
