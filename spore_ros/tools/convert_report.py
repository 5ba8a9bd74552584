"""What a dataset conversion (:mod:`spore_ros.tools.convert`) reports: per bag (:class:`SceneReport`), for the
whole run (:class:`ConvertReport`), and the error of a file that cannot be converted (:class:`ConvertError`).
"""

from __future__ import annotations

from dataclasses import dataclass, field


class ConvertError(ValueError):
    """A dataset file that cannot be converted, or a bag that does not read back as written."""


@dataclass
class SceneReport:
    """What happened to one scene.

    Attributes:
        name: the bag's stem: the scene name, or ``<scene>_part<k>`` for a part of a long scene.
        scene: the scene (sequence) it belongs to.
        bag: the bag path, "" when nothing was written (every frame skipped).
        frames: frames written; skipped: the error message of each frame left out (``skip_bad``).
        dropped_objects: annotated objects without a label pixel, dropped from their frames.
        objects_without_init: objects the results file has no pose for (kept as clutter or dropped).
        rejected_estimates: results rows of the scene's images dropped at reading (a non-finite score or pose, no
            rotation, a translation too far: :meth:`spore_core.datasets.pose_files.Estimates.offer_read`).
        rotation_deviation: largest deviation of the rotations read (ground truth and inits) from SO(3).
        resumed: True when the manifest already had the scene complete (nothing rewritten).
    """

    name: str
    scene: str = ""
    bag: str = ""
    frames: int = 0
    skipped: list[str] = field(default_factory=list)
    dropped_objects: int = 0
    objects_without_init: int = 0
    rejected_estimates: int = 0
    rotation_deviation: float = 0.0
    resumed: bool = False


@dataclass
class ConvertReport:
    """All scenes of one conversion; ``manifest`` is the manifest file path."""

    dataset: str
    out_dir: str
    scenes: list[SceneReport] = field(default_factory=list)
    manifest: str = ""

    @property
    def frames(self) -> int:
        return sum(s.frames for s in self.scenes)

    @property
    def skipped(self) -> int:
        return sum(len(s.skipped) for s in self.scenes)

    @property
    def resumed(self) -> int:
        return sum(s.resumed for s in self.scenes)

    @property
    def objects_without_init(self) -> int:
        return sum(s.objects_without_init for s in self.scenes)

    @property
    def rejected_estimates(self) -> int:
        return sum(s.rejected_estimates for s in self.scenes)

    @property
    def rotation_deviation(self) -> float:
        return max((s.rotation_deviation for s in self.scenes), default=0.0)
