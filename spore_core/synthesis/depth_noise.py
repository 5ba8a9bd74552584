"""Kinect / RealSense-like corruption of a rendered depth image.

Applied in this order (each step can be disabled through :class:`DepthNoiseConfig`):
1. missing pixels at depth discontinuities (both sides of a jump, dilated by one pixel, dropped with a
   probability) and at grazing angles (surface normal almost perpendicular to the viewing ray);
2. random small holes (elliptic blobs of a few pixels: specular / dark spots);
3. axial Gaussian noise, sigma growing quadratically with distance, ``sigma(z) = 0.0012 + 0.0019 (z - 0.4)^2``
   metres (Nguyen et al. 2012, Kinect v1), correlated over small pixel blocks as structured-light sensors are;
4. quantisation to ``quantization_m`` (1 mm by default; a 16-bit PNG step is ``depth_scale`` mm).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class DepthNoiseConfig:
    """Parameters of :func:`add_depth_noise` (metres, pixels, probabilities)."""

    sigma_base_m: float = 0.0012  #: axial sigma at ``sigma_z0_m``
    sigma_quad: float = 0.0019  #: quadratic growth of sigma, metres per metre^2
    sigma_z0_m: float = 0.4  #: distance of the smallest noise
    block_px: int = 1  #: noise is drawn per block of this many pixels (1 = independent per pixel)
    quantization_m: float = 0.001  #: rounding step of the output, 0 = none
    edge_jump_m: float = 0.02  #: a neighbour farther than this (times z) marks a discontinuity
    edge_drop_prob: float = 0.6  #: probability to drop a discontinuity pixel
    grazing_cos: float = 0.2  #: drop when |cos(normal, ray)| is below this ...
    grazing_drop_prob: float = 0.8  #: ... with this probability
    holes_per_mpx: float = 40.0  #: expected number of random holes per million pixels
    hole_radius_px: tuple[int, int] = (1, 4)  #: range of the holes' semi-axes


def kinect_axial_sigma(z: np.ndarray, config: DepthNoiseConfig = DepthNoiseConfig()) -> np.ndarray:
    """Axial noise standard deviation (metres) at depth ``z`` (metres), same shape as ``z``."""
    z = np.asarray(z, dtype=np.float64)
    return config.sigma_base_m + config.sigma_quad * (z - config.sigma_z0_m) ** 2


def quantize(depth: np.ndarray, step_m: float) -> np.ndarray:
    """Round depth (metres) to multiples of ``step_m``; 0 (invalid) stays 0. Returns float32."""
    if step_m <= 0:
        return np.asarray(depth, dtype=np.float32)
    return (np.round(np.asarray(depth, dtype=np.float64) / step_m) * step_m).astype(np.float32)


def discontinuity_mask(depth: np.ndarray, jump_m: float) -> np.ndarray:
    """(H, W) bool: valid pixels with a 4-neighbour (valid or not) differing by more than ``jump_m * z``."""
    d = np.asarray(depth, dtype=np.float64)
    valid = d > 0
    pad = np.pad(d, 1, mode="edge")
    thresh = jump_m * np.maximum(d, 0.1)
    edge = np.zeros(d.shape, bool)
    for dv, du in ((0, 1), (2, 1), (1, 0), (1, 2)):
        nb = pad[dv : dv + d.shape[0], du : du + d.shape[1]]
        edge |= np.abs(nb - d) > thresh
    return edge & valid


def add_depth_noise(
    depth: np.ndarray,
    rng: np.random.Generator,
    normals: np.ndarray | None = None,
    K: np.ndarray | None = None,
    config: DepthNoiseConfig = DepthNoiseConfig(),
) -> np.ndarray:
    """Corrupt a clean depth image.

    Args:
        depth: (H, W) clean depth in metres, 0 = no measurement.
        rng: the only source of randomness.
        normals: (H, W, 3) camera-frame unit normals (for grazing-angle dropout), or None to skip that step.
        K: (3, 3) intrinsics (needed with ``normals``, for the viewing rays).
        config: noise parameters.
    Returns:
        (H, W) float32 noisy depth in metres, 0 where missing.
    """
    depth = np.asarray(depth, dtype=np.float32)
    if depth.ndim != 2:
        raise ValueError(f"depth must be (H, W), got {depth.shape}")
    H, W = depth.shape
    if normals is not None:
        if normals.shape != (H, W, 3):
            raise ValueError(f"normals must be (H, W, 3) = {(H, W, 3)}, got {normals.shape}")
        if K is None or np.shape(K) != (3, 3):
            raise ValueError("K (3, 3) is required with normals")
    valid = depth > 0
    drop = np.zeros((H, W), bool)
    if config.edge_drop_prob > 0:
        edge = discontinuity_mask(depth, config.edge_jump_m)
        edge = cv2.dilate(edge.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        drop |= edge & (rng.random((H, W)) < config.edge_drop_prob)
    if normals is not None and config.grazing_drop_prob > 0:
        u = (np.arange(W) - K[0, 2]) / K[0, 0]
        v = (np.arange(H) - K[1, 2]) / K[1, 1]
        rays = np.stack(np.broadcast_arrays(u[None, :], v[:, None], np.ones((1, 1))), axis=-1)
        cos = np.abs(np.einsum("hwi,hwi->hw", normals, rays)) / np.linalg.norm(rays, axis=-1)
        drop |= valid & (cos < config.grazing_cos) & (rng.random((H, W)) < config.grazing_drop_prob)
    n_holes = rng.poisson(config.holes_per_mpx * H * W / 1e6)
    if n_holes > 0:
        holes = np.zeros((H, W), np.uint8)
        lo, hi = config.hole_radius_px
        for cu, cv_, a, b, ang in zip(
            rng.integers(0, W, n_holes),
            rng.integers(0, H, n_holes),
            rng.integers(lo, hi + 1, n_holes),
            rng.integers(lo, hi + 1, n_holes),
            rng.uniform(0, 180, n_holes),
        ):
            cv2.ellipse(holes, (int(cu), int(cv_)), (int(a), int(b)), float(ang), 0.0, 360.0, 1, -1)
        drop |= holes.astype(bool)
    z = depth.astype(np.float64)
    bs = max(int(config.block_px), 1)
    eps = rng.standard_normal(((H + bs - 1) // bs, (W + bs - 1) // bs))
    if bs > 1:
        eps = np.repeat(np.repeat(eps, bs, axis=0), bs, axis=1)[:H, :W]
    noisy = z + kinect_axial_sigma(z, config) * eps
    out = np.where(valid & ~drop & (noisy > 0), noisy, 0.0)
    return quantize(out, config.quantization_m)
