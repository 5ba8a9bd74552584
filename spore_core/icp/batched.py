"""Generalized ICP of all objects of a frame at once: one vectorised Gauss-Newton over the stacked clouds.

The same estimator as Open3D's ``registration_generalized_icp`` (Segal et al. 2009, as Open3D implements it), for
M objects together instead of one C++ call per object:

- every point carries a plane-shaped covariance ``C = eps n n^T + (I - n n^T)`` (Open3D's
  ``R_e1->n diag(eps, 1, 1) R^T``, ``eps = 1e-3``), from the target's normals and from 20-nearest-neighbour normals of
  the source (Open3D's ``EstimateNormals(KNN 20)``, which its generalized ICP runs on a cloud without normals);
- correspondences: each source point's nearest target point of the SAME object within that object's threshold
  (Open3D's tensor k-NN index of each target, built once per frame and reused by every stage and iteration);
- one Gauss-Newton step per iteration and object on ``sum d^T (R C_s R^T + C_t)^-1 d``, the 6 x 6 normal
  equations of every object accumulated from the stacked points (the same normal equations as Open3D's whitened
  rows ``W = M^-1/2``, without a matrix square root per point), the update composed on the left with Open3D's
  ``TransformVector6dToMatrix4d`` (rotation Z Y X);
- an object stops when its fitness and inlier RMSE both change by less than 1e-6 (Open3D's default
  ``ICPConvergenceCriteria``); the others go on.

Results agree with Open3D's per-object calls to float round-off (and Open3D's own 2-thread summation order), not
bit for bit: ``tests/test_icp.py`` holds the two to a tolerance.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from spore_core.scene.knn import KnnIndex

#: Open3D's TransformationEstimationForGeneralizedICP default epsilon (covariance along the normal)
GICP_EPSILON = 1e-3
#: Open3D's ICPConvergenceCriteria defaults
RELATIVE_FITNESS = 1e-6
RELATIVE_RMSE = 1e-6


def plane_covariances(normals: np.ndarray, epsilon: float = GICP_EPSILON) -> np.ndarray:
    """(N, 3) unit normals -> (N, 3, 3) covariances ``eps n n^T + (I - n n^T)``: flat along the normal."""
    n = np.asarray(normals, dtype=np.float64)
    nn = n[:, :, None] * n[:, None, :]
    return np.eye(3) + (epsilon - 1.0) * nn


def vector6_to_pose(x: np.ndarray) -> np.ndarray:
    """(M, 6) [rx, ry, rz, tx, ty, tz] -> (M, 4, 4) ``Rz(rz) Ry(ry) Rx(rx)`` with translation (Open3D's
    ``TransformVector6dToMatrix4d``)."""
    cx, cy, cz = np.cos(x[:, 0]), np.cos(x[:, 1]), np.cos(x[:, 2])
    sx, sy, sz = np.sin(x[:, 0]), np.sin(x[:, 1]), np.sin(x[:, 2])
    T = np.zeros((len(x), 4, 4))
    T[:, 0, 0], T[:, 0, 1], T[:, 0, 2] = cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx
    T[:, 1, 0], T[:, 1, 1], T[:, 1, 2] = sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx
    T[:, 2, 0], T[:, 2, 1], T[:, 2, 2] = -sy, cy * sx, cy * cx
    T[:, :3, 3] = x[:, 3:]
    T[:, 3, 3] = 1.0
    return T


class SceneTargets:
    """The observed clouds of M objects (camera frame) with their normals and a nearest-neighbour index each.

    Args:
        points: M arrays (N_i, 3) of observed points, metres; normals: M arrays (N_i, 3) of unit normals.
    """

    def __init__(self, points: list[np.ndarray], normals: list[np.ndarray]) -> None:
        self.m = len(points)
        counts = np.array([len(p) for p in points], dtype=np.int64)
        self.start = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64) if self.m else counts
        self.points = (
            np.concatenate([np.asarray(p, np.float64).reshape(-1, 3) for p in points]) if self.m else np.zeros((0, 3))
        )
        self.normals = (
            np.concatenate([np.asarray(n, np.float64).reshape(-1, 3) for n in normals]) if self.m else np.zeros((0, 3))
        )
        # one k-NN index over each object's own cloud: exact, and a few times faster here than one scipy tree
        # over all objects (kept apart along a 4th coordinate)
        self.index = [KnnIndex(self.points[a : a + c]) if c else None for a, c in zip(self.start, counts)]

    def nearest(self, p_cam: np.ndarray, seg: np.ndarray, max_dist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest target point of each source point's own object (``seg``, sorted) within ``max_dist[seg]`` ->
        (index into :attr:`points`, squared distance); index -1 where there is none."""
        idx = np.full(len(p_cam), -1, dtype=np.int64)
        d2 = np.full(len(p_cam), np.inf)
        if len(seg) == 0:
            return idx, d2
        bounds = np.flatnonzero(np.r_[True, seg[1:] != seg[:-1], True])
        for a, b in itertools.pairwise(bounds):
            o = int(seg[a])
            if self.index[o] is None:
                continue
            j, dd = self.index[o].query(p_cam[a:b], 1)
            j, dd = j[:, 0], dd[:, 0]
            ok = dd <= max_dist[o] ** 2
            idx[a:b] = np.where(ok, j + self.start[o], -1)
            d2[a:b] = np.where(ok, dd, np.inf)
        return idx, d2


