"""YCB-Video in its original layout: reader, and a writer for tests and tools.

Layout (as downloaded, https://rse-lab.cs.washington.edu/projects/posecnn/):
- ``data/<seq>/<frame>-depth.png``: uint16 depth, value / ``factor_depth`` = metres (10000 in YCB-Video, 0 =
  missing); frames may also sit flat in one folder (``data/<frame>-depth.png``).
- ``<frame>-label.png``: class id per pixel (0 = background), uint8 in YCB-Video (uint16 is accepted).
- ``<frame>-meta.mat``: ``cls_indexes`` (N, 1) class ids, ``poses`` (3, 4, N) camera-from-object in metres,
  ``intrinsic_matrix`` (3, 3), ``factor_depth`` (1, 1).
- ``keyframe.txt`` style lists: one ``<seq>/<frame>`` per line (the test key frames).
- PoseCNN results (``results_PoseCNN_RSS2018/``): one ``.mat`` per key frame with ``rois`` (N, >= 2; column 1
  the class id, column 6 the score when present) and ``poses`` (N, 7): quaternion w, x, y, z then translation
  in metres, camera from object. Several rois may name one class (low-score false positives): the
  highest-scoring one at or above ``min_score`` is kept (:class:`spore_core.datasets.pose_files.Estimates`).

Frames hold each class at most once (class ids are label values), so objects are sorted by id and a repeated
id is an error naming the file. Rotations are projected onto SO(3) at reading
(:mod:`spore_core.datasets.pose_files`): real ``meta.mat`` rotations are orthonormal to about 1e-6 only.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np
import scipy.io

from spore_core.bounded_io import pinhole_from_file, read_mat, read_png, scale_from_file
from spore_core.datasets.pose_files import Estimates, rotations_from_file, warn_rejected
from spore_core.frame import Frame
from spore_core.geometry import matrix_to_quaternion, quaternion_to_matrix

#: YCB-Video's depth PNG factor: value / 10000 = metres (0.1 mm steps)
YCBV_FACTOR_DEPTH = 10000.0
DEPTH_SUFFIX = "-depth.png"
LABEL_SUFFIX = "-label.png"
META_SUFFIX = "-meta.mat"
#: the variables of a ``-meta.mat`` read (real files hold more, e.g. a vertex map: never read)
META_VARIABLES = ("cls_indexes", "poses", "intrinsic_matrix", "factor_depth")


class YcbvFormatError(ValueError):
    """A YCB-Video file is missing or malformed; the message names the file."""


@dataclass(frozen=True)
class YcbvFrameRef:
    """Where one frame's files are: ``<folder>/<frame>-depth.png`` etc.

    Attributes:
        seq: sequence name ("0048"), "" for frames flat in one folder.
        frame: frame name ("000001").
        folder: the folder holding the files.
    """

    seq: str
    frame: str
    folder: Path

    def path(self, suffix: str) -> Path:
        """The file with ``suffix`` (e.g. :data:`DEPTH_SUFFIX`)."""
        return self.folder / f"{self.frame}{suffix}"

    @property
    def key(self) -> str:
        """``<seq>/<frame>`` (or ``<frame>`` when flat): the keyframe-list spelling."""
        return f"{self.seq}/{self.frame}" if self.seq else self.frame


def _frames_in(folder: Path, seq: str) -> list[YcbvFrameRef]:
    names = sorted(p.name[: -len(DEPTH_SUFFIX)] for p in folder.glob(f"*{DEPTH_SUFFIX}"))
    return [YcbvFrameRef(seq, n, folder) for n in names]


def list_ycbv_frames(data_dir: str | os.PathLike) -> list[YcbvFrameRef]:
    """Every frame with a depth PNG under ``data_dir``: flat files first, then ``<seq>/`` folders, sorted.

    Raises :class:`YcbvFormatError` when the folder is missing or holds no frame.
    """
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise YcbvFormatError(f"{data_dir}: no such folder (expected YCB-Video data/ with <seq>/<frame>-depth.png)")
    refs = _frames_in(data_dir, "")
    for sub in sorted(p for p in data_dir.iterdir() if p.is_dir()):
        refs.extend(_frames_in(sub, sub.name))
    if not refs:
        raise YcbvFormatError(f"{data_dir}: no *{DEPTH_SUFFIX} files in it or its sub-folders")
    return refs


def read_keyframes(path: str | os.PathLike, data_dir: str | os.PathLike) -> list[YcbvFrameRef]:
    """Frames listed in a keyframe file (``<seq>/<frame>`` per line, blank lines ignored), in file order."""
    path, data_dir = Path(path), Path(data_dir)
    try:
        lines = [ln.strip() for ln in path.read_text().splitlines()]
    except OSError as err:
        raise YcbvFormatError(f"cannot read keyframe list {path}: {err}") from err
    refs = []
    for n, ln in enumerate(lines, start=1):
        if not ln:
            continue
        seq, _, frame = ln.rpartition("/")
        if not frame:
            raise YcbvFormatError(f"{path}:{n}: expected <seq>/<frame>, got {ln!r}")
        refs.append(YcbvFrameRef(seq, frame, data_dir / seq if seq else data_dir))
    return refs


class YcbvMeta(NamedTuple):
    """A ``-meta.mat``: ids (N,) int64 ascending, poses (N, 4, 4) camera-from-object in metres (rotations
    projected onto SO(3)), K (3, 3), factor_depth, and the largest rotation deviation of the file."""

    ids: np.ndarray
    poses: np.ndarray
    K: np.ndarray
    factor_depth: float
    rotation_deviation: float


def read_ycbv_meta(path: str | os.PathLike) -> YcbvMeta:
    """Read a ``-meta.mat`` (see :class:`YcbvMeta`); a rotation further than
    :data:`~spore_core.datasets.pose_files.MAX_ROTATION_DEVIATION` from SO(3) raises, naming the object."""
    path = Path(path)
    m = read_mat(path, META_VARIABLES, YcbvFormatError)
    for key in META_VARIABLES:
        if key not in m:
            raise YcbvFormatError(f"{path}: no {key!r} entry (has {sorted(k for k in m if not k.startswith('__'))})")
    ids = np.asarray(m["cls_indexes"]).reshape(-1)
    if not np.all(np.isfinite(ids)) or np.any(ids != np.round(ids)) or np.any(ids < 1):
        raise YcbvFormatError(f"{path}: cls_indexes must be positive integers, got {ids.tolist()}")
    ids = ids.astype(np.int64)
    poses = np.asarray(m["poses"], dtype=np.float64)
    if poses.ndim == 2 and poses.shape == (3, 4):  # savemat / MATLAB drop a trailing singleton axis
        poses = poses[:, :, None]
    if poses.ndim != 3 or poses.shape[:2] != (3, 4) or poses.shape[2] != len(ids):
        raise YcbvFormatError(f"{path}: poses must be (3, 4, N={len(ids)}), got {poses.shape}")
    if not np.all(np.isfinite(poses)):
        raise YcbvFormatError(f"{path}: poses contain non-finite values")
    if len(np.unique(ids)) != len(ids):
        raise YcbvFormatError(f"{path}: repeated class ids {ids.tolist()} (a frame holds each class once)")
    K = np.asarray(m["intrinsic_matrix"], dtype=np.float64)
    if K.shape != (3, 3):
        raise YcbvFormatError(f"{path}: intrinsic_matrix must be a (3, 3) pinhole matrix, got shape {K.shape}")
    K = pinhole_from_file(K, f"{path}: intrinsic_matrix", YcbvFormatError)
    factor = scale_from_file(m["factor_depth"], f"{path}: factor_depth", YcbvFormatError)
    order = np.argsort(ids, kind="stable")
    T = np.tile(np.eye(4), (len(ids), 1, 1))
    T[:, :3, :4] = np.transpose(poses, (2, 0, 1))
    T[:, :3, :3], deviation = rotations_from_file(
        T[:, :3, :3], lambda k: f"{path}: pose of class {ids[k]} (poses[:, :, {k}])", YcbvFormatError
    )
    return YcbvMeta(ids[order], T[order], K, factor, deviation)


def read_ycbv_frame(ref: YcbvFrameRef) -> Frame:
    """Read one frame (depth, label, meta) into a :class:`Frame` whose ``init_poses`` are the ground truth.

    ``meta``: "scene_id" (the sequence), "image_id" (int frame number, else the name), "frame_name",
    "factor_depth", "init_source" ("ground truth"), "rotation_deviation" (of the meta file's rotations).
    """
    ids, gt, K, factor, deviation = read_ycbv_meta(ref.path(META_SUFFIX))
    png = read_png(ref.path(DEPTH_SUFFIX), "depth", YcbvFormatError)
    if png.dtype != np.uint16:
        raise YcbvFormatError(f"{ref.path(DEPTH_SUFFIX)}: depth PNG must be uint16, got {png.dtype}")
    labels = read_png(ref.path(LABEL_SUFFIX), "label", YcbvFormatError)
    if labels.shape != png.shape:
        raise YcbvFormatError(f"{ref.path(LABEL_SUFFIX)}: size {labels.shape} differs from the depth's {png.shape}")
    labels = labels.astype(np.int64)
    depth = (png.astype(np.float64) / factor).astype(np.float32)
    meta = {
        "scene_id": ref.seq,
        "image_id": int(ref.frame) if ref.frame.isdigit() else ref.frame,
        "frame_name": ref.key,
        "factor_depth": factor,
        "init_source": "ground truth",
        "rotation_deviation": deviation,
    }
    return Frame(depth=depth, K=K, labels=labels, object_ids=ids, init_poses=gt.copy(), gt_poses=gt, meta=meta)


def write_ycbv_frame(
    folder: str | os.PathLike, name: str, frame: Frame, factor_depth: float = YCBV_FACTOR_DEPTH
) -> YcbvFrameRef:
    """Write ``frame`` (ground truth required) as ``<folder>/<name>-{depth.png,label.png,meta.mat}``.

    Depth is rounded to steps of 1 / ``factor_depth`` m; labels are uint8 when ids fit, else uint16.
    Returns the frame's reference (its ``seq`` is the folder name).
    """
    if frame.gt_poses is None:
        raise ValueError("write_ycbv_frame needs frame.gt_poses (meta.mat holds the ground truth)")
    if not factor_depth > 0:
        raise ValueError(f"factor_depth must be > 0, got {factor_depth}")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    d = np.nan_to_num(np.asarray(frame.depth, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    v = np.round(np.clip(d, 0.0, None) * factor_depth)
    if v.max(initial=0) > 65535:
        raise ValueError(f"depth up to {d.max():.3f} m does not fit uint16 at factor_depth {factor_depth}")
    labels = np.asarray(frame.labels)
    if labels.min(initial=0) < 0 or labels.max(initial=0) > 65535:
        raise ValueError(f"label ids must be in [0, 65535], got [{labels.min()}, {labels.max()}]")
    lab = labels.astype(np.uint8 if labels.max(initial=0) < 256 else np.uint16)
    ref = YcbvFrameRef(folder.name, name, folder)
    for suffix, img in ((DEPTH_SUFFIX, v.astype(np.uint16)), (LABEL_SUFFIX, lab)):
        if not cv2.imwrite(str(ref.path(suffix)), img):
            raise OSError(f"could not write {ref.path(suffix)}")
    ids = np.asarray(frame.object_ids, dtype=np.float64).reshape(-1, 1)
    poses = np.transpose(np.asarray(frame.gt_poses, dtype=np.float64)[:, :3, :4], (1, 2, 0))
    scipy.io.savemat(
        str(ref.path(META_SUFFIX)),
        {
            "cls_indexes": ids,
            "poses": poses,
            "intrinsic_matrix": np.asarray(frame.K, dtype=np.float64),
            "factor_depth": np.array([[float(factor_depth)]]),
        },
    )
    return ref


def read_posecnn_result(path: str | os.PathLike, min_score: float | None = None) -> Estimates:
    """One PoseCNN results ``.mat`` -> the estimates of its frame (class id -> (4, 4) camera-from-object pose).

    A class detected several times keeps its highest-scoring roi (score = rois column 6; without that column
    every roi scores 0 and the first wins); rois scoring below ``min_score`` are ignored (which needs the score
    column). A quaternion's deviation is ``| |q| - 1 |`` (it is normalised, the rotation then projected).
    """
    path = Path(path)
    m = read_mat(path, ("rois", "poses"), YcbvFormatError)
    if "rois" not in m or "poses" not in m:
        raise YcbvFormatError(f"{path}: a PoseCNN result needs 'rois' and 'poses'")
    rois = np.asarray(m["rois"], dtype=np.float64)
    poses = np.asarray(m["poses"], dtype=np.float64)
    est = Estimates(source=str(path), min_score=min_score)
    if rois.size == 0:
        return est
    rois = rois.reshape(rois.shape[0], -1) if rois.ndim == 2 else rois.reshape(1, -1)
    poses = poses.reshape(-1, 7) if poses.size % 7 == 0 else poses
    if rois.shape[1] < 2 or poses.ndim != 2 or poses.shape != (len(rois), 7):
        raise YcbvFormatError(f"{path}: rois (N, >=2) and poses (N, 7) expected, got {rois.shape} and {poses.shape}")
    if min_score is not None and rois.shape[1] < 7:
        raise YcbvFormatError(f"{path}: rois {rois.shape} have no score column (6), so no minimum score applies")
    for k, (roi, p) in enumerate(zip(rois, poses)):
        if not np.isfinite(roi[1]):
            raise YcbvFormatError(f"{path}: roi {k}: class id {roi[1]} is not a number")
        cls = int(round(roi[1]))
        q, norm = np.asarray(p[:4]), float(np.linalg.norm(p[:4]))
        # PoseCNN stores w, x, y, z; spore_core.geometry (ROS order) takes x, y, z, w. A zero or non-finite
        # quaternion is no rotation: the row is dropped (Estimates.offer_read), as one too far from unit norm
        usable = np.isfinite(norm) and norm >= 1e-9
        R = quaternion_to_matrix(np.array([q[1], q[2], q[3], q[0]])) if usable else np.full((3, 3), np.nan)
        score = float(roi[6]) if rois.shape[1] > 6 else 0.0
        est.offer_read(cls, score, R, p[4:], f"{path}: roi {k} (class {cls})", abs(norm - 1.0) if usable else 0.0)
    warn_rejected(str(path), est.rejected, est.first_rejected)
    return est


def write_posecnn_result(
    path: str | os.PathLike, object_ids: Sequence[int], poses: np.ndarray, scores: Sequence[float] | None = None
) -> None:
    """Write PoseCNN-style ``rois`` (N, 7: batch, class, x1, y1, x2, y2, score; box left 0) and ``poses`` (N, 7)."""
    poses = np.asarray(poses, dtype=np.float64)
    ids = np.asarray(object_ids, dtype=np.float64).reshape(-1)
    if poses.shape != (len(ids), 4, 4):
        raise ValueError(f"poses must be (N={len(ids)}, 4, 4), got {poses.shape}")
    rois = np.zeros((len(ids), 7))
    rois[:, 1] = ids
    rois[:, 6] = 1.0 if scores is None else np.asarray(scores, dtype=np.float64)
    out = np.zeros((len(ids), 7))
    for i, T in enumerate(poses):
        x, y, z, w = matrix_to_quaternion(T[:3, :3])
        out[i] = [w, x, y, z, *T[:3, 3]]
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    scipy.io.savemat(str(path), {"rois": rois, "poses": out})
