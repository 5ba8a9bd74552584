"""The interface every refinement backend (init pass-through, ICP, the learned SporeAgent policy) implements.

The ROS node, the bag replay, the benchmark and the evaluation all call a backend through :class:`Refiner`,
so that a backend can be swapped by a parameter (``refiner.backend: spore | icp``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from spore_core.frame import Frame
from spore_core.objects.registry import ObjectRegistry


@dataclass
class RefineResult:
    """What a backend returns for one frame; arrays follow ``frame.object_ids`` order.

    Attributes:
        poses: (M, 4, 4) refined camera-from-object poses, metres.
        chosen_iteration: (M,) int iteration whose pose was returned (0 = the initial pose).
        scores: (M,) rendering-based score of the returned pose in [0, 1], or None when not scored.
        iteration_scores: (T+1, M) score per iteration (row 0 = initial pose), or None.
        plausibility: per-object plausibility records (``spore_core.assessment.plausibility.ObjectPlausibility``)
            of the returned poses, or None when not evaluated.
        refined_mask: (M,) bool, False for objects passed through unrefined (e.g. too few observed points).
        notes: (M,) str, why an object was passed through ("" when refined).
        timings_ms: stage -> milliseconds for this frame.
        plane: (4,) camera-frame supporting plane ``[n, d]`` (n . p_cam + d = 0, n up, metres) the backend used,
            or None.
        hypothesis: (M,) int index of the chosen starting hypothesis per object (0 = the initial pose) when
            several were refined (:mod:`spore_core.refine.hypotheses`), else None.
    """

    poses: np.ndarray
    chosen_iteration: np.ndarray
    scores: np.ndarray | None = None
    iteration_scores: np.ndarray | None = None
    plausibility: list[Any] | None = None
    refined_mask: np.ndarray | None = None
    notes: list[str] = field(default_factory=list)
    timings_ms: dict[str, float] = field(default_factory=dict)
    plane: np.ndarray | None = None
    hypothesis: np.ndarray | None = None


class FrameError(ValueError):
    """A frame that cannot be refined: ``reason`` is a stable machine-readable code (see
    ``spore_ros.pipeline.REASONS``), the message (``detail``) names the numbers and inputs involved.

    ``stamp_ns`` (depth stamp, 0 when not known yet) and ``object_ids`` (mask ids, empty when not decoded yet)
    say how far decoding got, for the rejection's report."""

    def __init__(self, reason: str, detail: str, *, stamp_ns: int = 0, object_ids: np.ndarray | None = None) -> None:
        super().__init__(detail)
        self.reason = reason
        self.detail = detail
        self.stamp_ns = int(stamp_ns)
        self.object_ids = np.zeros(0, dtype=np.int64) if object_ids is None else object_ids


class Refiner(Protocol):
    """A refinement backend."""

    name: str

    def refine(self, frame: Frame, registry: ObjectRegistry) -> RefineResult:
        """Refine ``frame.init_poses`` of all objects in ``frame`` together."""
        ...


class InitRefiner:
    """Pass-through backend: returns the initial poses (the "init" row of every table)."""

    name = "init"

    def refine(self, frame: Frame, registry: ObjectRegistry) -> RefineResult:
        m = len(frame.object_ids)
        return RefineResult(
            poses=np.array(frame.init_poses, dtype=np.float64, copy=True),
            chosen_iteration=np.zeros(m, dtype=np.int64),
            refined_mask=np.zeros(m, dtype=bool),
            notes=["init backend"] * m,
        )
