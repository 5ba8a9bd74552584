"""What every dataset reader does with the poses it reads, and the estimates it keeps from a results file.

Rotations in files are rotations only to the precision they were written with: real YCB-Video ``meta.mat`` files
are orthonormal to about 1e-6, BOP results CSVs print R with 6 to 9 decimals, and a quaternion is unit to its
float precision. Each reader projects them onto SO(3) once, at reading (:func:`rotations_from_file`, SVD,
det +1), so that everything downstream (bags, whose poses are quaternions, and their read-back check) holds
exact rotations; how far a file's rotation was from the projected one is its *deviation*, kept so that a
conversion can report the largest, and one above :data:`MAX_ROTATION_DEVIATION` is an error naming the file,
the row or image and the object (such a matrix is not an imprecise rotation but something else).

A detector's results file is checked row by row instead (:meth:`Estimates.offer_read`): a row with a non-finite
score or pose, a matrix that is no rotation or a translation beyond :data:`MAX_TRANSLATION_M` is dropped and
counted (``Estimates.rejected``, the first one named), and the reader warns once per file
(:func:`warn_rejected`); a results CSV is read as a stream of bounded lines, at most :data:`MAX_RESULTS_ROWS`
rows (:func:`results_csv_rows`).
"""

from __future__ import annotations

import csv
import logging
import math
import os
from collections.abc import Callable, Collection, Iterator
from dataclasses import dataclass, field
from typing import IO

import numpy as np

from spore_core.geometry import make_pose, project_to_so3
from spore_core.text import bounded, short_repr

#: largest deviation ``max |R_proj - R|`` (or ``| |q| - 1 |`` for a quaternion) accepted from a file
MAX_ROTATION_DEVIATION = 1e-3
#: farthest translation accepted from a file, metres: no depth camera sees an object beyond it, and a value past it
#: is a unit error or garbage (1e300 mm), not a pose
MAX_TRANSLATION_M = 100.0
#: most data rows read from one results CSV: a BOP test split holds some 10^4 images with a few dozen instances
#: each; a longer file is an error naming the line, so that a runaway file cannot fill memory
MAX_RESULTS_ROWS = 300_000
#: longest line of a results CSV, characters (a row is about 200; a field this long is no number)
MAX_RESULTS_LINE_CHARS = 4096

log = logging.getLogger("spore_core.datasets")


def _deviation_problem(deviation: float) -> str | None:
    if deviation <= MAX_ROTATION_DEVIATION:
        return None
    return (
        f"not a rotation (deviation {deviation:.3g} from the nearest one, more than {MAX_ROTATION_DEVIATION:g}; "
        "rotations are projected onto SO(3) only up to that)"
    )


def _translation_problem(t_m: np.ndarray) -> str | None:
    if not np.all(np.isfinite(t_m)):
        return "translation has non-finite entries"
    far = float(np.abs(t_m).max(initial=0.0))  # not the norm: 1e300 squared overflows
    if far > MAX_TRANSLATION_M:
        return f"translation {far:.3g} m along an axis is beyond {MAX_TRANSLATION_M:g} m (a unit error, or no pose)"
    return None


def check_deviation(deviation: float, where: str, error: type[Exception]) -> float:
    """``deviation`` when it is at most :data:`MAX_ROTATION_DEVIATION`, else raise ``error`` naming ``where``."""
    problem = _deviation_problem(deviation)
    if problem is not None:
        raise error(f"{where}: {problem}")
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
    problem = _translation_problem(t_m)
    if problem is not None:
        raise error(f"{where}: {problem}")
    return make_pose(R_proj, t_m), dev


def estimate_from_file(
    score: float, R: np.ndarray, t_m: np.ndarray, deviation: float = 0.0
) -> tuple[np.ndarray | None, float, str | None]:
    """One row of a results file checked: ``(T (4, 4) with R projected onto SO(3), its deviation, None)``, or
    ``(None, 0.0, what is wrong)`` for a non-finite score or pose, a matrix further than
    :data:`MAX_ROTATION_DEVIATION` from a rotation (``deviation``: one found before, e.g. a quaternion's norm) or
    a translation (metres) beyond :data:`MAX_TRANSLATION_M`."""
    R = np.asarray(R, dtype=np.float64).reshape(3, 3)
    t_m = np.asarray(t_m, dtype=np.float64).reshape(3)
    if not math.isfinite(score):
        return None, 0.0, f"non-finite score {score}"
    if not np.all(np.isfinite(R)):
        return None, 0.0, "rotation has non-finite entries"
    problem = _translation_problem(t_m)
    if problem is not None:
        return None, 0.0, problem
    (R_proj,), dev = project_to_so3(R[None])
    dev = max(float(dev[0]), float(deviation))
    problem = _deviation_problem(dev)
    if problem is not None:
        return None, 0.0, problem
    return make_pose(R_proj, t_m), dev, None


