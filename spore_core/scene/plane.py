"""The supporting plane (table) of a scene and the gravity direction it implies.

A plane is a (4,) array ``[nx, ny, nz, d]`` with ``n . x + d = 0`` for camera-frame points x in metres, ``n`` a unit
normal oriented towards the camera, so ``n . x + d`` is the signed height of x above the table and ``d > 0`` (the
camera's own height) for a camera above it. Gravity is ``-n``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from spore_core.frame import backproject_pixels, valid_depth

_CONSENSUS_BLOCK = 512  # points per block of the RANSAC consensus count


@dataclass(frozen=True)
class PlaneFit:
    """A supporting-plane estimate.

    Attributes:
        plane: (4,) ``[nx, ny, nz, d]``, unit normal towards the camera, metres.
        inliers: number of background points within the inlier threshold, among the (at most ``max_points``)
            points the fit used.
        residual_m: RMS point-to-plane distance of the inliers, metres.
        ok: True when the plane is plausible enough to reason about gravity with.
        reason: why ``ok`` is False ("" when ok; "given" for an externally supplied plane).
    """

    plane: np.ndarray
    inliers: int
    residual_m: float
    ok: bool
    reason: str = ""

    @property
    def normal(self) -> np.ndarray:
        """(3,) unit normal towards the camera."""
        return self.plane[:3]

    @property
    def gravity(self) -> np.ndarray:
        """(3,) unit gravity direction in the camera frame (minus the normal)."""
        return -self.plane[:3]

    def height(self, points: np.ndarray) -> np.ndarray:
        """Signed height (..., N) in metres of (..., N, 3) camera-frame points above the plane."""
        return np.asarray(points) @ self.plane[:3] + self.plane[3]


def _orient(n: np.ndarray, d: float) -> tuple[np.ndarray, float]:
    """Normalise and flip so that the normal faces the camera at the origin (d > 0)."""
    norm = float(np.linalg.norm(n))
    n, d = n / norm, d / norm
    return (n, d) if d >= 0 else (-n, -d)


def plane_from_param(normal: np.ndarray, d: float) -> PlaneFit:
    """A :class:`PlaneFit` for a plane known from outside (robot calibration, a ROS message).

    Args:
        normal: (3,) normal (any length, any orientation; normalised and flipped towards the camera).
        d: offset in ``n . x + d = 0`` for the given ``normal``, metres.
    """
    n = np.asarray(normal, dtype=np.float64)
    if n.shape != (3,) or not np.all(np.isfinite(n)):
        raise ValueError(f"plane normal must be a finite (3,) vector, got {np.asarray(normal)!r}")
    if np.linalg.norm(n) < 1e-9:
        raise ValueError("plane normal must be non-zero")
    if not np.isfinite(d):
        raise ValueError(f"plane offset d must be finite, got {d}")
    n, d = _orient(n, float(d))
    if d < 1e-6:
        raise ValueError("the plane passes through the camera centre; no side is 'up'")
    return PlaneFit(plane=np.append(n, d), inliers=0, residual_m=0.0, ok=True, reason="given")


def as_plane_fit(plane: PlaneFit | np.ndarray) -> PlaneFit:
    """Accept a :class:`PlaneFit` or a raw (4,) plane array."""
    if isinstance(plane, PlaneFit):
        return plane
    p = np.asarray(plane, dtype=np.float64)
    if p.shape != (4,):
        raise ValueError(f"plane must be a PlaneFit or a (4,) array, got shape {p.shape}")
    return plane_from_param(p[:3], float(p[3]))


def _ls_plane(pts: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares plane through (N, 3) points: smallest principal axis of the centred cloud."""
    c = pts.mean(axis=0)
    _, _, vt = np.linalg.svd(pts - c, full_matrices=False)
    n = vt[2]
    return _orient(n, -float(n @ c))


def _consensus(pts: np.ndarray, normals: np.ndarray, offsets: np.ndarray, threshold_m: float) -> np.ndarray:
    """(I,) number of the (N, 3) points within ``threshold_m`` of each of the (I,) planes ``normals . x + offsets``.

    Blocks of points keep the (block, I) distance table in cache: the whole (N, I) table (3 MB for 2000 x 200)
    costs page faults that made this several times slower than the arithmetic.
    """
    counts = np.zeros(len(normals), dtype=np.int64)
    for s in range(0, len(pts), _CONSENSUS_BLOCK):
        counts += (np.abs(pts[s : s + _CONSENSUS_BLOCK] @ normals.T + offsets) < threshold_m).sum(axis=0)
    return counts


