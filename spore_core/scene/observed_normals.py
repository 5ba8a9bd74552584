"""Surface normals of an observed depth image (for the rendering-based pose score).

As the SporeAgent reference does for YCB-Video: fill the depth holes, smooth with a 9 x 9 Gaussian of sigma
10 px, take Prewitt derivatives, and cross the two image-space tangents of the back-projected surface. The
reference fills the holes by Navier-Stokes inpainting (radius 3); here they are filled with the normalised blur
of the valid depth around them, and holes wider than the blur (the void beyond a table) are kept out of the
final blur by normalising it as well. Against the inpainting, measured 2026-12-19: on a tilted plane with a hole
the normals are as exact 6 px from it and closer next to it (worst 4.0 against 5.1 deg at 4 px); on generated
frames as close to the rendered ground truth (mean 8.8 against 8.7 deg) with the same discrimination
(``bench/plausibility.py``: the ground truth outscores all perturbations for 99.3 % of objects either way), at
17 against 37 ms per frame. Computed once per frame and shared by every candidate pose. Pixels without depth get
no normal (0).
"""
from __future__ import annotations

import cv2
import numpy as np

from spore_core.frame import valid_depth

BLUR_KSIZE = 9
BLUR_SIGMA = 10.0
MIN_WEIGHT = 1e-3  # blurred validity below which a pixel has no valid depth within the blur's reach
_BLOCK_PX = 16384  # pixels per block of the per-pixel normal arithmetic (fits in cache)
# Prewitt: central difference averaged over 3 rows; /6 makes it a per-pixel derivative
_PREWITT_U = np.array([[-1.0, 0.0, 1.0]] * 3, dtype=np.float32) / 6.0
_PREWITT_V = _PREWITT_U.T.copy()


def smooth_depth(depth: np.ndarray) -> np.ndarray:
    """(H, W) float32 metres: holes filled and the depth blurred (see :func:`_smooth_depth`); 0 in the cores of
    holes wider than 16 px."""
    return _smooth_depth(depth)[0]