@dataclass
class StageResult:
    """Per object after one batched stage: (M, 4, 4) poses, (M,) fitness and inlier RMSE, (M,) iterations run."""

    poses: np.ndarray
    fitness: np.ndarray
    rmse: np.ndarray
    iterations: np.ndarray


def _fitness(seg: np.ndarray, idx: np.ndarray, d2: np.ndarray, n_src: np.ndarray, m: int):
    ok = idx >= 0
    n_ok = np.bincount(seg[ok], minlength=m).astype(np.float64)
    err = np.bincount(seg[ok], weights=d2[ok], minlength=m)
    fitness = n_ok / np.maximum(n_src, 1)
    rmse = np.where(n_ok > 0, np.sqrt(err / np.maximum(n_ok, 1)), 0.0)
    return fitness, rmse


def _segment_sums(values: np.ndarray, seg: np.ndarray, m: int) -> np.ndarray:
    """Sum of ``values`` (K, N) (one row per quantity: contiguous per row, which reduceat runs fastest on) per
    object of the sorted ``seg`` (N,) -> (m, K)."""
    out = np.zeros((m, values.shape[0]))
    if len(seg):
        starts = np.flatnonzero(np.r_[True, seg[1:] != seg[:-1]])
        out[seg[starts]] = np.add.reduceat(values, starts, axis=1).T
    return out


