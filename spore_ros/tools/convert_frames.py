"""The frame preparation shared by every dataset conversion (:mod:`spore_ros.tools.convert`): a frame loaded, its
intrinsics checked as the node checks them (:func:`check_intrinsics`), its object ids checked against the registry
and the label image, objects without a label pixel dropped, its initial
poses set and its stamp taken from its place in the scene (:func:`prepare_frame`); the depth encoding that keeps
the dataset's depth exact (:func:`choose_depth_encoding`), and the read-back check of a written bag
(:func:`verify_bag`).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from msg_bridge.camera_info import CameraInfoError, validate_intrinsics
from spore_core.frame import (
    CLUTTER_LABEL_BASE,
    CLUTTER_LABEL_MAX,
    Frame,
    clutter_labels,
    is_clutter,
    label_ids,
)
from spore_ros.tools.convert_report import ConvertError, SceneReport

#: first stamp of converted bags (2023-11-14T22:13:20Z, as generated bags) and the frame period (10 Hz)
BASE_STAMP_NS = 1_700_000_000 * 1_000_000_000
FRAME_PERIOD_NS = 100_000_000
#: largest |pose difference| tolerated by the read-back check (quaternion round trip, float64)
POSE_ATOL = 1e-9

#: reads one frame when called (frames are loaded one at a time, so that a long scene never sits in memory whole)
FrameLoader = Callable[[], Frame]
#: ``init_for(frame, scene, index)`` (:func:`spore_ros.tools.convert_init.init_function`): sets the frame's initial
#: poses; returns (rotation deviation of the estimates, objects without an estimate)
InitFunction = Callable[[Frame, str, int], tuple[float, int]]


def _keep_objects(frame: Frame, keep: np.ndarray) -> int:
    """Keep the objects where ``keep`` (M,) is True (in place); returns how many were dropped."""
    if keep.all():
        return 0
    frame.object_ids = frame.object_ids[keep]
    frame.init_poses = frame.init_poses[keep]
    frame.gt_poses = None if frame.gt_poses is None else frame.gt_poses[keep]
    frame.visib_fract = None if frame.visib_fract is None else frame.visib_fract[keep]
    return int((~keep).sum())


def _keep_visible(frame: Frame) -> int:
    """Drop objects without a label pixel (in place); returns how many were dropped."""
    present = set(label_ids(frame.labels).tolist())
    return _keep_objects(frame, np.array([int(o) in present for o in frame.object_ids], dtype=bool))


def drop_objects(frame: Frame, ids: Sequence[int], as_clutter: bool) -> int:
    """Drop objects ``ids`` from the frame (in place), their label pixels made clutter (``as_clutter``) or
    background; returns the count."""
    if as_clutter:
        frame.labels = clutter_labels(frame.labels, ids)
    else:
        gone = np.isin(frame.labels, np.asarray(ids, dtype=np.int64))
        frame.labels = np.where(gone, 0, frame.labels).astype(np.asarray(frame.labels).dtype)
    return _keep_objects(frame, ~np.isin(frame.object_ids, np.asarray(ids, dtype=np.int64)))


def check_intrinsics(frame: Frame, where: str) -> None:
    """The frame's K checked as the node checks camera_info (:func:`msg_bridge.camera_info.validate_intrinsics`,
    for an image of the depth's size): a K the node would reject ``bad_intrinsics`` stops the frame here."""
    try:
        validate_intrinsics(frame.K, np.shape(frame.depth)[:2])
    except CameraInfoError as err:
        raise ConvertError(f"{where}: {err.code}: {err}") from err


def _check_ids(frame: Frame, known: Mapping[int, Any] | None, where: str) -> None:
    if is_clutter(frame.labels).any():
        raise ConvertError(
            f"{where}: label image holds values in [{CLUTTER_LABEL_BASE}, {CLUTTER_LABEL_MAX}], "
            "reserved for clutter (objects without an initial pose)"
        )
    posed = {int(i) for i in frame.object_ids}
    in_labels = set(label_ids(frame.labels).tolist())
    if known is not None:
        unknown = sorted(i for i in posed | in_labels if i not in known)
        if unknown:
            raise ConvertError(f"{where}: unknown object ids {unknown} (known: {sorted(int(k) for k in known)})")
    unposed = sorted(in_labels - posed)
    if unposed:  # the bag takes its object list from the mask: these would have no pose at all
        raise ConvertError(f"{where}: label image holds object ids {unposed} that have no ground-truth pose")


