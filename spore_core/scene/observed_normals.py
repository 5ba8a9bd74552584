"""Surface normals of an observed depth image (for the rendering-based pose score).

As the SporeAgent reference does for YCB-Video: inpaint the depth holes (Navier-Stokes, radius 3), smooth with a
9 x 9 Gaussian of sigma 10 px, take Prewitt derivatives, and cross the two image-space tangents of the
back-projected surface. Computed once per frame and shared by every candidate pose.
"""

from __future__ import annotations

import cv2
import numpy as np

from spore_core.frame import valid_depth

INPAINT_RADIUS = 3
BLUR_KSIZE = 9
BLUR_SIGMA = 10.0
MAX_HOLE_PX = 1500  # larger holes are not surfaces to inpaint but missing background
_BLOCK_PX = 16384  # pixels per block of the per-pixel normal arithmetic (fits in cache)
# Prewitt: central difference averaged over 3 rows; /6 makes it a per-pixel derivative
_PREWITT_U = np.array([[-1.0, 0.0, 1.0]] * 3, dtype=np.float32) / 6.0
_PREWITT_V = _PREWITT_U.T.copy()


def smooth_depth(depth: np.ndarray, max_hole_px: int = MAX_HOLE_PX) -> np.ndarray:
    """(H, W) float32 metres: holes inpainted and the depth blurred (see :func:`_smooth_depth`); 0 in big holes."""
    z, big = _smooth_depth(depth, max_hole_px)
    z[big] = 0.0
    return z


def _smooth_depth(depth: np.ndarray, max_hole_px: int = MAX_HOLE_PX) -> tuple[np.ndarray, np.ndarray]:
    """Inpainted, blurred depth (H, W) float32 and the (H, W) bool mask of big holes.

    Holes of up to ``max_hole_px`` connected pixels (dropouts, edges, specular spots) are inpainted; larger ones
    (the void beyond the table, say) are kept out of the blur by normalising it with the blurred validity, so
    they neither cost inpainting time nor bleed zeros into the depth next to them. Inside a big hole the result
    is that normalised average of the valid depth nearby (a smooth extension the derivatives at its border can
    use), 0 further than the blur reaches.
    """
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"depth must be (H, W), got {depth.shape}")
    d = np.where(valid_depth(depth), depth, 0.0).astype(np.float32)
    holes = (d <= 0).astype(np.uint8)
    big = np.zeros(d.shape, bool)
    if holes.all():
        return d, holes.astype(bool)
    if holes.any():
        n, comp, stats, _ = cv2.connectedComponentsWithStats(holes, connectivity=4)
        large = np.nonzero(stats[:, cv2.CC_STAT_AREA] > max_hole_px)[0]
        large = large[large > 0]  # component 0 is the valid depth
        if len(large):
            lut = np.zeros(n, bool)
            lut[large] = True
            big = lut[comp]  # a table lookup: np.isin sorts the whole label image
        n_small = int(stats[1:, cv2.CC_STAT_AREA].sum() - stats[large, cv2.CC_STAT_AREA].sum())
        if n_small:
            # inpaint needs a reference around a hole; the big holes' zeros are masked out of it as well, so the
            # mask is every hole
            d = cv2.inpaint(d, holes, INPAINT_RADIUS, cv2.INPAINT_NS)
            d[big] = 0.0
    k = (BLUR_KSIZE, BLUR_KSIZE)
    if not big.any():
        return cv2.GaussianBlur(d, k, BLUR_SIGMA, borderType=cv2.BORDER_REPLICATE), big
    w = (~big).astype(np.float32)
    num = cv2.GaussianBlur(d * w, k, BLUR_SIGMA, borderType=cv2.BORDER_REPLICATE)
    den = cv2.GaussianBlur(w, k, BLUR_SIGMA, borderType=cv2.BORDER_REPLICATE)
    return np.where(den > 1e-3, num / np.maximum(den, 1e-3), 0.0).astype(np.float32), big


def observed_normals(depth: np.ndarray, K: np.ndarray, window: tuple[int, int, int, int] | None = None) -> np.ndarray:
    """Camera-frame unit normals (H, W, 3) float32 of a depth image, facing the camera; 0 where undefined.

    Args:
        depth: (H, W) metres, 0 = invalid (those pixels get an inpainted normal, used only if a caller asks).
        K: (3, 3) intrinsics.
        window: (v0, v1, u0, u1) to compute only there (0 outside): inpainting costs grow with the hole area,
            and the depth beyond a table is one big hole nobody scores.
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
    z, big = _smooth_depth(depth)
    H, W = z.shape
    zu = cv2.filter2D(z, cv2.CV_32F, _PREWITT_U, borderType=cv2.BORDER_REPLICATE)
    zv = cv2.filter2D(z, cv2.CV_32F, _PREWITT_V, borderType=cv2.BORDER_REPLICATE)
    fx, fy, cx, cy = (np.float32(x) for x in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    u = (np.arange(W, dtype=np.float32) - cx)[None, :] / fx  # ray x / z
    v = (np.arange(H, dtype=np.float32) - cy)[:, None] / fy  # ray y / z
    n = np.empty((H, W, 3), np.float32)
    undefined = (z <= 0) | big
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
