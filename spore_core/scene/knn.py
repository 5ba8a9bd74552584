"""Exact k nearest neighbours in a fixed point cloud: Open3D's tensor k-NN index (nanoflann).

The one k-NN index of the per-frame paths: the polish's targets (:class:`spore_core.icp.batched.SceneTargets`)
and the plausibility's obstacle samples (:func:`spore_core.scene.surface_distance.scene_contacts`). On this
project's clouds (a few hundred queries into a few thousand points) it answers in about half the time of
scipy's ``cKDTree.query`` with the same neighbours (2026-12-22, 181 queries of a tracked sequence: 0.29 against
0.52 ms each, every distance and index equal).
"""
from __future__ import annotations

import numpy as np
import open3d.core as o3c


class KnnIndex:
    """An index over (N, 3) points (float64, metres; N >= 1), built once and queried many times; queries from
    several threads at once are safe (the index is read only)."""

    def __init__(self, points: np.ndarray) -> None:
        pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
        if len(pts) == 0:
            raise ValueError("a k-NN index needs at least one point")
        self.n = len(pts)
        self._nns = o3c.nns.NearestNeighborSearch(o3c.Tensor(pts))
        self._nns.knn_index()

    def query(self, x: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The ``min(k, n)`` nearest indexed points of each (Q, 3) query point, nearest first -> (Q, k) int64
        indices and (Q, k) squared distances (m^2)."""
        q = np.ascontiguousarray(x, dtype=np.float64).reshape(-1, 3)
        k = min(int(k), self.n)
        if len(q) == 0:
            return np.zeros((0, k), np.int64), np.zeros((0, k))
        idx, d2 = self._nns.knn_search(o3c.Tensor(q), k)
        return idx.numpy().astype(np.int64), d2.numpy().copy()  # copies: the tensors' memory goes with them
