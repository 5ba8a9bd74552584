"""Hypothesis strategies for refiner input messages, good and bad (shared by tests and ``bench/fuzz.py``).

A drawn :class:`FuzzSpec` is a plain record of choices (image size, encodings, what to break); :func:`build_case`
turns it into the four input messages of :meth:`spore_ros.pipeline.RefinePipeline.process` for either message
flavour (rclpy or rosbags). Keeping the choices separate from the messages makes a failing case printable and
replayable, and lets the benchmark tally cases by what was broken.

Images are encoded here byte by byte rather than with :mod:`msg_bridge.images`, because the bridge's writers
refuse (or clean) exactly the inputs we want to send: NaN / inf / negative depth, wrong steps, truncated data.

No rclpy import at load time; rclpy is only needed when a spec asks for the rclpy flavour.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from hypothesis import strategies as st

from msg_bridge.headers import make_header
from msg_bridge.types import MsgTypes

#: depth encodings the bridge reads, plus ones it must refuse
DEPTH_ENCODINGS = ("16UC1", "32FC1", "32FC1", "16UC1", "mono8", "bgr8", "", "32FC2")
MASK_ENCODINGS = ("mono16", "mono8", "8UC1", "16UC1", "32SC1", "rgb8", "")
DEPTH_FILLS = ("plane", "plane", "plane", "zeros", "nan", "inf", "neg_inf", "negative", "nan_patches", "flat", "huge")
MASK_KINDS = ("objects", "objects", "objects", "empty", "full", "one_pixel", "per_pixel_noise")
QUAT_KINDS = ("ok", "ok", "ok", "zero", "nan", "inf", "scaled", "slightly_off")
POSITION_KINDS = ("ok", "ok", "ok", "nan", "inf", "huge", "behind_camera", "origin")
INTRINSIC_KINDS = (
    "ok",
    "ok",
    "ok",
    "fx_zero",
    "fy_negative",
    "cx_outside",
    "cy_negative",
    "nan",
    "inf",
    "short_k",
    "tiny_f",
    "huge_f",
)
DATA_KINDS = ("ok", "ok", "ok", "ok", "truncate", "extend", "step_short", "step_padded_ok", "empty_data", "bigendian")
STAMP_KINDS = ("forward", "forward", "forward", "same", "backward", "zero", "bad_nanosec", "negative_sec")
FLAVOURS = ("rosbags", "rclpy")

#: ids the mask may hold that the YCB-V registry does not know (0 is background)
FOREIGN_IDS = (22, 99, 255, 1000, 32767)


@dataclass(frozen=True)
class FuzzSpec:
    """Every choice behind one fuzzed input set (see the ``*_KINDS`` tuples for the values).

    Attributes:
        flavour: "rosbags" or "rclpy" message classes.
        height, width: image size in pixels (all three images and CameraInfo, unless a mismatch is asked).
        ids: object ids painted into the mask (registry ids and possibly :data:`FOREIGN_IDS`).
        depth_encoding, mask_encoding: Image.encoding of depth and mask.
        depth_fill: how depth pixels are filled; mask_kind: how the mask is painted.
        depth_data, mask_data: what happens to Image.data / step / is_bigendian.
        size_mismatch: "none", "mask", "info" (that one is 1 pixel taller).
        intrinsics: K corruption; pose_count_delta: poses sent minus ids in the mask.
        quat, position: corruption of one pose (index ``bad_pose``), the others are good.
        stamp: header stamp relative to the previous case of a sequence; seed: pixel-level randomness.
    """

    flavour: str = "rosbags"
    height: int = 24
    width: int = 32
    ids: tuple[int, ...] = (2, 5)
    depth_encoding: str = "16UC1"
    mask_encoding: str = "mono16"
    depth_fill: str = "plane"
    mask_kind: str = "objects"
    depth_data: str = "ok"
    mask_data: str = "ok"
    size_mismatch: str = "none"
    intrinsics: str = "ok"
    pose_count_delta: int = 0
    quat: str = "ok"
    position: str = "ok"
    bad_pose: int = 0
    stamp: str = "forward"
    seed: int = 0

    def broken(self) -> list[str]:
        """Names of the fields that deviate from a valid input (empty list = should be refined)."""
        good = FuzzSpec()
        out = []
        for name in (
            "depth_fill",
            "mask_kind",
            "depth_data",
            "mask_data",
            "size_mismatch",
            "intrinsics",
            "quat",
            "position",
            "stamp",
        ):
            value = getattr(self, name)
            if value not in (getattr(good, name), "ok", "plane", "objects", "forward", "step_padded_ok"):
                out.append(f"{name}={value}")
        if self.pose_count_delta:
            out.append(f"pose_count_delta={self.pose_count_delta}")
        if self.depth_encoding not in ("16UC1", "32FC1"):
            out.append(f"depth_encoding={self.depth_encoding!r}")
        if self.mask_encoding not in ("mono16", "mono8", "8UC1", "16UC1", "32SC1"):
            out.append(f"mask_encoding={self.mask_encoding!r}")
        if any(i in FOREIGN_IDS for i in self.ids):
            out.append("foreign_id")
        return out


#: spec field -> the values that break it (the good values are the FuzzSpec defaults / valid_specs choices)
BAD_VALUES: dict[str, tuple[Any, ...]] = {
    "depth_encoding": tuple(e for e in DEPTH_ENCODINGS if e not in ("16UC1", "32FC1")),
    "mask_encoding": ("rgb8", "", "32FC1"),
    "depth_fill": tuple(f for f in DEPTH_FILLS if f != "plane"),
    "mask_kind": tuple(k for k in MASK_KINDS if k != "objects"),
    "depth_data": tuple(k for k in DATA_KINDS if k not in ("ok", "step_padded_ok", "bigendian")),
    "mask_data": tuple(k for k in DATA_KINDS if k not in ("ok", "step_padded_ok", "bigendian")),
    "size_mismatch": ("mask", "info"),
    "intrinsics": tuple(k for k in INTRINSIC_KINDS if k != "ok"),
    "pose_count_delta": (-1, 1),
    "quat": tuple(k for k in QUAT_KINDS if k != "ok"),
    "position": tuple(k for k in POSITION_KINDS if k != "ok"),
    "stamp": tuple(k for k in STAMP_KINDS if k != "forward"),
    "ids": "foreign",
    "size": "tiny",
}


@st.composite
def fuzz_specs(
    draw: Any,
    known_ids: tuple[int, ...] = tuple(range(1, 22)),
    flavours: tuple[str, ...] = FLAVOURS,
    max_side: int = 48,
) -> FuzzSpec:
    """Strategy of :class:`FuzzSpec`: a valid input (see :func:`valid_specs`) with 0-3 of its fields broken
    (:data:`BAD_VALUES`), so that every check is reached both alone and in combination."""
    spec = draw(valid_specs(known_ids, flavours, max_side))
    broken = draw(st.lists(st.sampled_from(sorted(BAD_VALUES)), min_size=0, max_size=3, unique=True))
    changes: dict[str, Any] = {}
    for name in broken:
        if name == "ids":
            extra = draw(st.lists(st.sampled_from(FOREIGN_IDS), min_size=1, max_size=2, unique=True))
            changes["ids"] = tuple(sorted(set(spec.ids) | set(extra)))
        elif name == "size":
            changes["height"] = draw(st.integers(1, 3))
            changes["width"] = draw(st.integers(1, 3))
        else:
            changes[name] = draw(st.sampled_from(BAD_VALUES[name]))
    changes["bad_pose"] = draw(st.integers(0, 3))
    return replace(spec, **changes)


def valid_specs(
    known_ids: tuple[int, ...] = tuple(range(1, 22)), flavours: tuple[str, ...] = FLAVOURS, max_side: int = 48
) -> Any:
    """Strategy of specs that must be refined: good encodings, objects painted large enough, forward stamps."""
    return st.builds(
        FuzzSpec,
        flavour=st.sampled_from(flavours),
        height=st.integers(24, max(24, max_side)),
        width=st.integers(24, max(24, max_side)),
        ids=st.lists(st.sampled_from(known_ids), min_size=1, max_size=2, unique=True).map(lambda v: tuple(sorted(v))),
        depth_encoding=st.sampled_from(("16UC1", "32FC1")),
        mask_encoding=st.sampled_from(("mono16", "mono8", "8UC1", "16UC1", "32SC1")),
        depth_data=st.sampled_from(("ok", "step_padded_ok", "bigendian")),
        mask_data=st.sampled_from(("ok", "step_padded_ok", "bigendian")),
        seed=st.integers(0, 2**31 - 1),
    )


# ------------------------------------------------------------------------------------------ building
@dataclass
class FuzzCase:
    """The messages of one spec; ``stamp_ns`` is the depth stamp the case was given (may be invalid)."""

    spec: FuzzSpec
    depth: Any
    info: Any
    mask: Any
    poses: Any
    stamp_ns: int
    refused: list[str] = field(default_factory=list)  # corruptions the message class itself would not take

    def messages(self) -> tuple[Any, Any, Any, Any]:
        return self.depth, self.info, self.mask, self.poses


def _types(flavour: str) -> MsgTypes:
    from msg_bridge.types import RCLPY_TYPES, rosbags_types

    if flavour == "rclpy":
        return RCLPY_TYPES
    if flavour == "rosbags":
        return rosbags_types()
    raise ValueError(f"flavour must be 'rosbags' or 'rclpy', got {flavour!r}")


def _intrinsics(h: int, w: int) -> np.ndarray:
    f = 1.6 * max(h, w)  # a ~35 degree field of view, whatever the size
    return np.array([[f, 0.0, (w - 1) / 2.0], [0.0, f, (h - 1) / 2.0], [0.0, 0.0, 1.0]])


def _scene(spec: FuzzSpec, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) float64 depth in metres and int64 labels following ``spec.depth_fill`` / ``spec.mask_kind``."""
    h, w = spec.height, spec.width
    v, _u = np.mgrid[0:h, 0:w].astype(np.float64)
    depth = 0.9 + 0.3 * (v / max(h - 1, 1))  # a table seen from above at an angle
    labels = np.zeros((h, w), dtype=np.int64)
    ids = list(spec.ids)
    if spec.mask_kind == "objects":
        for k, obj in enumerate(ids):  # one rectangle per object, side by side, raised above the table
            u0 = int(k * w / len(ids))
            u1 = max(u0 + 1, int((k + 1) * w / len(ids)) - 1)
            v0, v1 = int(0.25 * h), max(int(0.25 * h) + 1, int(0.8 * h))
            labels[v0:v1, u0:u1] = obj
            depth[v0:v1, u0:u1] -= 0.05
    elif spec.mask_kind == "full":
        labels[:] = ids[0]
    elif spec.mask_kind == "one_pixel":
        for k, obj in enumerate(ids):
            labels[min(k, h - 1), min(k, w - 1)] = obj
    elif spec.mask_kind == "per_pixel_noise":
        labels = rng.choice(np.array([0] + ids), size=(h, w))
    fill = spec.depth_fill
    if fill == "zeros":
        depth[:] = 0.0
    elif fill == "nan":
        depth[:] = np.nan
    elif fill == "inf":
        depth[:] = np.inf
    elif fill == "neg_inf":
        depth[:] = -np.inf
    elif fill == "negative":
        depth = -depth
    elif fill == "nan_patches":
        depth[rng.random((h, w)) < 0.5] = np.nan
    elif fill == "flat":
        depth[:] = 1.0
    elif fill == "huge":
        depth[:] = 1e30
    return depth, labels


