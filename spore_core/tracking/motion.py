"""The scene's motion between two times, from the tracked objects' poses, and a motion scaled in time.

A tracked object's start in the next frame is its last pose moved by the scene's last motion (the camera's when
most objects stand still); a late detection is carried forward by it when its object was not tracked then.
"""

from __future__ import annotations

import numpy as np

from spore_core.geometry import axis_angle_to_matrix, invert_pose, matrix_to_quaternion


def scene_motion(before: np.ndarray, after: np.ndarray) -> int | None:
    """Index of the object whose motion ``after[i] @ inv(before[i])`` best moves every object: the lowest median
    distance, over the N objects, between its origin moved by that motion and where it is ``after`` (metres).

    ``before`` and ``after`` are (N, 4, 4) camera-from-object poses of the same objects at two times; the scene's
    motion is the camera's when most objects stand still. Scored on the objects' origins, so a spurious rotation
    (a can turned about its axis, which its depth cannot show) swings the origins of the others by its angle times
    their distance and loses, and a moved object, an outlier for the median, does not pull it. None for N = 0."""
    if len(before) == 0:
        return None
    M = after @ invert_pose(before)  # (N, 4, 4) candidates
    moved = np.einsum("cij,nj->cni", M[:, :3, :3], before[:, :3, 3]) + M[:, None, :3, 3]  # (C, N, 3)
    return int(np.argmin(np.median(np.linalg.norm(moved - after[None, :, :3, 3], axis=-1), axis=1)))


def scaled_motion(M: np.ndarray, r: float) -> np.ndarray:
    """(4, 4) rigid motion ``M`` (camera frame, left-multiplied) scaled to ``r`` times itself: rotation angle and
    translation times ``r`` (exact for r = 1, first order otherwise; frames come at a steady rate)."""
    if r == 1.0:
        return M
    q = matrix_to_quaternion(M[:3, :3])
    s = np.linalg.norm(q[:3])
    out = np.eye(4)
    if s > 1e-12:
        out[:3, :3] = axis_angle_to_matrix(q[:3] / s, r * 2.0 * np.arctan2(s, q[3]))
    out[:3, 3] = r * M[:3, 3]
    return out
