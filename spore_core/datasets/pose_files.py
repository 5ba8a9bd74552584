"""What every dataset reader does with the poses it reads, and the estimates it keeps from a results file.

Rotations in files are rotations only to the precision they were written with: real YCB-Video ``meta.mat`` files
are orthonormal to about 1e-6, BOP results CSVs print R with 6 to 9 decimals, and a quaternion is unit to its
float precision. Each reader projects them onto SO(3) once, at reading (:func:`rotations_from_file`, SVD,
det +1), so that everything downstream (bags, whose poses are quaternions, and their read-back check) holds
exact rotations; how far a file's rotation was from the projected one is its *deviation*, kept so that a
conversion can report the largest, and one above :data:`MAX_ROTATION_DEVIATION` is an error naming the file,
the row or image and the object (such a matrix is not an imprecise rotation but something else).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from spore_core.geometry import make_pose, project_to_so3

#: largest deviation ``max |R_proj - R|`` (or ``| |q| - 1 |`` for a quaternion) accepted from a file
MAX_ROTATION_DEVIATION = 1e-3


def check_deviation(deviation: float, where: str, error: type[Exception]) -> float:
    """``deviation`` when it is at most :data:`MAX_ROTATION_DEVIATION`, else raise ``error`` naming ``where``."""
    if not deviation <= MAX_ROTATION_DEVIATION:
        raise error(
            f"{where}: not a rotation (deviation {deviation:.3g} from the nearest one, more than "
            f"{MAX_ROTATION_DEVIATION:g}; rotations are projected onto SO(3) only up to that)"
        )
    return float(deviation)


def rotations_from_file(R: np.ndarray, where: Callable[[int], str], error: type[Exception]) -> tuple[np.ndarray, float]:
    """Project rotations read from a file onto SO(3).

    Args:
        R: (N, 3, 3) matrices as read (e.g. ``R_cam_obj`` of N objects).
        where: k -> how an error names rotation k ("<file>: object 5 (poses[:, :, 2])").
        error: the exception a deviation above :data:`MAX_ROTATION_DEVIATION` or a non-finite entry raises.
    Returns:
        ``(R_proj (N, 3, 3) float64, largest deviation (0.0 for N = 0))``.
    """
    R = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
    for k in np.nonzero(~np.isfinite(R).all(axis=(1, 2)))[0]:
        raise error(f"{where(int(k))}: rotation has non-finite entries")
    if len(R) == 0:
        return R, 0.0
    R_proj, dev = project_to_so3(R)
    for k in range(len(R)):
        check_deviation(float(dev[k]), where(k), error)
    return R_proj, float(dev.max())


def pose_from_file(R: np.ndarray, t_m: np.ndarray, where: str, error: type[Exception]) -> tuple[np.ndarray, float]:
    """One pose read from a file: ``(T (4, 4) with R projected onto SO(3), t in metres as given; deviation)``."""
    (R_proj,), dev = rotations_from_file(np.asarray(R)[None], lambda _: where, error)
    t_m = np.asarray(t_m, dtype=np.float64)
    if not np.all(np.isfinite(t_m)):
        raise error(f"{where}: translation has non-finite entries")
    return make_pose(R_proj, t_m), dev


@dataclass
class Estimates:
    """Pose estimates of one image from a detector's results file, at most one per object.

    Results files hold several instances of an object (low-score false positives among them) and miss others;
    :meth:`offer` keeps, per object, the highest-scoring instance whose score is at least ``min_score`` (the
    first of equal scores).

    Attributes:
        source: the file they come from (for messages).
        min_score: instances scoring below it are ignored (None: none is).
        poses: object id -> (4, 4) ``T_cam_obj`` (metres, rotation projected onto SO(3)) of the kept instance.
        scores: object id -> the kept instance's score.
        deviation: largest rotation deviation of the instances read (kept or not).
        below_min_score: instances ignored for their score.
        duplicates: instances that lost to a higher-scoring one of the same object.
    """

    source: str = ""
    min_score: float | None = None
    poses: dict[int, np.ndarray] = field(default_factory=dict)
    scores: dict[int, float] = field(default_factory=dict)
    deviation: float = 0.0
    below_min_score: int = 0
    duplicates: int = 0

    def offer(self, obj_id: int, score: float, T: np.ndarray, deviation: float = 0.0) -> None:
        """One instance read from the file (its pose already projected, with its ``deviation``)."""
        self.deviation = max(self.deviation, float(deviation))
        if self.min_score is not None and score < self.min_score:
            self.below_min_score += 1
            return
        if obj_id in self.scores:
            self.duplicates += 1
            if score <= self.scores[obj_id]:
                return
        self.poses[obj_id], self.scores[obj_id] = T, float(score)