def fit_plane(
    depth: np.ndarray,
    K: np.ndarray,
    labels: np.ndarray | None = None,
    seed: int | np.random.Generator | None = 0,
    *,
    threshold_m: float = 0.01,
    iterations: int = 200,
    max_points: int = 2000,
    min_inliers: int = 300,
    min_inlier_fraction: float = 0.1,
    max_residual_m: float = 0.0045,
) -> PlaneFit:
    """RANSAC supporting plane on the background points, refined by least squares on its inliers.

    Args:
        depth: (H, W) metres, 0 = invalid.
        K: (3, 3) intrinsics.
        labels: (H, W) object ids, 0 = background; None treats every valid pixel as background.
        seed: int seed or a ``numpy.random.Generator`` (deterministic by default).
        threshold_m: inlier distance, metres.
        iterations: RANSAC hypotheses, all scored at once.
        max_points: background points are subsampled to this many (speed; the consensus is a ratio anyway).
        min_inliers: fewer inliers than this -> ``ok = False``.
        min_inlier_fraction: inliers must be at least this fraction of the subsampled background points, so a
            small patch in a cloud of clutter is not taken for the table.
        max_residual_m: RMS inlier residual above this -> ``ok = False`` (a bent or noisy "plane"); inliers spread
            evenly over the +-threshold band would give threshold / sqrt(3) = 5.8 mm, i.e. no plane at all.

    Returns:
        :class:`PlaneFit`; when ``ok`` is False the plane is the best found (or zeros) and ``reason`` says why.
    """
    depth = np.asarray(depth)
    K = np.asarray(K, dtype=np.float64)
    if depth.ndim != 2:
        raise ValueError(f"depth must be (H, W), got {depth.shape}")
    if K.shape != (3, 3):
        raise ValueError(f"K must be (3, 3), got {K.shape}")
    if labels is not None and np.shape(labels) != depth.shape:
        raise ValueError(f"labels {np.shape(labels)} must match depth {depth.shape}")
    if threshold_m <= 0 or iterations < 1 or max_points < 3:
        raise ValueError("threshold_m must be > 0, iterations >= 1, max_points >= 3")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    empty = np.zeros(4)
    v, u = _background_pixels(depth, labels, max_points)
    if len(v) < max(3, min_inliers):
        return PlaneFit(empty, 0, float("inf"), False, f"only {len(v)} background points")
    if len(v) > max_points:  # subsample pixels before back-projecting: the image has ~300k of them
        keep = rng.choice(len(v), max_points, replace=False)
        v, u = v[keep], u[keep]
    pts = backproject_pixels(u, v, depth[v, u], K)
    hypothesis = _ransac(pts, rng, iterations, threshold_m)
    if hypothesis is None:
        return PlaneFit(empty, 0, float("inf"), False, "degenerate background (collinear points)")
    n, d = _refine(pts, *hypothesis, threshold_m)
    res = pts @ n + d
    inl = np.abs(res) < threshold_m
    n_inl = int(inl.sum())
    residual = float(np.sqrt(np.mean(res[inl] ** 2))) if n_inl else float("inf")
    n, d = _orient(n, d)
    reason = _rejection(n_inl, len(pts), residual, min_inliers, min_inlier_fraction, max_residual_m)
    return PlaneFit(np.append(n, d), n_inl, residual, not reason, reason)


def _rejection(
    n_inl: int, n_pts: int, residual: float, min_inliers: int, min_inlier_fraction: float, max_residual_m: float
) -> str:
    """Why a fit of ``n_inl`` inliers among ``n_pts`` points with RMS ``residual`` (metres) is not a plane to reason
    about gravity with ("" when it is; the limits as in :func:`fit_plane`)."""
    if n_inl < min_inliers:
        return f"too few inliers ({n_inl} < {min_inliers})"
    if n_inl < min_inlier_fraction * n_pts:
        return f"inliers are {n_inl / n_pts:.0%} of the background"
    if residual > max_residual_m:
        return f"residual {residual * 1000:.1f} mm > {max_residual_m * 1000:.1f} mm"
    return ""


def _background_pixels(depth: np.ndarray, labels: np.ndarray | None, max_points: int) -> tuple[np.ndarray, np.ndarray]:
    """(n,) rows and (n,) columns of the valid background pixels of a regular grid over the (H, W) ``depth``:
    enough candidates for :func:`fit_plane`'s subsample of ``max_points`` at a fraction of the mask cost."""
    step = max(1, int(np.sqrt(depth.size / (8.0 * max_points))))
    d_grid = depth[::step, ::step]
    valid = valid_depth(d_grid)
    if labels is not None:
        valid &= np.asarray(labels)[::step, ::step] == 0
    v, u = np.nonzero(valid)
    return v * step, u * step


def _ransac(
    pts: np.ndarray, rng: np.random.Generator, iterations: int, threshold_m: float
) -> tuple[np.ndarray, float] | None:
    """The best of ``iterations`` 3-point plane hypotheses through (N, 3) points by consensus, all scored at once:
    (I, 3) triples -> (I, 3) normals -> inlier counts. Returns its unit normal and offset (metres), or None when
    every triple is collinear."""
    tri = pts[rng.integers(0, len(pts), size=(iterations, 3))]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norms = np.linalg.norm(normals, axis=1)
    good = norms > 1e-9
    if not np.any(good):
        return None
    normals = normals[good] / norms[good, None]
    offsets = -np.einsum("ij,ij->i", normals, tri[good, 0])
    counts = _consensus(pts, normals, offsets, threshold_m)
    best = int(np.argmax(counts))
    return normals[best], float(offsets[best])


def _refine(pts: np.ndarray, n: np.ndarray, d: float, threshold_m: float) -> tuple[np.ndarray, float]:
    """Two least-squares refinements of the plane ``n . x + d`` on its inliers among (N, 3) points: the first
    pulls the 3-point hypothesis onto the consensus, the second re-collects."""
    for _ in range(2):
        inl = np.abs(pts @ n + d) < threshold_m
        if inl.sum() < 3:
            break
        n, d = _ls_plane(pts[inl])
    return n, d


def plane_basis(plane: np.ndarray) -> np.ndarray:
    """(2, 3) orthonormal in-plane axes (rows) of a (4,) plane, for 2-D coordinates in the plane frame."""
    n = np.asarray(plane, dtype=np.float64)[:3]
    n = n / np.linalg.norm(n)
    a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(n, a)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(n, x)])