def choose_depth_encoding(frames: Iterable[Frame]) -> str:
    """ "16UC1" when every depth value is a whole number of millimetres (float32-exact), else "32FC1"."""
    for f in frames:
        d = np.asarray(f.depth, dtype=np.float32)
        mm = np.rint(d.astype(np.float64) * 1000.0)
        if mm.max(initial=0) > 65535 or not np.array_equal((mm / 1000.0).astype(np.float32), d):
            return "32FC1"
    return "16UC1"


def _pose_mismatch(a: np.ndarray | None, b: np.ndarray | None, ids: np.ndarray, what: str) -> str | None:
    """None when the (M, 4, 4) poses agree to POSE_ATOL, else which object differs and by how much."""
    if a is None or b is None:
        return None if a is None and b is None else f"{what}: {'absent' if b is None else 'present'} in the bag"
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.shape != b.shape:
        return f"{what}: shape {a.shape} -> {b.shape}"
    if not len(a):
        return None
    diff = np.abs(a - b).max(axis=(1, 2))
    k = int(np.argmax(diff))
    return None if diff[k] <= POSE_ATOL else f"{what} of object {int(ids[k])}: off by {diff[k]:.3g} > {POSE_ATOL:g}"


def verify_bag(path: Path, frames: Sequence[Frame]) -> None:
    """Read ``path`` back and compare with ``frames`` (ids, labels, depth and K exactly; poses to POSE_ATOL).

    The frames hold the poses as read, i.e. projected onto SO(3), so the quaternions of the bag reproduce them.
    """
    from spore_ros.tools.bag_io import bag_frame_to_frame, read_frames

    back = [bag_frame_to_frame(bf) for bf in read_frames(path)]
    if len(back) != len(frames):
        raise ConvertError(f"{path}: read back {len(back)} frames, wrote {len(frames)}")
    for i, (a, b) in enumerate(zip(frames, back)):
        what = None
        if not np.array_equal(a.object_ids, b.object_ids):
            what = f"object ids {a.object_ids.tolist()} -> {b.object_ids.tolist()}"
        elif not np.array_equal(np.asarray(a.labels), b.labels):
            what = "labels"
        elif not np.array_equal(np.asarray(a.depth, dtype=np.float32), b.depth):
            what = "depth"
        elif not np.array_equal(np.asarray(a.K, dtype=np.float64), b.K):
            what = "intrinsics"
        else:
            what = _pose_mismatch(a.init_poses, b.init_poses, a.object_ids, "initial poses") or _pose_mismatch(
                a.gt_poses, b.gt_poses, a.object_ids, "ground-truth poses"
            )
        if what:
            name = a.meta.get("frame_name", "")
            raise ConvertError(
                f"{path}: frame {i}{f' ({name})' if name else ''} does not read back as written ({what})"
            )


def prepare_frame(
    load: FrameLoader,
    where: str,
    known: Mapping[int, Any] | None,
    init_for: InitFunction,
    scene: str,
    index: int,
    rep: SceneReport,
) -> Frame:
    """Load one frame, check its intrinsics and ids, drop unseen objects, set its initial poses; counted in ``rep``
    once the frame is good (a bad one raises and leaves ``rep`` as it was)."""
    f = load()
    check_intrinsics(f, where)
    _check_ids(f, known, where)
    dropped = _keep_visible(f)
    deviation, without_init = init_for(f, scene, index)
    rep.dropped_objects += dropped
    rep.objects_without_init += without_init
    rep.rejected_estimates += int(f.meta.pop("rejected_estimates", 0))
    rep.rotation_deviation = max(rep.rotation_deviation, float(f.meta.get("rotation_deviation", 0.0)), deviation)
    # stamps from the frame's place in the scene: parts of a scene replay in order, and a skipped frame leaves
    # a gap instead of shifting the rest
    f.stamp_ns = BASE_STAMP_NS + index * FRAME_PERIOD_NS
    f.meta["scene_id"] = scene
    return f
