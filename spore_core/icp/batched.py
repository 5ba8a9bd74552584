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

from dataclasses import dataclass

import numpy as np
import open3d.core as o3c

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


def _inv3(M: np.ndarray) -> np.ndarray:
    """(N, 3, 3) -> (N, 3, 3) inverses by the adjugate (the matrices are SPD, far from singular)."""
    a, b, c = M[:, 0, 0], M[:, 0, 1], M[:, 0, 2]
    d, e, f = M[:, 1, 0], M[:, 1, 1], M[:, 1, 2]
    g, h, i = M[:, 2, 0], M[:, 2, 1], M[:, 2, 2]
    A, B, C = e * i - f * h, f * g - d * i, d * h - e * g
    det = a * A + b * B + c * C
    out = np.empty_like(M)
    out[:, 0, 0], out[:, 1, 0], out[:, 2, 0] = A, B, C
    out[:, 0, 1], out[:, 1, 1], out[:, 2, 1] = c * h - b * i, a * i - c * g, b * g - a * h
    out[:, 0, 2], out[:, 1, 2], out[:, 2, 2] = b * f - c * e, c * d - a * f, a * e - b * d
    return out / det[:, None, None]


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
        self.points = (np.concatenate([np.asarray(p, np.float64).reshape(-1, 3) for p in points]) if self.m
                       else np.zeros((0, 3)))
        self.normals = (np.concatenate([np.asarray(n, np.float64).reshape(-1, 3) for n in normals]) if self.m
                        else np.zeros((0, 3)))
        # Open3D's tensor k-NN (nanoflann) over each object's own cloud: exact, and a few times faster here than
        # one scipy tree over all objects (kept apart along a 4th coordinate)
        self.index: list[o3c.nns.NearestNeighborSearch | None] = []
        for o in range(self.m):
            nns = None
            if counts[o] > 0:
                nns = o3c.nns.NearestNeighborSearch(o3c.Tensor(self.points[self.start[o]:self.start[o] + counts[o]]))
                nns.knn_index()
            self.index.append(nns)

    def nearest(self, p_cam: np.ndarray, seg: np.ndarray, max_dist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest target point of each source point's own object (``seg``, sorted) within ``max_dist[seg]`` ->
        (index into :attr:`points`, squared distance); index -1 where there is none."""
        idx = np.full(len(p_cam), -1, dtype=np.int64)
        d2 = np.full(len(p_cam), np.inf)
        if len(seg) == 0:
            return idx, d2
        bounds = np.flatnonzero(np.r_[True, seg[1:] != seg[:-1], True])
        for a, b in zip(bounds[:-1], bounds[1:]):
            o = int(seg[a])
            if self.index[o] is None:
                continue
            j, dd = self.index[o].knn_search(o3c.Tensor(np.ascontiguousarray(p_cam[a:b])), 1)
            j, dd = j.numpy()[:, 0].astype(np.int64), dd.numpy()[:, 0]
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
    """Sum of ``values`` (N, K) per object of the sorted ``seg`` (N,) -> (m, K)."""
    out = np.zeros((m, values.shape[1]))
    if len(seg):
        starts = np.flatnonzero(np.r_[True, seg[1:] != seg[:-1]])
        out[seg[starts]] = np.add.reduceat(values, starts, axis=0)
    return out


def _gauss_newton_step(p: np.ndarray, n_s: np.ndarray, seg: np.ndarray, idx: np.ndarray,
                       targets: SceneTargets, m: int) -> np.ndarray:
    """(M, 4, 4) left updates of one Gauss-Newton step on ``sum d^T (C_s + C_t)^-1 d`` (identity for an object
    without correspondences or with a singular system)."""
    ok = idx >= 0
    p, seg, j = p[ok], seg[ok], idx[ok]
    # C_s + C_t = 2 I + (eps - 1) (n_s n_s^T + n_t n_t^T) (plane_covariances of both normals)
    a, b = n_s[ok], targets.normals[j]
    M = (GICP_EPSILON - 1.0) * (a[:, :, None] * a[:, None, :] + b[:, :, None] * b[:, None, :])
    M[:, [0, 1, 2], [0, 1, 2]] += 2.0
    Minv = _inv3(M)  # (n, 3, 3), symmetric
    d = p - targets.points[j]
    # J = [-S, I], S = skew(p), S^T = -S: J^T Minv J = [[-S Minv S, S Minv], [-Minv S, Minv]],
    # J^T Minv d = [S Minv d, Minv d]
    S = np.zeros((len(p), 3, 3))
    S[:, 0, 1], S[:, 0, 2], S[:, 1, 2] = -p[:, 2], p[:, 1], -p[:, 0]
    S[:, 1, 0], S[:, 2, 0], S[:, 2, 1] = p[:, 2], -p[:, 1], p[:, 0]
    SM = S @ Minv  # (n, 3, 3); Minv S = -(S M)^T
    rows = np.empty((len(p), 6, 6))
    rows[:, :3, :3] = SM @ S.transpose(0, 2, 1)  # S Minv S^T = -S Minv S
    rows[:, :3, 3:] = SM
    rows[:, 3:, :3] = SM.transpose(0, 2, 1)  # (S Minv)^T = Minv S^T = -Minv S
    rows[:, 3:, 3:] = Minv
    Md = np.einsum("nij,nj->ni", Minv, d)
    rhs = np.concatenate([np.cross(p, Md), Md], axis=1)  # S Minv d = p x (Minv d)
    A = _segment_sums(rows.reshape(-1, 36), seg, m).reshape(m, 6, 6)
    b = _segment_sums(rhs, seg, m)
    x = np.zeros((m, 6))
    for o in np.unique(seg):
        try:
            x[o] = -np.linalg.solve(A[o], b[o])
        except np.linalg.LinAlgError:
            x[o] = 0.0
    x[~np.all(np.isfinite(x), axis=1)] = 0.0
    return vector6_to_pose(x)


def batched_gicp(src_obj: list[np.ndarray], src_normals_obj: list[np.ndarray], targets: SceneTargets,
                 poses: np.ndarray, max_dist: np.ndarray, iterations: int) -> StageResult:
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