def _normal_equations(
    p: np.ndarray, n_s: np.ndarray, n_t: np.ndarray, d: np.ndarray, seg: np.ndarray, m: int
) -> tuple[np.ndarray, np.ndarray]:
    """The 6 x 6 Gauss-Newton system ``A x = -g`` of every object on ``sum d^T (C_s + C_t)^-1 d``.

    Args:
        p: (n, 3) source points placed in the camera frame; n_s, n_t: (n, 3) unit normals of each point and of its
            corresponding target point (camera frame); d: (n, 3) residuals ``p - target``; seg: (n,) sorted object
            index of each point; m: number of objects.
    Returns:
        A: (m, 6, 6) and g: (m, 6), summed over each object's points (zeros for an object without points).

    Per point, with ``M = C_s + C_t = 2 I + (eps - 1) (n_s n_s^T + n_t n_t^T)`` (:func:`plane_covariances` of
    both normals), ``Mi = M^-1`` (symmetric, by the adjugate), the Jacobian ``J = [-S, I]`` of the left update
    (``S`` = skew(p), ``S^T = -S``): ``J^T Mi J = [[S Mi S^T, S Mi], [Mi S^T, Mi]]`` and ``J^T Mi d = [p x Mi d,
    Mi d]``. The 27 distinct entries (6 of ``S Mi S^T``, 9 of ``S Mi``, 6 of ``Mi``, 6 of the gradient) are
    computed component-wise over all points at once: a few length-n vector operations each, instead of (n, 3, 3)
    matrix products, then summed per object.
    """
    e = GICP_EPSILON - 1.0
    ax, ay, az = np.ascontiguousarray(n_s.T)
    bx, by, bz = np.ascontiguousarray(n_t.T)
    m00, m11, m22 = 2.0 + e * (ax * ax + bx * bx), 2.0 + e * (ay * ay + by * by), 2.0 + e * (az * az + bz * bz)
    m01, m02, m12 = e * (ax * ay + bx * by), e * (ax * az + bx * bz), e * (ay * az + by * bz)
    c00, c01, c02 = m11 * m22 - m12 * m12, m02 * m12 - m01 * m22, m01 * m12 - m02 * m11  # adjugate of M
    c11, c12, c22 = m00 * m22 - m02 * m02, m01 * m02 - m00 * m12, m00 * m11 - m01 * m01
    r = 1.0 / (m00 * c00 + m01 * c01 + m02 * c02)
    i00, i01, i02, i11, i12, i22 = c00 * r, c01 * r, c02 * r, c11 * r, c12 * r, c22 * r  # Mi
    x, y, z = np.ascontiguousarray(p.T)
    # S Mi, with S = [[0, -z, y], [z, 0, -x], [-y, x, 0]]
    s00, s01, s02 = y * i02 - z * i01, y * i12 - z * i11, y * i22 - z * i12
    s10, s11, s12 = z * i00 - x * i02, z * i01 - x * i12, z * i02 - x * i22
    s20, s21, s22 = x * i01 - y * i00, x * i11 - y * i01, x * i12 - y * i02
    # (S Mi) S^T, symmetric: entry (i, j) = row i of S Mi . row j of S
    r00, r01, r02 = y * s02 - z * s01, z * s00 - x * s02, x * s01 - y * s00
    r11, r12, r22 = z * s10 - x * s12, x * s11 - y * s10, x * s21 - y * s20
    dx, dy, dz = np.ascontiguousarray(d.T)
    g3, g4, g5 = i00 * dx + i01 * dy + i02 * dz, i01 * dx + i11 * dy + i12 * dz, i02 * dx + i12 * dy + i22 * dz
    g0, g1, g2 = y * g5 - z * g4, z * g3 - x * g5, x * g4 - y * g3  # p x (Mi d)
    rows = np.array(
        [
            r00,
            r01,
            r02,
            r11,
            r12,
            r22,
            s00,
            s01,
            s02,
            s10,
            s11,
            s12,
            s20,
            s21,
            s22,
            i00,
            i01,
            i02,
            i11,
            i12,
            i22,
            g0,
            g1,
            g2,
            g3,
            g4,
            g5,
        ]
    )  # (27, n)
    sums = _segment_sums(rows, seg, m)  # (m, 27)
    A = np.empty((m, 6, 6))
    for k, (i, j) in enumerate(((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))):
        A[:, i, j] = A[:, j, i] = sums[:, k]
        A[:, 3 + i, 3 + j] = A[:, 3 + j, 3 + i] = sums[:, 15 + k]
    A[:, :3, 3:] = sums[:, 6:15].reshape(m, 3, 3)
    A[:, 3:, :3] = sums[:, 6:15].reshape(m, 3, 3).transpose(0, 2, 1)
    return A, sums[:, 21:27]


