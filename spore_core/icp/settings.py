"""Settings of the ICP backend (:class:`IcpSettings`, from the ICP sections of ``config/backends.yaml``) and the
choices they name; :class:`spore_core.icp.refiner.IcpRefiner` runs them."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Point-to-plane is the paper's baseline; generalized ICP (plane-to-plane) is offered because point-to-plane is
#: degenerate on a single visible planar face (it slides along it), which box-shaped objects often show.
ESTIMATORS = ("point_to_plane", "generalized")
#: objects with fewer observed points keep their initial pose (the default of :attr:`IcpSettings.min_points`)
MIN_OBSERVED_POINTS = 30
TARGET_NORMALS = ("pca", "image")  #: :attr:`IcpSettings.target_normals`
SOURCE_NORMALS = ("knn", "render")  #: :attr:`IcpSettings.source_normals`


@dataclass(frozen=True)
class IcpSettings:
    """Settings of :class:`spore_core.icp.refiner.IcpRefiner`. The defaults are the setting tuned by
    ``bench/tune_icp.py`` on its validation split (seed 7, 15 frames, 83 objects: generalized ICP, coarse to fine
    8-4-2-1 x 0.05 diameter, ADD AUC 92.4 against 90.4 for the best single threshold); ``config/backends.yaml``
    holds the values the node and the tools use.

    Attributes:
        threshold_frac: fine correspondence distance as a fraction of each model's diameter (> 0).
        iterations: ICP iterations per object and pass, split across the schedule stages (the paper: 30).
        visible_only: source = the model surface visible under the initial pose (True) or all of it.
        min_points: objects with fewer observed points are passed through (>= 3).
        voxel_m: voxel size in metres used to thin target and source (0 = no thinning); 2.5 mm keeps roughly one
            point per 2-3 pixels at YCB-V distances, far more than point-to-plane needs.
        outlier_nb, outlier_std: statistical outlier removal (neighbours, std ratio); outlier_nb = 0 disables it.
        max_source_points: cap on source points (random subset, fixed seed).
        estimator: "point_to_plane" (the paper's P2Pl-ICP) or "generalized" (Open3D generalized ICP).
        passes: ICP runs of ``iterations`` each; every pass re-renders the visible source at the current pose.
        schedule: multipliers of the fine threshold, coarse to fine (non-increasing, > 0); ``(1.0,)`` is the
            single-threshold ICP of the paper.
        centroid_init: move the translation onto the observed centroid before the first stage.
        render_stride: the visible source is ray-cast at every ``render_stride``-th pixel row and column (1 = all;
            2 casts a quarter of the rays, still denser than ``voxel_m`` at YCB-V distances: the polish uses it).
        target_normals: the observed target's normals: "pca" (radius search,
            :data:`spore_core.icp.refiner.NORMAL_RADIUS_M`) or "image" (the frame's observed-normal image at each
            pixel, averaged in the voxels: no search; needs the image,
            :meth:`spore_core.icp.refiner.IcpRefiner.refine_objects`' ``normal_image``, else "pca").
        target_stride: the observed target takes the mask's pixels on every n-th row and column only (1 = all);
            the voxels (``voxel_m``) thin it further, so a stride whose pixels stay denser than the voxels changes
            little but the work (the tracking polish takes 2: see ``spore_ros.pipeline.TRACKING_POLISH``).
        thresholds_m: correspondence distances in metres of the stages, coarse to fine, the same for every object
            (e.g. ``(0.04, 0.02, 0.01)``: the plain coarse-to-fine ICP a user writes first); when given they replace
            ``schedule`` x ``threshold_frac`` x diameter.
        source_normals: the visible source's normals in the batched ICP
            (:meth:`spore_core.icp.refiner.IcpRefiner.refine_objects`): "knn" (20 nearest neighbours, what Open3D's
            generalized ICP estimates) or "render" (the normals of the model triangles the rays hit, averaged in the
            voxels: exact and without a neighbour search).
    """

    threshold_frac: float = 0.05
    iterations: int = 30
    visible_only: bool = True
    min_points: int = MIN_OBSERVED_POINTS
    voxel_m: float = 0.0025
    outlier_nb: int = 20
    outlier_std: float = 2.0
    max_source_points: int = 4096
    estimator: str = "generalized"
    passes: int = 1
    schedule: tuple[float, ...] = (8.0, 4.0, 2.0, 1.0)
    centroid_init: bool = False
    render_stride: int = 1
    target_normals: str = "pca"
    target_stride: int = 1
    thresholds_m: tuple[float, ...] = ()
    source_normals: str = "knn"

    def __post_init__(self) -> None:
        if self.source_normals not in SOURCE_NORMALS:
            raise ValueError(f"source_normals must be one of {SOURCE_NORMALS}, got {self.source_normals!r}")
        thresholds_m = tuple(float(t) for t in self.thresholds_m)
        if thresholds_m:
            if not all(np.isfinite(t) and t > 0 for t in thresholds_m) or list(thresholds_m) != sorted(
                thresholds_m, reverse=True
            ):
                raise ValueError(f"thresholds_m must be positive and coarse to fine, got {self.thresholds_m!r}")
            object.__setattr__(self, "schedule", tuple(t / thresholds_m[-1] for t in thresholds_m))
        object.__setattr__(self, "thresholds_m", thresholds_m)
        if self.target_normals not in TARGET_NORMALS:
            raise ValueError(f"target_normals must be one of {TARGET_NORMALS}, got {self.target_normals!r}")
        schedule = tuple(float(m) for m in self.schedule) if isinstance(self.schedule, (list, tuple)) else None
        if not schedule or not all(np.isfinite(m) and m > 0 for m in schedule):
            raise ValueError(f"schedule must be a non-empty list of positive multipliers, got {self.schedule!r}")
        if list(schedule) != sorted(schedule, reverse=True):
            raise ValueError(f"schedule must go from coarse to fine (non-increasing), got {schedule}")
        if int(self.iterations) < len(schedule):
            raise ValueError(
                f"iterations ({self.iterations}) must be >= the number of schedule stages ({len(schedule)})"
            )
        for name in ("render_stride", "target_stride"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if int(self.passes) < 1:
            raise ValueError(f"passes must be >= 1, got {self.passes}")
        if self.estimator not in ESTIMATORS:
            raise ValueError(f"estimator must be one of {ESTIMATORS}, got {self.estimator!r}")
        if not self.threshold_frac > 0:
            raise ValueError(f"threshold_frac must be positive, got {self.threshold_frac}")
        if int(self.iterations) < 1:
            raise ValueError(f"iterations must be >= 1, got {self.iterations}")
        if int(self.min_points) < 3:
            raise ValueError(
                f"min_points must be >= 3 (point-to-plane needs a non-degenerate fit), got {self.min_points}"
            )
        if self.voxel_m < 0:
            raise ValueError(f"voxel_m must be >= 0, got {self.voxel_m}")
        for name, cast in (
            ("threshold_frac", float),
            ("iterations", int),
            ("visible_only", bool),
            ("min_points", int),
            ("voxel_m", float),
            ("outlier_nb", int),
            ("outlier_std", float),
            ("max_source_points", int),
            ("passes", int),
            ("centroid_init", bool),
            ("render_stride", int),
            ("target_stride", int),
        ):
            object.__setattr__(self, name, cast(getattr(self, name)))
        object.__setattr__(self, "schedule", schedule)
