"""Bounded, checked readers of the data files the project reads: JSON, PNG images, MATLAB ``.mat`` files.

Each reader checks what a file declares (its size, an image's size in its PNG header, a variable's shape in the
``.mat`` header, JSON nesting) against a named limit before anything of that size is allocated, so that a small
hostile or damaged file fails with one line naming it instead of exhausting memory or the stack. Every reader
takes the error type of its caller (``error``: e.g. a dataset reader's format error), so that the caller's
handling (a skipped frame, an exit status) stays the same. The YAML reader is :mod:`spore_core.yaml_io`.
"""

from __future__ import annotations

import json
import math
import re
import struct
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

#: Largest JSON file read (bytes). BOP's largest (a scene_gt.json of 1000 images x 20 objects) is ~6 MB.
MAX_JSON_BYTES = 64 << 20
#: Deepest nesting of JSON objects and arrays accepted (BOP files nest 3 levels, a weights sidecar 2).
MAX_JSON_DEPTH = 64
#: Most pixels of an image decoded: 4096 x 4096 (the largest real frames are 1280 x 720).
MAX_IMAGE_PIXELS = 4096 * 4096
#: Largest image file read (bytes): a 4096 x 4096 16-bit PNG stored uncompressed is 32 MB.
MAX_IMAGE_BYTES = 64 << 20
#: Largest ``.mat`` file read (bytes). A YCB-Video meta.mat with its vertex map is ~2 MB.
MAX_MAT_BYTES = 64 << 20
#: Most values of one ``.mat`` variable read (a frame's poses: 12 per object; PoseCNN rois: 7 per detection).
MAX_MAT_ELEMENTS = 1 << 20
#: Range of a scale read from a file (depth units per metre, millimetres per depth unit).
SCALE_RANGE = (1e-9, 1e9)

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_COLOURS = {0: "grey", 2: "RGB", 3: "palette", 4: "grey + alpha", 6: "RGBA"}
_NUMERIC_MAT_CLASSES = {"double", "single", "logical"} | {f"{s}int{b}" for s in ("", "u") for b in (8, 16, 32, 64)}
_JSON_STRING = re.compile(rb'"[^"\\]*(?:\\.[^"\\]*)*"', re.DOTALL)
_NOT_BRACKETS = bytes(b for b in range(256) if b not in b"[]{}")


def read_limited(path: str | Path, limit: int, what: str, error: type[Exception]) -> bytes:
    """The bytes of ``path``, at most ``limit`` (never the whole of a huge or endless file); ``error`` names the
    file when it is missing, unreadable or larger."""
    try:
        with open(path, "rb") as fh:
            raw = fh.read(limit + 1)
    except FileNotFoundError:
        raise error(f"missing {path}") from None
    except OSError as err:
        raise error(f"cannot read {path}: {err}") from err
    if len(raw) > limit:
        raise error(f"{path}: {what} larger than the limit of {limit} bytes")
    return raw


def _json_depth(raw: bytes) -> int:
    """Deepest nesting of ``[`` / ``{`` in JSON text (string contents left out), found without parsing."""
    brackets = np.frombuffer(_JSON_STRING.sub(b'""', raw).translate(None, _NOT_BRACKETS), dtype=np.uint8)
    step = 1 - 2 * ((brackets == ord("]")) | (brackets == ord("}"))).astype(np.int32)
    return int(np.cumsum(step).max(initial=0))


def read_json(path: str | Path, error: type[Exception] = ValueError, max_bytes: int = MAX_JSON_BYTES) -> Any:
    """The document of the JSON file ``path``: at most ``max_bytes`` read, nesting at most :data:`MAX_JSON_DEPTH`;
    a missing, larger, deeper or invalid file raises ``error`` in one line naming it."""
    raw = read_limited(path, max_bytes, "JSON file", error)
    depth = _json_depth(raw)
    if depth > MAX_JSON_DEPTH:
        raise error(f"{path}: JSON nested {depth} levels deep, deeper than the limit of {MAX_JSON_DEPTH}")
    try:
        return json.loads(raw)
    except (ValueError, RecursionError) as err:  # JSONDecodeError, UnicodeDecodeError, integers too long
        raise error(f"{path} is not valid JSON: {str(err)[:200]}") from None


def png_header(path: Path, error: type[Exception]) -> tuple[int, int, int, int]:
    """(width, height, bit depth, colour type) from the IHDR header of the PNG file ``path``."""
    head = _head(path, 33, error)
    if len(head) < 26 or not head.startswith(PNG_SIGNATURE) or head[12:16] != b"IHDR":
        raise error(f"{path}: not a PNG file (no PNG signature and IHDR header)")
    width, height = struct.unpack(">II", head[16:24])
    return width, height, head[24], head[25]


