"""Supporting-plane RANSAC on synthetic noisy depth with clutter, and the externally given plane."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from spore_core.frame import YCBV_K, YCBV_SIZE
from spore_core.geometry import axis_angle_to_matrix
from spore_core.scene.plane import PlaneFit, as_plane_fit, fit_plane, plane_basis, plane_from_param


def _plane_depth(n: np.ndarray, d: float, K: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Depth of the infinite plane n.x + d = 0 along each pixel ray (0 where the ray misses it)."""
    H, W = size
    uu, vv = np.meshgrid(np.arange(W), np.arange(H))
    rays = np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones_like(uu, dtype=float)], -1)
    with np.errstate(divide="ignore"):
        z = -d / (rays @ n)
    return np.where(np.isfinite(z) & (z > 0), z, 0.0)


def _table_scene(pitch_deg: float, height: float, cover: float, noise: float, seed: int):
    """A tilted table, `cover` of the image replaced by labelled clutter blobs in front of it, Gaussian noise."""
    rng = np.random.default_rng(seed)
    n = axis_angle_to_matrix(np.array([1.0, 0.0, 0.0]), np.deg2rad(pitch_deg)) @ np.array([0.0, 0.0, -1.0])
    n = n / np.linalg.norm(n)
    depth = _plane_depth(n, height, YCBV_K, YCBV_SIZE)
    H, W = YCBV_SIZE
    labels = np.zeros((H, W), np.int64)
    # clutter: random rectangles until `cover` of the pixels are objects, each a slanted surface 3-25 cm closer
    uu, _vv = np.meshgrid(np.arange(W), np.arange(H))
    obj = 1
    while (labels > 0).mean() < cover:
        h, w = rng.integers(40, 160, size=2)
        v0, u0 = rng.integers(0, H - h), rng.integers(0, W - w)
        sl = (slice(v0, v0 + h), slice(u0, u0 + w))
        lift = rng.uniform(0.03, 0.25) + rng.uniform(-1e-3, 1e-3) * (uu[sl] - u0)
        depth[sl] = np.maximum(depth[sl] - lift, 0.05)
        labels[sl] = obj
        obj += 1
    depth = depth + rng.normal(0.0, noise, depth.shape)
    depth[rng.random(depth.shape) < 0.05] = 0.0  # dropouts
    return depth.astype(np.float32), labels, n, height


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))


@settings(max_examples=8, deadline=None)
@given(
    pitch=st.floats(20.0, 70.0),
    height=st.floats(0.4, 1.2),
    seed=st.integers(0, 10_000),
)
def test_finds_table_with_60_percent_clutter(pitch: float, height: float, seed: int) -> None:
    depth, labels, n, d = _table_scene(pitch, height, cover=0.6, noise=0.003, seed=seed)
    assert (labels > 0).mean() >= 0.6
    fit = fit_plane(depth, YCBV_K, labels, seed=seed)
    assert fit.ok, fit.reason
    assert _angle_deg(fit.normal, n) < 1.0
    assert abs(fit.plane[3] - d) < 0.005
    assert fit.plane[3] > 0  # oriented towards the camera
    assert 0.0 < fit.residual_m < 0.006
    assert fit.gravity @ n < -0.99


def test_clutter_without_labels_still_prefers_the_table() -> None:
    # 40 % table, 60 % clutter made of many small separate surfaces: the table is still the largest consensus
    depth, _labels, n, _d = _table_scene(45.0, 0.8, cover=0.6, noise=0.002, seed=3)
    fit = fit_plane(depth, YCBV_K, None, seed=1)
    assert _angle_deg(fit.normal, n) < 1.0


def test_no_plane_is_reported_not_guessed() -> None:
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 1.5, YCBV_SIZE).astype(np.float32)  # a cloud, no surface
    fit = fit_plane(depth, YCBV_K, np.zeros(YCBV_SIZE, np.int64), seed=0)
    assert not fit.ok and fit.reason
    # everything labelled as objects: no background at all
    fit = fit_plane(depth, YCBV_K, np.ones(YCBV_SIZE, np.int64))
    assert not fit.ok and "background" in fit.reason