def warn_rejected(source: str, rejected: int, first: str) -> None:
    """The one warning of a results file some of whose rows were dropped (:meth:`Estimates.offer_read`)."""
    if rejected:
        log.warning(
            "%s: %d results row(s) dropped (non-finite score or pose, no rotation, or a translation beyond %g m); "
            "the first: %s",
            bounded(source, 200),
            rejected,
            MAX_TRANSLATION_M,
            bounded(first),
        )


def _bounded_lines(fh: IO[str], path: str, error: type[Exception], max_chars: int) -> Iterator[str]:
    """The lines of ``fh``, each read with at most ``max_chars`` characters: a longer line (or one that is not
    UTF-8) raises ``error`` naming the file and line."""
    n = 0
    while True:
        n += 1
        try:
            line = fh.readline(max_chars + 1)
        except UnicodeDecodeError as err:
            raise error(f"{path}:{n}: not UTF-8 text ({err.reason})") from err
        if not line:
            return
        if len(line) > max_chars and not line.endswith("\n"):
            raise error(f"{path}:{n}: line longer than {max_chars} characters (not a results row)")
        yield line


def results_csv_rows(
    path: str | os.PathLike,
    need: Collection[str],
    error: type[Exception],
    max_rows: int = MAX_RESULTS_ROWS,
    max_line_chars: int = MAX_RESULTS_LINE_CHARS,
) -> Iterator[tuple[int, dict[str, str]]]:
    """Stream a results CSV: ``(line number, row)`` of each data row, the header holding the columns ``need``.

    Lines are read one at a time, each at most ``max_line_chars`` long, and at most ``max_rows`` data rows; a
    longer line or file, a header without ``need``, text that is not UTF-8 or a CSV error raises ``error`` with
    one line naming the file and the line.
    """
    with open(path, newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(_bounded_lines(fh, str(path), error, max_line_chars))
        try:
            fields = reader.fieldnames
            if fields is None or not set(need) <= set(fields):
                raise error(f"{path}: header must contain {sorted(need)}, got {short_repr(fields)}")
            for k, row in enumerate(reader):
                if k >= max_rows:
                    raise error(
                        f"{path}:{reader.line_num}: more than {max_rows} results rows (the most read from one file; "
                        "split it, e.g. by scene)"
                    )
                yield reader.line_num, row
        except csv.Error as err:
            raise error(f"{path}:{reader.line_num}: not a CSV row ({bounded(err, 120)})") from err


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
        rejected: rows dropped by :meth:`offer_read` (non-finite, no rotation, too far); first_rejected: the
            first of them with its problem ("" when none).
    """

    source: str = ""
    min_score: float | None = None
    poses: dict[int, np.ndarray] = field(default_factory=dict)
    scores: dict[int, float] = field(default_factory=dict)
    deviation: float = 0.0
    below_min_score: int = 0
    duplicates: int = 0
    rejected: int = 0
    first_rejected: str = ""

    def offer_read(
        self, obj_id: int, score: float, R: np.ndarray, t_m: np.ndarray, where: str, deviation: float = 0.0
    ) -> str | None:
        """One instance as the file gives it (R (3, 3), t metres; ``where`` names the row): checked and projected
        (:func:`estimate_from_file`) and offered; a bad one is counted in ``rejected`` instead, and its problem
        (``"<where>: <problem>"``) returned."""
        T, dev, problem = estimate_from_file(score, R, t_m, deviation)
        if T is None:
            self.rejected += 1
            self.first_rejected = self.first_rejected or f"{where}: {problem}"
            return f"{where}: {problem}"
        self.offer(obj_id, score, T, dev)
        return None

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
