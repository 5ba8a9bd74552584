"""Exact k nearest neighbours in a fixed point cloud: Open3D's tensor k-NN index (nanoflann).

The polish's targets use it (:class:`spore_core.icp.batched.SceneTargets`): a few times faster there than one scipy
tree over all objects. The plausibility's obstacle samples keep scipy's ``cKDTree``
(:func:`spore_core.scene.surface_distance.scene_contacts`): this index answers their queries in about half the
time in isolation (0.29 against 0.52 ms per query set of a tracked sequence, the same neighbours), but a tracked
frame took 1.01x the time with it in place (2026-12-22, both variants alternated frame by frame over 6 sequences;
a 2026-12-19 trial found 1.07x).
"""

from __future__ import annotations

import numpy as np
import open3d.core as o3c


class KnnIndex:
    """An index over (N, 3) points (float64, metres; N >= 1), built once and queried many times."""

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