def _raw_image(
    types: MsgTypes,
    array: np.ndarray,
    dtype: np.dtype,
    encoding: str,
    header: Any,
    data_kind: str,
    rng: np.random.Generator,
) -> tuple[Any, list[str]]:
    """Image of ``array`` cast to ``dtype`` without cleaning, then ``data_kind`` applied to data / step."""
    big = data_kind == "bigendian"
    wire = dtype.newbyteorder(">" if big else "<") if dtype.itemsize > 1 else dtype
    with np.errstate(invalid="ignore", over="ignore"):
        arr = (
            array.astype(wire)
            if dtype.kind == "f"
            else np.clip(np.nan_to_num(array), np.iinfo(dtype).min, np.iinfo(dtype).max).astype(wire)
        )
    h, w = arr.shape
    pad = 3 if data_kind == "step_padded_ok" else 0
    rows = np.zeros((h, w * dtype.itemsize + pad), dtype=np.uint8)
    rows[:, : w * dtype.itemsize] = np.ascontiguousarray(arr).view(np.uint8).reshape(h, -1)
    data = rows.tobytes()
    step = rows.shape[1]
    if data_kind == "truncate":
        data = data[: int(rng.integers(0, max(len(data), 1)))]
    elif data_kind == "extend":
        data = data + bytes(int(rng.integers(1, 64)))
    elif data_kind == "step_short":
        step = max(0, w * dtype.itemsize - 1)
    elif data_kind == "empty_data":
        data = b""
    msg = types.new(
        "sensor_msgs/msg/Image",
        header=header,
        height=h,
        width=w,
        encoding=encoding,
        is_bigendian=int(big),
        step=step,
        data=types.uint8_array(data),
    )
    return msg, []


