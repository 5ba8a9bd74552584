"""``sensor_msgs/Image`` <-> numpy for depth (REP 118) and instance-label images.

Depth: ``16UC1`` in millimetres or ``32FC1`` in metres; readers return (H, W) float32 metres with 0 meaning
"no measurement" (REP 118's NaN, 0 and +-inf, and negative values, all map to 0). Labels: ``mono8`` / ``8UC1``
(uint8), ``mono16`` / ``16UC1`` (uint16) or ``32SC1`` (int32); pixel value = object id, 0 = background.

Readers honour ``step`` (row padding) and ``is_bigendian`` and never trust the metadata: every inconsistency
raises :class:`ImageError` with a machine-readable ``code`` before any reshape could fail or allocate.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from msg_bridge.types import MsgTypes, uint8_buffer
from spore_core.frame import valid_depth
from spore_core.refiner_api import RejectReason
from spore_core.text import bounded

#: default upper bound on width * height; a corrupt header must not make us allocate gigabytes
MAX_PIXELS = 4096 * 4096

DEPTH_ENCODINGS = {"16UC1": np.dtype(np.uint16), "32FC1": np.dtype(np.float32)}
LABEL_ENCODINGS = {
    "mono8": np.dtype(np.uint8),
    "8UC1": np.dtype(np.uint8),
    "mono16": np.dtype(np.uint16),
    "16UC1": np.dtype(np.uint16),
    "32SC1": np.dtype(np.int32),
}
MM_PER_M = 1000.0


class ImageError(ValueError):
    """An image message that cannot be decoded.

    Attributes:
        code: :class:`RejectReason` bad_encoding | empty_image | too_many_pixels | bad_data_length (data
            length or step inconsistent with width, height and encoding).
    """

    def __init__(self, code: RejectReason, message: str) -> None:
        super().__init__(message)
        self.code = code


def check_image_header(msg: Any, what: str, max_pixels: int, itemsize: int | None = None) -> None:
    """What an image's header says before its data is touched: raise :class:`ImageError` ``empty_image`` (zero
    width or height), ``too_many_pixels`` (``width x height`` over ``max_pixels``) or ``bad_data_length`` (``step``
    under ``width x itemsize`` when the pixel size is known, or the data not ``step x height`` bytes).

    The node runs it in its subscription callback (an oversized image is dropped before it is stored or sent to the
    worker); the decoders below run it again, with the encoding's pixel size.
    """
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    if h <= 0 or w <= 0:
        raise ImageError(RejectReason.EMPTY_IMAGE, f"{what} image has zero size ({w} x {h})")
    if h * w > max_pixels:
        raise ImageError(
            RejectReason.TOO_MANY_PIXELS, f"{what} image {w} x {h} = {h * w} pixels exceeds the limit {max_pixels}"
        )
    if itemsize is not None and step < w * itemsize:
        raise ImageError(
            RejectReason.BAD_DATA_LENGTH,
            f"{what} image step {step} < width {w} x {itemsize} bytes ({bounded(msg.encoding, 32)})",
        )
    size = uint8_buffer(msg.data).size
    if size != step * h:
        raise ImageError(
            RejectReason.BAD_DATA_LENGTH,
            f"{what} image data has {size} bytes but step {step} x height {h} = {step * h}",
        )


def _decode(msg: Any, encodings: dict[str, np.dtype], what: str, max_pixels: int) -> np.ndarray:
    """Decode one-channel ``msg`` into an (H, W) array of ``encodings[msg.encoding]`` in native byte order."""
    encoding = str(msg.encoding)
    if encoding not in encodings:
        raise ImageError(
            RejectReason.BAD_ENCODING,
            f"{what} image encoding {bounded(encoding, 32)!r} is not supported; expected one of {sorted(encodings)}",
        )
    dtype = encodings[encoding]
    check_image_header(msg, what, max_pixels, dtype.itemsize)
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    rows = uint8_buffer(msg.data).reshape(h, step)[:, : w * dtype.itemsize]
    wire = dtype.newbyteorder(">" if bool(msg.is_bigendian) else "<") if dtype.itemsize > 1 else dtype
    return np.ascontiguousarray(rows).view(wire).reshape(h, w).astype(dtype, copy=False)


def image_to_depth(msg: Any, max_pixels: int = MAX_PIXELS) -> np.ndarray:
    """Depth image (16UC1 mm or 32FC1 m) -> (H, W) float32 metres, 0 = no measurement."""
    raw = _decode(msg, DEPTH_ENCODINGS, "depth", max_pixels)
    if raw.dtype == np.uint16:
        return (raw.astype(np.float64) / MM_PER_M).astype(np.float32)
    depth = raw.astype(np.float32, copy=True)
    depth[~np.isfinite(depth) | (depth < 0)] = 0.0
    return depth


def image_to_labels(msg: Any, max_pixels: int = MAX_PIXELS) -> np.ndarray:
    """Label image (mono8/8UC1/mono16/16UC1/32SC1) -> (H, W) int64 object ids, 0 = background."""
    return _decode(msg, LABEL_ENCODINGS, "mask", max_pixels).astype(np.int64)


def _encode(
    types: MsgTypes,
    array: np.ndarray,
    header: Any,
    encoding: str,
    dtype: np.dtype,
    is_bigendian: bool,
    row_padding: int,
) -> Any:
    if row_padding < 0:
        raise ValueError(f"row_padding must be >= 0, got {row_padding}")
    h, w = array.shape
    wire = dtype.newbyteorder(">" if is_bigendian else "<") if dtype.itemsize > 1 else dtype
    rows = np.zeros((h, w * dtype.itemsize + row_padding), dtype=np.uint8)
    rows[:, : w * dtype.itemsize] = np.ascontiguousarray(array.astype(wire)).view(np.uint8).reshape(h, -1)
    return types.new(
        "sensor_msgs/msg/Image",
        header=header,
        height=h,
        width=w,
        encoding=encoding,
        is_bigendian=int(bool(is_bigendian)),
        step=rows.shape[1],
        data=types.uint8_array(rows),
    )


def _check_2d(array: np.ndarray, what: str) -> np.ndarray:
    array = np.asarray(array)
    if array.ndim != 2 or array.shape[0] == 0 or array.shape[1] == 0:
        raise ValueError(f"{what} must be a non-empty (H, W) array, got shape {array.shape}")
    return array


def depth_to_image(
    types: MsgTypes,
    depth: np.ndarray,
    header: Any,
    encoding: str = "16UC1",
    is_bigendian: bool = False,
    row_padding: int = 0,
) -> Any:
    """(H, W) depth in metres (0 / non-finite = none) -> Image (16UC1 mm, rounded, > 65.535 m -> 0; or 32FC1 m).

    ``row_padding`` extra zero bytes per row (``step = width * bpp + row_padding``) exist to test readers.
    """
    depth = _check_2d(depth, "depth").astype(np.float64)
    if encoding not in DEPTH_ENCODINGS:
        raise ValueError(f"depth encoding must be one of {sorted(DEPTH_ENCODINGS)}, got {encoding!r}")
    valid = valid_depth(depth)
    if encoding == "16UC1":
        mm = np.where(valid, np.rint(depth * MM_PER_M), 0.0)
        mm[mm > np.iinfo(np.uint16).max] = 0.0  # not representable: "no measurement" beats a wrapped value
        out = mm.astype(np.uint16)
    else:
        out = np.where(valid, depth, 0.0).astype(np.float32)
    return _encode(types, out, header, encoding, DEPTH_ENCODINGS[encoding], is_bigendian, row_padding)


def labels_to_image(
    types: MsgTypes,
    labels: np.ndarray,
    header: Any,
    encoding: str = "mono16",
    is_bigendian: bool = False,
    row_padding: int = 0,
) -> Any:
    """(H, W) integer object ids -> label Image; raises ValueError when an id does not fit ``encoding``."""
    labels = _check_2d(labels, "labels")
    if encoding not in LABEL_ENCODINGS:
        raise ValueError(f"label encoding must be one of {sorted(LABEL_ENCODINGS)}, got {encoding!r}")
    dtype = LABEL_ENCODINGS[encoding]
    info = np.iinfo(dtype)
    if labels.min() < max(info.min, 0) or labels.max() > info.max:
        raise ValueError(f"label ids [{labels.min()}, {labels.max()}] do not fit {encoding} ({dtype})")
    return _encode(types, labels, header, encoding, dtype, is_bigendian, row_padding)