def _gauss_newton_step(
    p: np.ndarray, n_s: np.ndarray, seg: np.ndarray, idx: np.ndarray, targets: SceneTargets, m: int
) -> np.ndarray:
    """(M, 4, 4) left updates of one Gauss-Newton step on ``sum d^T (C_s + C_t)^-1 d`` (identity for an object
    without correspondences or with a singular system)."""
    ok = idx >= 0
    p, seg, j = p[ok], seg[ok], idx[ok]
    A, b = _normal_equations(p, n_s[ok], targets.normals[j], p - targets.points[j], seg, m)
    x = np.zeros((m, 6))
    for o in np.unique(seg):
        try:
            x[o] = -np.linalg.solve(A[o], b[o])
        except np.linalg.LinAlgError:
            x[o] = 0.0
    x[~np.all(np.isfinite(x), axis=1)] = 0.0
    return vector6_to_pose(x)


def batched_gicp(
    src_obj: list[np.ndarray],
    src_normals_obj: list[np.ndarray],
    targets: SceneTargets,
    poses: np.ndarray,
    max_dist: np.ndarray,
    iterations: int,
) -> StageResult:
    """One generalized-ICP stage of every object together.

    Args:
        src_obj: M arrays (N_i, 3) of source points in the object frame (metres); src_normals_obj: their unit
            normals (object frame) that give the source covariances.
        targets: the M observed clouds (:class:`SceneTargets`).
        poses: (M, 4, 4) camera-from-object starts; max_dist: (M,) correspondence thresholds, metres.
        iterations: at most this many Gauss-Newton steps per object.
    Returns:
        :class:`StageResult`; an object whose start finds no correspondence keeps its pose with fitness 0.
    """
    m = len(src_obj)
    counts = np.array([len(s) for s in src_obj], dtype=np.int64)
    seg = np.repeat(np.arange(m), counts)
    q = np.concatenate([np.asarray(s, np.float64).reshape(-1, 3) for s in src_obj]) if m else np.zeros((0, 3))
    nq = np.concatenate([np.asarray(n, np.float64).reshape(-1, 3) for n in src_normals_obj]) if m else q.copy()
    T = np.array(poses, dtype=np.float64, copy=True).reshape(m, 4, 4)
    max_dist = np.asarray(max_dist, dtype=np.float64)
    running = counts > 0
    n_iter = np.zeros(m, dtype=np.int64)

    p = np.zeros_like(q)
    n_p = np.zeros_like(nq)
    idx = np.full(len(q), -1, dtype=np.int64)
    d2 = np.full(len(q), np.inf)

    def place_and_match(sel: np.ndarray) -> None:
        """Source points of the objects ``sel`` (mask over points) under T, and their correspondences."""
        R = T[seg[sel], :3, :3]
        p[sel] = np.einsum("nij,nj->ni", R, q[sel]) + T[seg[sel], :3, 3]
        n_p[sel] = np.einsum("nij,nj->ni", R, nq[sel])  # covariances follow their normals: R C R^T
        idx[sel], d2[sel] = targets.nearest(p[sel], seg[sel], max_dist)

    place_and_match(np.ones(len(q), dtype=bool))
    fitness, rmse = _fitness(seg, idx, d2, counts, m)
    for _ in range(iterations):
        if not running.any():
            break
        live = running[seg]
        update = _gauss_newton_step(p[live], n_p[live], seg[live], idx[live], targets, m)
        T[running] = update[running] @ T[running]
        n_iter[running] += 1
        place_and_match(live)
        new_fitness, new_rmse = _fitness(seg, idx, d2, counts, m)
        converged = (np.abs(new_fitness - fitness) < RELATIVE_FITNESS) & (np.abs(new_rmse - rmse) < RELATIVE_RMSE)
        fitness = np.where(running, new_fitness, fitness)
        rmse = np.where(running, new_rmse, rmse)
        running &= ~converged
    return StageResult(poses=T, fitness=fitness, rmse=rmse, iterations=n_iter)
