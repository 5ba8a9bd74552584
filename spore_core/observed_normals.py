"""Surface normals of an observed depth image (for the rendering-based pose score).

As the SporeAgent reference does for YCB-Video: inpaint the depth holes (Navier-Stokes, radius 3), smooth with a
9 x 9 Gaussian of sigma 10 px, take Prewitt derivatives, and cross the two image-space tangents of the
back-projected surface. Computed once per frame and shared by every candidate pose.
"""
from __future__ import annotations

import cv2
import numpy as np

INPAINT_RADIUS = 3
BLUR_KSIZE = 9
BLUR_SIGMA = 10.0
# Prewitt: central difference averaged over 3 rows; /6 makes it a per-pixel derivative
_PREWITT_U = np.array([[-1.0, 0.0, 1.0]] * 3, dtype=np.float32) / 6.0
_PREWITT_V = _PREWITT_U.T.copy()


def smooth_depth(depth: np.ndarray) -> np.ndarray:
    """(H, W) float32: holes (depth <= 0 or non-finite) inpainted, then Gaussian-blurred. Metres."""
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"depth must be (H, W), got {depth.shape}")
    d = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)
    holes = (d <= 0).astype(np.uint8)
    if holes.all():
        return d
    if holes.any():
        d = cv2.inpaint(d, holes, INPAINT_RADIUS, cv2.INPAINT_NS)
    return cv2.GaussianBlur(d, (BLUR_KSIZE, BLUR_KSIZE), BLUR_SIGMA, borderType=cv2.BORDER_REPLICATE)


def observed_normals(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame unit normals (H, W, 3) float32 of a depth image, facing the camera; 0 where undefined.

    Args:
        depth: (H, W) metres, 0 = invalid (those pixels get an inpainted normal, used only if a caller asks).
        K: (3, 3) intrinsics.
    """
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must be (3, 3), got {K.shape}")
    z = smooth_depth(depth)
    H, W = z.shape
    zu = cv2.filter2D(z, cv2.CV_32F, _PREWITT_U, borderType=cv2.BORDER_REPLICATE)
    zv = cv2.filter2D(z, cv2.CV_32F, _PREWITT_V, borderType=cv2.BORDER_REPLICATE)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    u = (np.arange(W, dtype=np.float32) - cx)[None, :]
    v = (np.arange(H, dtype=np.float32) - cy)[:, None]
    # X(u, v) = ((u - cx) z / fx, (v - cy) z / fy, z): tangents dX/du and dX/dv
    tu = np.stack([((u * zu) + z) / fx, v * zu / fy, zu], axis=-1)
    tv = np.stack([u * zv / fx, (v * zv + z) / fy, zv], axis=-1)
    n = np.cross(tu, tv)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    n = np.where(norm > 1e-12, n / np.maximum(norm, 1e-12), 0.0)
    ray = np.stack(np.broadcast_arrays(u / fx, v / fy, np.ones_like(u)), axis=-1)
    n = np.where((np.sum(n * ray, axis=-1, keepdims=True) > 0), -n, n)  # face the camera
    n[z <= 0] = 0.0
    return n.astype(np.float32)