def test_too_noisy_plane_is_rejected() -> None:
    depth, labels, _, _ = _table_scene(45.0, 0.8, cover=0.0, noise=0.02, seed=0)
    fit = fit_plane(depth, YCBV_K, labels, seed=0)
    assert not fit.ok


def test_deterministic_for_a_seed() -> None:
    depth, labels, _, _ = _table_scene(40.0, 0.9, cover=0.5, noise=0.003, seed=5)
    a = fit_plane(depth, YCBV_K, labels, seed=7)
    b = fit_plane(depth, YCBV_K, labels, seed=7)
    np.testing.assert_array_equal(a.plane, b.plane)


@given(
    n=st.tuples(*[st.floats(-1, 1)] * 3).filter(lambda v: np.linalg.norm(v) > 0.1),
    d=st.floats(0.05, 3.0),
    flip=st.booleans(),
)
def test_plane_from_param_orients_towards_camera(n: tuple[float, float, float], d: float, flip: bool) -> None:
    sign = -1.0 if flip else 1.0
    fit = plane_from_param(sign * np.array(n) * 2.5, sign * d * 2.5 * np.linalg.norm(n))
    assert fit.ok and fit.reason == "given"
    assert np.isclose(np.linalg.norm(fit.normal), 1.0)
    assert fit.plane[3] > 0
    # same geometric plane: the foot of the camera's perpendicular is on it
    foot = -fit.plane[3] * fit.normal
    assert abs(fit.height(foot[None])[0]) < 1e-9
    assert np.allclose(as_plane_fit(fit.plane).plane, fit.plane)
    B = plane_basis(fit.plane)
    assert np.allclose(B @ B.T, np.eye(2)) and np.allclose(B @ fit.normal, 0.0)


@pytest.mark.parametrize(
    "normal, d",
    [
        ((0.0, 0.0, 0.0), 1.0),
        ((0.0, 1.0), 1.0),
        ((np.nan, 0.0, 1.0), 1.0),
        ((0.0, 0.0, 1.0), np.inf),
        ((0.0, 0.0, 1.0), 0.0),
    ],
)
def test_plane_from_param_rejects_bad_input(normal, d) -> None:
    with pytest.raises(ValueError):
        plane_from_param(np.array(normal), d)


def test_fit_plane_rejects_bad_shapes() -> None:
    with pytest.raises(ValueError, match="depth"):
        fit_plane(np.zeros(10), YCBV_K)
    with pytest.raises(ValueError, match="K"):
        fit_plane(np.zeros((4, 4)), np.eye(2))
    with pytest.raises(ValueError, match="labels"):
        fit_plane(np.zeros((4, 4)), YCBV_K, np.zeros((3, 3)))
    with pytest.raises(ValueError, match="PlaneFit"):
        as_plane_fit(np.zeros(3))
    assert isinstance(as_plane_fit(np.array([0.0, 0.0, -1.0, 1.0])), PlaneFit)


@settings(max_examples=25, deadline=None)
@given(st.integers(1, 1500), st.integers(1, 40), st.integers(0, 2**31 - 1))
def test_blocked_consensus_counts_like_the_whole_distance_table(n_pts: int, n_planes: int, seed: int) -> None:
    from spore_core.scene.plane import _consensus

    rng = np.random.default_rng(seed)
    pts = rng.normal(scale=0.05, size=(n_pts, 3))
    normals = rng.normal(size=(n_planes, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    offsets = rng.normal(scale=0.02, size=n_planes)
    ref = (np.abs(pts @ normals.T + offsets) < 0.01).sum(axis=0)
    np.testing.assert_array_equal(_consensus(pts, normals, offsets, 0.01), ref)
