"""``sensor_msgs/CameraInfo`` <-> intrinsics K (3, 3) and image size, with validation."""

from __future__ import annotations

from typing import Any

import numpy as np

from msg_bridge.types import MsgTypes
from spore_core.refiner_api import RejectReason

#: accepted focal lengths, pixels: below 1 px a pixel spans more than 53 degrees; 1e7 px is a 1920-pixel-wide
#: image with a 0.01 degree field of view. Outside, back-projected points reach 1e9 m and more (Open3D refuses them)
MIN_FOCAL_PX = 1.0
MAX_FOCAL_PX = 1e7


class CameraInfoError(ValueError):
    """Camera intrinsics that cannot be used.

    Attributes:
        code: :class:`RejectReason` bad_intrinsics (non-finite, fx/fy <= 0, principal point outside the image,
            zero size) or size_mismatch (CameraInfo size differs from the image it should describe).
    """

    def __init__(self, code: RejectReason, message: str) -> None:
        super().__init__(message)
        self.code = code


def camera_info_to_K(msg: Any) -> tuple[np.ndarray, tuple[int, int]]:
    """CameraInfo -> (K (3, 3) float64, (height, width)); not validated (see :func:`validate_intrinsics`)."""
    k = np.asarray(list(msg.k), dtype=np.float64)
    if k.size != 9:
        raise CameraInfoError(RejectReason.BAD_INTRINSICS, f"CameraInfo.k has {k.size} values, expected 9")
    return k.reshape(3, 3), (int(msg.height), int(msg.width))


def validate_intrinsics(K: np.ndarray, size: tuple[int, int], image_size: tuple[int, int] | None = None) -> None:
    """Raise :class:`CameraInfoError` unless K is a usable pinhole matrix for an image of ``size`` (H, W).

    Checks: all finite, a pinhole matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` (no skew, last row exactly
    ``0 0 1``), fx and fy in [:data:`MIN_FOCAL_PX`, :data:`MAX_FOCAL_PX`] (no subnormals, no 1e12),
    0 <= cx < W and 0 <= cy < H, H, W > 0, and ``size == image_size`` when the size of the image the
    intrinsics belong to is given.
    """
    K = np.asarray(K, dtype=np.float64)
    h, w = int(size[0]), int(size[1])
    if K.shape != (3, 3):
        raise CameraInfoError(RejectReason.BAD_INTRINSICS, f"K must be (3, 3), got {K.shape}")
    if not np.all(np.isfinite(K)):
        raise CameraInfoError(RejectReason.BAD_INTRINSICS, f"K has non-finite values: {K.ravel().tolist()}")
    if h <= 0 or w <= 0:
        raise CameraInfoError(RejectReason.BAD_INTRINSICS, f"camera info size is zero ({w} x {h})")
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if fx <= 0 or fy <= 0:
        raise CameraInfoError(RejectReason.BAD_INTRINSICS, f"focal lengths must be > 0, got fx={fx} fy={fy}")
    if min(fx, fy) < MIN_FOCAL_PX or max(fx, fy) > MAX_FOCAL_PX:
        raise CameraInfoError(
            RejectReason.BAD_INTRINSICS,
            f"focal lengths must be in [{MIN_FOCAL_PX:g}, {MAX_FOCAL_PX:g}] pixels, got fx={fx} fy={fy}",
        )
    if K[0, 1] != 0 or K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
        raise CameraInfoError(
            RejectReason.BAD_INTRINSICS,
            f"K must be a pinhole matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew), got {K.ravel().tolist()}",
        )
    if not (0 <= cx < w and 0 <= cy < h):
        raise CameraInfoError(
            RejectReason.BAD_INTRINSICS, f"principal point ({cx}, {cy}) lies outside the {w} x {h} image"
        )
    if image_size is not None and (int(image_size[0]), int(image_size[1])) != (h, w):
        raise CameraInfoError(
            RejectReason.SIZE_MISMATCH,
            f"camera info is {w} x {h} but the depth image is {image_size[1]} x {image_size[0]}",
        )


def K_to_camera_info(types: MsgTypes, K: np.ndarray, size: tuple[int, int], header: Any) -> Any:
    """K (3, 3) and (height, width) -> CameraInfo (plumb_bob, zero distortion, P = [K | 0], R = I)."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must be (3, 3), got {K.shape}")
    P = np.concatenate([K, np.zeros((3, 1))], axis=1)
    return types.new(
        "sensor_msgs/msg/CameraInfo",
        header=header,
        height=int(size[0]),
        width=int(size[1]),
        distortion_model="plumb_bob",
        d=types.float64_array(np.zeros(5)),
        k=types.float64_array(K),
        r=types.float64_array(np.eye(3)),
        p=types.float64_array(P),
    )