def _depth_wire(spec: FuzzSpec, depth_m: np.ndarray) -> tuple[np.ndarray, np.dtype]:
    if spec.depth_encoding == "32FC1":
        return depth_m, np.dtype(np.float32)
    if spec.depth_encoding in ("mono8",):
        return depth_m * 100.0, np.dtype(np.uint8)
    with np.errstate(invalid="ignore", over="ignore"):
        return depth_m * 1000.0, np.dtype(np.uint16)  # 16UC1 mm, and any unknown encoding gets these bytes


def _mask_dtype(encoding: str) -> np.dtype:
    return {"mono8": np.dtype(np.uint8), "8UC1": np.dtype(np.uint8), "32SC1": np.dtype(np.int32)}.get(
        encoding, np.dtype(np.uint16)
    )


def _stamp(spec: FuzzSpec, previous_ns: int) -> tuple[int, int, int]:
    """(stamp_ns, sec, nanosec) of the case; sec/nanosec may be out of range on purpose."""
    kind = spec.stamp
    if kind == "forward":
        ns = previous_ns + 100_000_000
    elif kind == "same":
        ns = previous_ns
    elif kind == "backward":
        ns = max(0, previous_ns - 1_000_000_000)
    elif kind == "zero":
        ns = 0
    elif kind == "bad_nanosec":
        return previous_ns, previous_ns // 10**9, 1_500_000_000
    else:  # negative_sec
        return -(10**9), -1, 0
    return ns, ns // 10**9, ns % 10**9


