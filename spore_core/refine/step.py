"""One frame to refine and how: what a pipeline stage hands :func:`spore_core.refine.frame_refine.refine_frame`."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from spore_core.frame import Frame
from spore_core.refiner_api import Refiner


@dataclass(frozen=True)
class RefineStep:
    """A frame with the backend that refines it and the judging of its poses.

    Attributes:
        frame: the frame to refine (M objects).
        backend: the backend that refines it.
        plausibility: classify the refined poses even where the pipeline's settings do not (the tracking stage
            decides on the records).
        unjudged: (M,) bool, objects whose poses nothing observes (``refine_frame(unjudged=...)``), None = none.
        detected: (M,) bool, objects a detection of this frame names, None = all of them.
    """

    frame: Frame
    backend: Refiner
    plausibility: bool = False
    unjudged: np.ndarray | None = None
    detected: np.ndarray | None = None
