"""One observed frame: the refiner's whole input, middleware-free."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

# YCB-Video camera (most sequences), from the dataset's meta files.
YCBV_K = np.array([[1066.778, 0.0, 312.9869], [0.0, 1067.487, 241.3109], [0.0, 0.0, 1.0]])
YCBV_SIZE = (480, 640)  # (height, width)

#: Label values from CLUTTER_LABEL_BASE to CLUTTER_LABEL_MAX (the upper half of a 16-bit mask) mark observed
#: *clutter*: pixels of an object that stands in the scene but has no initial pose (a missed detection, an object
#: outside the registry). ``CLUTTER_LABEL_BASE + k`` is the clutter of object id k, ``CLUTTER_LABEL_BASE`` alone
#: clutter of no known id. Clutter is not background (the table plane is fitted without it) and not an object
#: (nothing refines or reports it); its observed depth is an obstacle of the objects' plausibility
#: (:mod:`spore_core.scene.clutter`). Object ids are therefore below CLUTTER_LABEL_BASE (a registry holds no
#: other); 32-bit labels above CLUTTER_LABEL_MAX stay object ids, unknown to every registry.
CLUTTER_LABEL_BASE = 0x8000
CLUTTER_LABEL_MAX = 0xFFFF


@dataclass(frozen=True)
class PrefetchedNormals:
    """Observed normals of a frame started before its labels were final (a tracked frame's, while its masks are
    rendered): ``result()`` waits for the (H, W, 3) float32 image, computed inside ``window`` (v0, v1, u0, u1)
    only (zeros elsewhere)."""

    window: tuple[int, int, int, int]
    result: Callable[[], np.ndarray]


@dataclass
class Frame:
    """A depth frame with its instance labels and the poses of the objects in it.

    Attributes:
        depth: (H, W) float32 depth in metres; 0 means no measurement (NaN/inf are mapped to 0 by readers).
        K: (3, 3) float64 pinhole intrinsics of the depth camera, pixels (:func:`backproject_pixels`).
        labels: (H, W) integer label image, pixel value = object id, 0 = background, values in the clutter
            range (:data:`CLUTTER_LABEL_BASE`) = observed clutter (:attr:`clutter_ids`, :meth:`with_clutter`).
        object_ids: (M,) int64 ids of the objects, ascending (the order of every pose array); never clutter. With
            :attr:`class_ids` they are instance ids (two of one class have two), else each is its registry id.
        init_poses: (M, 4, 4) float64 initial poses ``T_cam_obj`` (camera from object, the optical frame
            ``frame_id``), translation in metres.
        gt_poses: (M, 4, 4) ground-truth ``T_cam_obj`` when known, else None.
        visib_fract: (M,) visible fraction per object when known (generated scenes), else None.
        stamp_ns: acquisition time in nanoseconds (ROS header stamp), 0 when unknown.
        frame_id: the optical frame of the depth camera.
        meta: free-form provenance (scene id, image id, init source...).
        normals: observed normals already started for this depth and K (:class:`PrefetchedNormals`), or None;
            a refiner uses them where their window holds its objects' pixels grown by its margin.
        class_ids: (M,) int64 registry id (class) of each object when the labels are instance ids (a detections
            input), -1 for a class the registry does not know; None: every object id is its own registry id
            (:attr:`model_ids`).
        init_alternatives: (M, J, 4, 4) further starting poses per object (a detector's other hypotheses), NaN
            rows where an object has fewer than J; None when there are none. Multi-hypothesis refinement starts
            from them first (:func:`spore_core.refine.hypotheses.hypotheses`).

    The labelled pixels of valid depth are found once per (depth, labels) pair (:meth:`pixels_by_id`) and shared
    by :meth:`subset`; those two arrays are made read-only then, so a change in place raises instead of leaving
    the pixels stale (assign new arrays instead).
    """

    depth: np.ndarray
    K: np.ndarray
    labels: np.ndarray
    object_ids: np.ndarray
    init_poses: np.ndarray
    gt_poses: np.ndarray | None = None
    visib_fract: np.ndarray | None = None
    stamp_ns: int = 0
    frame_id: str = "camera_depth_optical_frame"
    meta: dict = field(default_factory=dict)
    normals: PrefetchedNormals | None = field(default=None, repr=False, compare=False)
    class_ids: np.ndarray | None = None
    init_alternatives: np.ndarray | None = None
    #: (depth, labels, flat indices, their labels) of :meth:`_labelled_pixels`, for the arrays it was found on
    _pixels: tuple | None = field(default=None, init=False, repr=False, compare=False)
    #: key -> (depth, labels, K, value) of :meth:`memo` (None: nothing is kept), shared by :meth:`subset` and
    #: :meth:`with_poses` copies
    _memo: dict | None = field(default=None, init=False, repr=False, compare=False)

    @property
    def model_ids(self) -> np.ndarray:
        """(M,) int64 registry id of each object: :attr:`class_ids` when the objects are instances, else the object
        ids themselves."""
        return self.object_ids if self.class_ids is None else self.class_ids

    @property
    def size(self) -> tuple[int, int]:
        """(height, width) of the depth image, pixels."""
        return int(self.depth.shape[0]), int(self.depth.shape[1])

    def subset(self, keep: np.ndarray) -> Frame:
        """The same observation with only the objects ``keep`` ((M,) bool or indices) and their poses; depth,
        labels and K are shared, not copied."""
        pick = lambda a: None if a is None else a[keep]  # noqa: E731
        sub = Frame(
            depth=self.depth,
            K=self.K,
            labels=self.labels,
            object_ids=self.object_ids[keep],
            init_poses=self.init_poses[keep],
            gt_poses=pick(self.gt_poses),
            visib_fract=pick(self.visib_fract),
            stamp_ns=self.stamp_ns,
            frame_id=self.frame_id,
            meta=self.meta,
            normals=self.normals,
            class_ids=pick(self.class_ids),
            init_alternatives=pick(self.init_alternatives),
        )
        sub._pixels, sub._memo = self._pixels, self._memo
        return sub

    def with_poses(self, init_poses: np.ndarray) -> Frame:
        """The same observation with other (M, 4, 4) initial poses (e.g. one set of hypotheses): depth, labels, K
        and what :meth:`memo` keeps are shared."""
        out = replace(self, init_poses=np.asarray(init_poses, dtype=np.float64))
        out._pixels, out._memo = self._pixels, self._memo
        return out

    def remembering(self) -> Frame:
        """This frame with a :meth:`memo` of its own, for refining the same observation several times (the sets of
        hypotheses, through :meth:`with_poses`). A plain frame keeps nothing: a benchmark that times backends on
        the same frames must not see one backend's work in another's time."""
        out = self.with_poses(self.init_poses)
        out._memo = {}
        return out

    @property
    def remembers(self) -> bool:
        """Whether :meth:`memo` keeps what it makes (a :meth:`remembering` frame or a copy of one)."""
        return self._memo is not None

    def memo(self, key: Any, make: Callable[[], Any]) -> Any:
        """``make()``, made once per observation and ``key`` where this frame remembers (:meth:`remembering`), else
        every time: for what depends on the depth, K and labels only (e.g. the observed normals). ``key``
        (hashable) must name whatever else the value depends on (object ids, seeds). A value made for other depth,
        labels or K arrays (replaced since) is made again."""
        if self._memo is None:
            return make()
        entry = self._memo.get(key)
        if entry is None or entry[0] is not self.depth or entry[1] is not self.labels or entry[2] is not self.K:
            entry = self._memo[key] = (self.depth, self.labels, self.K, make())
        return entry[3]

    @property
    def clutter_ids(self) -> np.ndarray:
        """(C,) ascending object ids of the clutter the labels hold (:func:`clutter_ids`; 0 = of no known id)."""
        return clutter_ids(self.labels)

    def with_clutter(self, ids: Sequence[int]) -> Frame:
        """This observation with the objects ``ids`` turned into clutter: their pixels relabelled
        (:func:`clutter_labels`), their entries (poses, ground truth, visible fraction) removed; depth and K are
        shared."""
        ids = np.asarray(ids, dtype=np.int64)
        out = self.subset(~np.isin(self.object_ids, ids))
        out.labels = clutter_labels(self.labels, ids)
        out._pixels = out._memo = None
        return out

    def object_mask(self, obj_id: int) -> np.ndarray:
        """(H, W) bool mask of the pixels labelled ``obj_id`` (valid depth or not)."""
        return self.labels == obj_id

    def points_of(self, obj_id: int) -> np.ndarray:
        """(N, 3) float64 points ``p_cam`` (camera frame, metres) back-projected from one object's valid pixels,
        in row-major pixel order (see :func:`backproject`)."""
        return backproject(self.depth, self.K, self.object_mask(obj_id))

    def _labelled_pixels(self) -> tuple[np.ndarray, np.ndarray]:
        """(N,) row-major flat indices of the labelled pixels of valid depth (:func:`valid_depth`) and (N,) their
        labels; found once for the frame's depth and labels arrays (then read-only), and again only for new
        arrays."""
        c = self._pixels
        if c is None or c[0] is not self.depth or c[1] is not self.labels:
            lab, d = np.asarray(self.labels).ravel(), np.asarray(self.depth).ravel()
            idx = np.flatnonzero(lab != 0)
            idx = idx[valid_depth(d[idx])]
            for a in (self.depth, self.labels):
                if isinstance(a, np.ndarray):
                    a.flags.writeable = False
            c = self._pixels = (self.depth, self.labels, idx, lab[idx])
        return c[2], c[3]

    def pixels_by_id(self, ids: Sequence[int]) -> list[tuple[np.ndarray, np.ndarray]]:
        """(v, u) row-major indices of each of ``ids``' valid depth pixels (:func:`valid_pixels` within its mask);
        the labelled pixels are found once per frame (:meth:`_labelled_pixels`), not once per object or call."""
        idx, lab = self._labelled_pixels()
        W = self.labels.shape[1]
        return [np.divmod(idx[lab == i], W) for i in ids]

    def points_by_id(self, ids: Sequence[int]) -> list[np.ndarray]:
        """:meth:`points_of` of each of ``ids`` (the same points in the same order), from :meth:`pixels_by_id`."""
        return [backproject_pixels(u, v, self.depth[v, u], self.K) for v, u in self.pixels_by_id(ids)]

    def valid_pixel_counts(self) -> np.ndarray:
        """(M,) int64 pixels of valid depth (:func:`valid_pixels`) labelled with each of ``object_ids``: the
        lengths of :meth:`points_by_id`, without back-projecting (the labelled pixels found once)."""
        _, lab = self._labelled_pixels()
        return np.array([np.count_nonzero(lab == i) for i in self.object_ids], dtype=np.int64)


def label_ids(labels: np.ndarray) -> np.ndarray:
    """(M,) ascending object ids of an (H, W) label image, int64: its non-zero values outside the clutter range
    (:data:`CLUTTER_LABEL_BASE`). The unique values of the labelled pixels only: the background is most of an
    image, and sorting it costs more than everything else."""
    labels = np.asarray(labels)
    ids = np.unique(labels[labels != 0]).astype(np.int64)
    return ids[~is_clutter(ids)]


def is_clutter(labels: np.ndarray) -> np.ndarray:
    """(...) bool: label values in the clutter range [:data:`CLUTTER_LABEL_BASE`, :data:`CLUTTER_LABEL_MAX`]."""
    labels = np.asarray(labels)
    return (labels >= CLUTTER_LABEL_BASE) & (labels <= CLUTTER_LABEL_MAX)


def clutter_ids(labels: np.ndarray) -> np.ndarray:
    """(C,) ascending object ids (int64) of the clutter an (H, W) label image holds: label - CLUTTER_LABEL_BASE
    (0 for clutter of no known id)."""
    labels = np.asarray(labels)
    values = np.unique(labels[labels >= CLUTTER_LABEL_BASE]).astype(np.int64)
    return values[is_clutter(values)] - CLUTTER_LABEL_BASE


def clutter_labels(labels: np.ndarray, ids: Sequence[int]) -> np.ndarray:
    """A copy of the (H, W) label image with the pixels of objects ``ids`` relabelled as their clutter
    (``CLUTTER_LABEL_BASE + id``), in a dtype that holds the clutter range (int32 for narrower ones)."""
    labels = np.asarray(labels)
    ids = np.asarray(ids, dtype=np.int64)
    if np.any((ids <= 0) | (ids >= CLUTTER_LABEL_BASE)):
        raise ValueError(f"clutter object ids must be in [1, {CLUTTER_LABEL_BASE}), got {ids.tolist()}")
    wide = np.issubdtype(labels.dtype, np.integer) and np.iinfo(labels.dtype).max >= CLUTTER_LABEL_MAX
    dtype = labels.dtype if wide else np.int32
    out = labels.astype(dtype, copy=True)
    hit = np.isin(labels, ids)
    out[hit] += CLUTTER_LABEL_BASE
    return out


def backproject_pixels(u: np.ndarray, v: np.ndarray, z: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pinhole back-projection of given pixels: the one place spore turns pixels and depths into points.

    Pixel (v, u) at depth z is ``p_cam = ((u - cx) z / fx, (v - cy) z / fy, z)`` in the camera (optical) frame:
    x right, y down, z forward along the optical axis; pixel centres at integer coordinates.

    Args:
        u: (...) pixel columns and v: (...) pixel rows (integer or float; float grids give ray points).
        z: (...) depths along the optical axis, metres (taken as float64; z = 1 gives the rays with unit z).
        K: (3, 3) intrinsics, pixels (fx = K[0, 0], fy = K[1, 1], cx = K[0, 2], cy = K[1, 2]).
    Returns:
        (..., 3) float64 points ``p_cam``, metres.
    """
    z = np.asarray(z, dtype=np.float64)
    x = (u - K[0, 2]) * z / K[0, 0]
    y = (v - K[1, 2]) * z / K[1, 1]
    return np.stack([x, y, z], axis=-1)


def backproject(depth: np.ndarray, K: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """Back-project the valid depth pixels (optionally within ``mask``) -> (N, 3) float64 points ``p_cam``.

    Args:
        depth: (H, W) depth along the optical axis, metres; 0 / non-finite = invalid.
        K: (3, 3) intrinsics of that depth image, pixels.
        mask: (H, W) bool, or None for all pixels.
    Returns:
        (N, 3) camera-frame points in metres (:func:`backproject_pixels`), in row-major pixel order.
    """
    v, u = valid_pixels(depth, mask)
    return backproject_pixels(u, v, depth[v, u], K)


def valid_depth(depth: np.ndarray) -> np.ndarray:
    """(...) bool: depth values that are measurements (finite and > 0; 0, NaN, inf and negatives are not)."""
    depth = np.asarray(depth)
    return np.isfinite(depth) & (depth > 0)


def mask_window(mask: np.ndarray, margin_px: int = 0, margin_frac: float = 0.0) -> tuple[int, int, int, int] | None:
    """(v0, v1, u0, u1) bounding box of the (H, W) bool ``mask`` grown by ``margin_frac`` of its size plus
    ``margin_px`` pixels on every side and clipped to the image; None for an empty mask."""
    import cv2  # here only: msg_bridge imports this module and needs no OpenCV

    # cv2.boundingRect scans the mask once in C: np.nonzero materialised every index (2 ms for a full image)
    x, y, w, h = cv2.boundingRect(np.ascontiguousarray(mask, dtype=bool).view(np.uint8))
    if w == 0 or h == 0:
        return None
    return grow_window(
        (y, y + h, x, x + w), int(margin_px + margin_frac * h), mask.shape, int(margin_px + margin_frac * w)
    )


def grow_window(
    window: tuple[int, int, int, int], px: int, size: tuple[int, int], cols_px: int | None = None
) -> tuple[int, int, int, int]:
    """(v0, v1, u0, u1) ``window`` grown by ``px`` rows and ``cols_px`` (default ``px``) columns on every side,
    clipped to the (H, W) image ``size``."""
    H, W = size[:2]
    v0, v1, u0, u1 = window
    c = px if cols_px is None else cols_px
    return max(0, v0 - px), min(H, v1 + px), max(0, u0 - c), min(W, u1 + c)


def valid_pixels(depth: np.ndarray, mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(v, u) row-major indices of the valid depth pixels (:func:`valid_depth`), optionally within the (H, W) bool
    ``mask``."""
    valid = valid_depth(depth)
    if mask is not None:
        valid &= mask
    return np.nonzero(valid)