def _set_stamp(header: Any, sec: int, nanosec: int) -> bool:
    try:
        header.stamp.sec = int(sec)
        header.stamp.nanosec = int(nanosec)
        return True
    except (AssertionError, TypeError, ValueError):  # rclpy refuses out-of-range fields at assignment
        return False


def _poses(
    spec: FuzzSpec,
    types: MsgTypes,
    header: Any,
    K: np.ndarray,
    labels: np.ndarray,
    depth: np.ndarray,
    rng: np.random.Generator,
) -> tuple[Any, list[str]]:
    """PoseArray of one pose per mask id (+ ``pose_count_delta``), the ``bad_pose``-th one corrupted."""
    from msg_bridge.poses import matrices_to_pose_array
    from spore_core.geometry import axis_angle_to_matrix, make_pose

    ids = [int(i) for i in np.unique(labels) if i != 0] or list(spec.ids)
    n = max(0, len(ids) + spec.pose_count_delta)
    T = np.zeros((n, 4, 4))
    for k in range(n):
        obj = ids[min(k, len(ids) - 1)]
        v, u = np.nonzero(labels == obj)
        uc, vc = (u.mean(), v.mean()) if len(u) else (K[0, 2], K[1, 2])
        z = 0.9
        x, y = (uc - K[0, 2]) / K[0, 0] * z, (vc - K[1, 2]) / K[1, 1] * z
        R = axis_angle_to_matrix(rng.normal(size=3) + 1e-6, float(rng.uniform(0.0, 0.5)))
        T[k] = make_pose(R, np.array([x, y, z]))
    msg = matrices_to_pose_array(types, T, header)
    refused: list[str] = []
    if n == 0:
        return msg, refused
    pose = msg.poses[spec.bad_pose % n]
    q, p = pose.orientation, pose.position
    try:
        if spec.quat == "zero":
            q.x = q.y = q.z = q.w = 0.0
        elif spec.quat == "nan":
            q.w = float("nan")
        elif spec.quat == "inf":
            q.x = float("inf")
        elif spec.quat == "scaled":
            q.x, q.y, q.z, q.w = 2 * q.x, 2 * q.y, 2 * q.z, 2 * q.w
        elif spec.quat == "slightly_off":  # float32 round-off: must be accepted
            q.w = q.w * (1 + 2e-4)
        if spec.position == "nan":
            p.y = float("nan")
        elif spec.position == "inf":
            p.z = float("-inf")
        elif spec.position == "huge":
            p.x = 1e30
        elif spec.position == "behind_camera":
            p.z = -0.5
        elif spec.position == "origin":
            p.x = p.y = p.z = 0.0
    except (AssertionError, TypeError, ValueError):
        refused.append("pose")
    return msg, refused