def _head(path: Path, n: int, error: type[Exception]) -> bytes:
    try:
        with open(path, "rb") as fh:
            return fh.read(n)
    except OSError as err:
        raise error(f"cannot read {path}: {err}") from err


def read_png(
    path: str | Path, what: str, error: type[Exception], missing_ok: bool = False, max_pixels: int = MAX_IMAGE_PIXELS
) -> np.ndarray | None:
    """A one-channel 8- or 16-bit PNG (``what``: "depth", "label", "mask") as (H, W) uint8 or uint16, its own
    dtype; its size is read from the header and checked against ``max_pixels`` before it is decoded.

    Returns None for a missing file when ``missing_ok``; any other problem raises ``error`` naming the file.
    """
    import cv2

    path = Path(path)
    if not path.is_file():
        if missing_ok:
            return None
        raise error(f"missing {what} image {path}")
    size = path.stat().st_size
    if size > MAX_IMAGE_BYTES:
        raise error(f"{path}: {what} image of {size} bytes, larger than the limit of {MAX_IMAGE_BYTES} bytes")
    width, height, bits, colour = png_header(path, error)
    if width * height > max_pixels or width == 0 or height == 0:
        raise error(
            f"{path}: {what} image of {width} x {height} pixels, outside 1 to {max_pixels} pixels (the header's size)"
        )
    if colour != 0 or bits not in (8, 16):
        raise error(
            f"{path}: {what} PNG must be one-channel grey of 8 or 16 bits, the header says "
            f"{_PNG_COLOURS.get(colour, f'colour type {colour}')} of {bits} bits"
        )
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None or img.shape != (height, width):
        raise error(f"{path}: {what} PNG cannot be decoded (damaged or truncated)")
    return img


def read_mat(path: str | Path, names: Iterable[str], error: type[Exception]) -> dict[str, Any]:
    """The variables ``names`` of the ``.mat`` file ``path`` (those it has; no other is read): the file at most
    :data:`MAX_MAT_BYTES`, each variable numeric and at most :data:`MAX_MAT_ELEMENTS` values by its header."""
    import scipy.io

    path, names = Path(path), list(names)
    if not path.is_file():
        raise error(f"missing {path}")
    size = path.stat().st_size
    if size > MAX_MAT_BYTES:
        raise error(f"{path}: .mat file of {size} bytes, larger than the limit of {MAX_MAT_BYTES} bytes")
    try:
        listed = scipy.io.whosmat(str(path))
    except Exception as err:  # scipy raises several types (ValueError, MatReadError, OSError) for bad files
        raise error(f"{path} is not a readable .mat file: {str(err)[:200]}") from err
    for name, shape, cls in listed:
        if name not in names:
            continue
        n = math.prod(int(s) for s in shape)
        if n > MAX_MAT_ELEMENTS:
            raise error(f"{path}: {name!r} holds {n} values {tuple(shape)}, more than the limit {MAX_MAT_ELEMENTS}")
        if cls not in _NUMERIC_MAT_CLASSES:
            raise error(f"{path}: {name!r} is a MATLAB {str(cls)[:20]}, not a numeric array")
    try:
        return scipy.io.loadmat(str(path), variable_names=names)
    except Exception as err:  # as above
        raise error(f"{path} is not a readable .mat file: {str(err)[:200]}") from err


def scale_from_file(value: Any, where: str, error: type[Exception]) -> float:
    """One scale read from a file (a depth factor or depth scale): a finite number in :data:`SCALE_RANGE`."""
    v = np.asarray(value, dtype=object).reshape(-1)
    try:
        x = float(v[0]) if v.size == 1 and not isinstance(v[0], (bool, str)) else math.nan
    except (TypeError, ValueError):
        x = math.nan
    lo, hi = SCALE_RANGE
    if not lo <= x <= hi:  # also refuses NaN
        raise error(f"{where} must be one finite positive number in [{lo:g}, {hi:g}], got {str(v.tolist())[:80]}")
    return x


def pinhole_from_file(values: Any, where: str, error: type[Exception]) -> np.ndarray:
    """(3, 3) float64 camera matrix read from a file: 9 finite values, fx and fy positive."""
    try:
        K = np.asarray(values, dtype=np.float64).reshape(3, 3)
    except (TypeError, ValueError):
        K = None
    if K is None or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise error(f"{where} must be a (3, 3) pinhole matrix, got {str(values)[:200]}")
    return K