def _smooth_depth(depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Filled and blurred depth (H, W) float32, and the (H, W) bool mask of the pixels without valid depth.

    Each hole pixel within the blur's reach (4 px) of valid depth is filled with the normalised Gaussian of the
    valid depth (the blur of the depth with holes at 0 over the blur of the validity); the filled depth is then
    blurred, normalised over the pixels that have a value, so a hole's farther core stays out of it (depth 0 where
    no filled pixel is within reach either, 8 px into a hole). A valid pixel's blur thus sees only measured and
    filled depth, never a hole's zeros.
    """
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"depth must be (H, W), got {depth.shape}")
    d = np.where(valid_depth(depth), depth, 0.0).astype(np.float32)
    k = (BLUR_KSIZE, BLUR_KSIZE)
    blur = lambda a: cv2.GaussianBlur(a, k, BLUR_SIGMA, borderType=cv2.BORDER_REPLICATE)  # noqa: E731
    valid = d > 0
    if valid.all():
        return blur(d), ~valid
    # the holes filled with the normalised blur of the valid depth around them, then the filled depth blurred
    # over the pixels that have a value (a linear surface keeps its depth in a hole that is filled evenly)
    den = blur(valid.astype(np.float32))
    reach = den > MIN_WEIGHT
    d = np.where(valid, d, np.where(reach, blur(d) / np.maximum(den, MIN_WEIGHT), 0.0)).astype(np.float32)
    if reach.all():
        return blur(d), ~valid
    den = blur(reach.astype(np.float32))  # d is 0 beyond the reach: the big holes stay out of the blur
    return np.where(den > MIN_WEIGHT, blur(d) / np.maximum(den, MIN_WEIGHT), 0.0).astype(np.float32), ~valid


def observed_normals(
    depth: np.ndarray, K: np.ndarray, window: tuple[int, int, int, int] | None = None
) -> np.ndarray:
    """Camera-frame unit normals (H, W, 3) float32 of a depth image, facing the camera; 0 where undefined.

    Args:
        depth: (H, W) metres, 0 = invalid (those pixels get normal 0).
        K: (3, 3) intrinsics.
        window: (v0, v1, u0, u1) to compute only there (0 outside): the depth beyond a table, say, is one big
            hole nobody scores.
    """
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must be (3, 3), got {K.shape}")
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"depth must be (H, W), got {depth.shape}")
    if window is not None:
        v0, v1, u0, u1 = (int(x) for x in window)
        if not (0 <= v0 <= v1 <= depth.shape[0] and 0 <= u0 <= u1 <= depth.shape[1]):
            raise ValueError(f"window {window} is not inside the image {depth.shape}")
        out = np.zeros(depth.shape + (3,), np.float32)
        if v1 > v0 and u1 > u0:
            Kw = K.copy()
            Kw[0, 2], Kw[1, 2] = K[0, 2] - u0, K[1, 2] - v0  # the crop is a camera with a shifted centre
            out[v0:v1, u0:u1] = observed_normals(depth[v0:v1, u0:u1], Kw)
        return out
    z, undefined = _smooth_depth(depth)
    H, W = z.shape
    zu = cv2.filter2D(z, cv2.CV_32F, _PREWITT_U, borderType=cv2.BORDER_REPLICATE)
    zv = cv2.filter2D(z, cv2.CV_32F, _PREWITT_V, borderType=cv2.BORDER_REPLICATE)
    fx, fy, cx, cy = (np.float32(x) for x in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    u = (np.arange(W, dtype=np.float32) - cx)[None, :] / fx  # ray x / z
    v = (np.arange(H, dtype=np.float32) - cy)[:, None] / fy  # ray y / z
    n = np.empty((H, W, 3), np.float32)
    # Blocks of rows: the per-pixel arithmetic is the same, but a dozen full-image temporaries (1.2 MB each at
    # 640 x 480) cost more in page faults than in arithmetic.
    rows = max(1, _BLOCK_PX // max(W, 1))
    for r0 in range(0, H, rows):
        r1 = min(H, r0 + rows)
        _normals_rows(z[r0:r1], zu[r0:r1], zv[r0:r1], u, v[r0:r1], fx, fy, n[r0:r1])
        n[r0:r1][undefined[r0:r1]] = 0.0
    return n


def _normals_rows(
    z: np.ndarray,
    zu: np.ndarray,
    zv: np.ndarray,
    u: np.ndarray,
    v: np.ndarray,
    fx: np.float32,
    fy: np.float32,
    out: np.ndarray,
) -> None:
    """Unit normals of rows of a depth image into ``out`` (h, W, 3) float32, facing the camera (0 if degenerate).

    Args:
        z: (h, W) smoothed depth, metres; zu, zv: (h, W) its per-pixel derivatives along u and v.
        u: (1, W) and v: (h, 1) ray slopes ``(u - cx) / fx`` and ``(v - cy) / fy`` of the pixels.
        fx, fy: focal lengths, pixels.
    """
    # X(u, v) = (u z, v z, z) per pixel has tangents a = dX/du = (u zu + z/fx, v zu, zu) and
    # b = dX/dv = (u zv, v zv + z/fy, zv); their cross product expands to
    # a x b = z / (fx fy) * (-fx zu, -fy zv, fx u zu + fy v zv + z), and only its direction matters
    # (z > 0 wherever a normal is kept), so the bracket is normalised: a third of the arithmetic of the cross
    # product, and no cancellation between its terms.
    fzu = fx * zu
    fzv = fy * zv
    nz = u * fzu
    nz += v * fzv
    nz += z
    out[..., 0] = -fzu
    out[..., 1] = -fzv
    out[..., 2] = nz
    norm = np.sqrt(fzu * fzu + fzv * fzv + nz * nz)
    # dot with the viewing ray (u, v, 1) is -(fx u zu + fy v zv) + nz = z > 0 wherever z is valid, so the
    # bracket always faces away from the camera there: flip it
    scale = np.where(norm > 0, np.float32(-1.0) / np.maximum(norm, np.float32(1e-30)), np.float32(0.0))
    out *= scale[..., None]