def build_case(spec: FuzzSpec, previous_stamp_ns: int = 1_000_000_000, frame_id: str = "camera_optical") -> FuzzCase:
    """The four input messages of ``spec`` (depth, camera_info, mask, poses) with the stamp ``spec.stamp``
    relative to ``previous_stamp_ns``. Deterministic in ``spec``."""
    if spec.height < 1 or spec.width < 1:
        raise ValueError(f"spec image size must be >= 1 x 1, got {spec.width} x {spec.height}")
    types = _types(spec.flavour)
    rng = np.random.default_rng(spec.seed)
    stamp_ns, sec, nanosec = _stamp(spec, previous_stamp_ns)
    depth_m, labels = _scene(spec, rng)
    K = _intrinsics(spec.height, spec.width)
    refused: list[str] = []

    def header() -> Any:
        hd = make_header(types, 0, frame_id)
        if not _set_stamp(hd, sec, nanosec):
            refused.append("stamp")
            _set_stamp(hd, max(stamp_ns, 0) // 10**9, max(stamp_ns, 0) % 10**9)
        return hd

    wire, dtype = _depth_wire(spec, depth_m)
    depth_msg, _ = _raw_image(types, wire, dtype, spec.depth_encoding, header(), spec.depth_data, rng)
    mask_labels = labels
    if spec.size_mismatch == "mask":
        mask_labels = np.concatenate([labels, labels[-1:]], axis=0)
    mask_msg, _ = _raw_image(
        types, mask_labels, _mask_dtype(spec.mask_encoding), spec.mask_encoding, header(), spec.mask_data, rng
    )
    info_size = (spec.height + (spec.size_mismatch == "info"), spec.width)
    Kc = K.copy()
    kind = spec.intrinsics
    if kind == "fx_zero":
        Kc[0, 0] = 0.0
    elif kind == "fy_negative":
        Kc[1, 1] = -Kc[1, 1]
    elif kind == "cx_outside":
        Kc[0, 2] = spec.width + 10.0
    elif kind == "cy_negative":
        Kc[1, 2] = -1.0
    elif kind == "nan":
        Kc[1, 2] = np.nan
    elif kind == "inf":
        Kc[0, 0] = np.inf
    elif kind == "tiny_f":
        Kc[0, 0] = Kc[1, 1] = 1e-9
    elif kind == "huge_f":
        Kc[0, 0] = Kc[1, 1] = 1e12
    from msg_bridge.camera_info import K_to_camera_info

    info_msg = K_to_camera_info(types, Kc, info_size, header())
    if kind == "short_k":
        try:
            info_msg.k = types.float64_array(Kc.ravel()[:5])
        except (AssertionError, TypeError, ValueError):
            refused.append("short_k")
    poses_msg, pose_refused = _poses(spec, types, header(), K, labels, depth_m, rng)
    refused += pose_refused
    return FuzzCase(spec, depth_msg, info_msg, mask_msg, poses_msg, stamp_ns, sorted(set(refused)))
