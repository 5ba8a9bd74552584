"""ICP baseline (Open3D), per object: the SporeAgent paper's "P2Pl-ICP" row and a tuned generalized-ICP variant.

Per object of a frame:

1. target = the object's segmented observed points (``frame.labels == id``, back-projected), voxel-thinned,
   with statistical outlier removal (mask-edge "flying pixels"), normals estimated on the cloud (radius 10 mm,
   at most 30 neighbours, as the paper) and oriented towards the camera;
2. source = the model surface VISIBLE from the camera under the initial pose: the model is ray-cast with
   :mod:`spore_core.scene.render` and the hit points are taken back into the object frame (the rest of the model has
   no counterpart in the observation and would only pull the fit); ``visible_only=False`` uses all surface
   samples instead;
3. ``o3d.pipelines.registration.registration_icp`` with ``TransformationEstimationPointToPlane`` (the paper's
   baseline) or ``registration_generalized_icp`` (``estimator="generalized"``, which won the validation sweep:
   point-to-plane slides along a single visible planar face), fine correspondence threshold
   ``threshold_frac * model.diameter``; source in the object frame and the current pose as the initial
   transformation, so the result is directly the refined camera-from-object pose;
4. optionally coarse to fine (``schedule``, e.g. ``(4, 2, 1)``: stages at 4x, 2x and 1x the fine threshold, the
   ``iterations`` budget split across them so the total stays that of a single threshold; the visible source is
   re-rendered at the current pose before each stage; a stage that finds no correspondence is skipped, the next
   one goes on), optionally after moving the translation so that the visible source's centroid meets the observed
   points' centroid (``centroid_init``). Without them an init 1-3 cm off sees nothing within a 5 mm threshold.

Objects with fewer than ``min_points`` observed points, fits for which no stage found correspondences (fitness 0),
and non-finite fits keep their initial pose with a note in :attr:`RefineResult.notes`.

Configuration: the tuned defaults are the module constants below (``bench/tune_icp.py`` prints the line to paste);
``IcpRefiner.from_config()`` reads ``config/icp.yaml`` (written by the same script) from the source tree or from an
installed ``share/spore_ros/config``, falling back to the constants when no file is found.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import open3d as o3d

from spore_core.frame import Frame, backproject
from spore_core.geometry import invert_pose, transform_points
from spore_core.refine.api import RefineResult
from spore_core.objects.registry import ObjectModel, ObjectRegistry
from spore_core.scene.render import project_bbox, raycaster_for

# Tuned on a validation split by bench/tune_icp.py (seed 7, 15 frames, 83 objects; see config/icp.yaml for the
# sweep table). The coarse-to-fine schedule won for generalized ICP (ADD AUC 92.4 vs 90.4 single-threshold at the
# same fine threshold; 4,2,1 gave 92.3), with the same 30-iteration total; centroid init helped single thresholds
# only and is off.
TUNED_THRESHOLD_FRAC = 0.05
TUNED_ITERATIONS = 30
TUNED_VISIBLE_ONLY = True
TUNED_ESTIMATOR = "generalized"
TUNED_PASSES = 1
TUNED_SCHEDULE: tuple[float, ...] = (8.0, 4.0, 2.0, 1.0)
TUNED_CENTROID_INIT = False
#: best SINGLE-THRESHOLD setting of each estimator on the same sweep (no schedule, no centroid init): the paper's
#: P2Pl-ICP row next to the tuned one
TUNED_PER_ESTIMATOR = {
    "point_to_plane": {"threshold_frac": 0.05, "visible_only": True},
    "generalized": {"threshold_frac": 0.1, "visible_only": True},
}

#: Point-to-plane is the paper's baseline; generalized ICP (plane-to-plane) is offered because point-to-plane is
#: degenerate on a single visible planar face (it slides along it), which box-shaped objects often show.
ESTIMATORS = ("point_to_plane", "generalized")

MIN_OBSERVED_POINTS = 30
NORMAL_RADIUS_M = 0.01  # paper: radius 10 mm ...
NORMAL_MAX_NN = 30  # ... at most 30 neighbours
CONFIG_NAME = "icp.yaml"


def config_path() -> Path | None:
    """Where ``icp.yaml`` is: the source tree's ``config/`` first, then ``<prefix>/share/spore_ros/config/``."""
    here = Path(__file__).resolve()
    candidates = [here.parents[2] / "config" / CONFIG_NAME]
    # setup.py installs config/*.yaml into <prefix>/share/spore_ros/config; with colcon this file sits at
    # <prefix>/lib/pythonX.Y/site-packages/spore_core/icp.py, i.e. <prefix> = parents[5]
    prefixes = [Path(sys.prefix)] + ([here.parents[5]] if len(here.parents) > 5 else [])
    candidates += [pre / "share" / "spore_ros" / "config" / CONFIG_NAME for pre in prefixes]
    for c in candidates:
        if c.is_file():
            return c
    return None


def load_icp_config(path: str | Path | None = None, estimator: str | None = None) -> dict[str, Any]:
    """Constructor keyword arguments from ``icp.yaml`` (threshold_frac, iterations, visible_only, estimator,
    passes, schedule, centroid_init).

    Args:
        path: the yaml file; None searches :func:`config_path` and uses the module constants if none exists.
        estimator: None for the overall best setting (top level of the file); "point_to_plane" or "generalized"
            for the best SINGLE-THRESHOLD setting of that estimator (no schedule, no centroid init: the paper's
            P2Pl-ICP row for "point_to_plane"), from the file's ``per_estimator`` section, else
            :data:`TUNED_PER_ESTIMATOR`.
    """
    import yaml

    if estimator is not None and estimator not in ESTIMATORS:
        raise ValueError(f"estimator must be one of {ESTIMATORS}, got {estimator!r}")
    cfg: dict[str, Any] = {
        "threshold_frac": TUNED_THRESHOLD_FRAC,
        "iterations": TUNED_ITERATIONS,
        "visible_only": TUNED_VISIBLE_ONLY,
        "estimator": TUNED_ESTIMATOR,
        "passes": TUNED_PASSES,
        "schedule": TUNED_SCHEDULE,
        "centroid_init": TUNED_CENTROID_INIT,
    }
    p = Path(path) if path is not None else config_path()
    data: dict[str, Any] = {}
    if p is not None:
        if not p.is_file():
            raise ValueError(f"ICP config {p} does not exist")
        data = yaml.safe_load(p.read_text()) or {}
        if not isinstance(data, dict):
            raise ValueError(f"ICP config {p} must be a mapping, got {type(data).__name__}")

    def cast(key: str, value: Any) -> Any:
        if key == "schedule":
            if not isinstance(value, (list, tuple)):
                raise ValueError(f"ICP config schedule must be a list of multipliers, got {value!r}")
            return tuple(float(v) for v in value)
        return type(cfg[key])(value)

    for key in cfg:
        if key in data:
            cfg[key] = cast(key, data[key])
    if estimator is not None:
        per = (data.get("per_estimator") or {}).get(estimator) or TUNED_PER_ESTIMATOR[estimator]
        cfg.update(estimator=estimator, schedule=(1.0,), centroid_init=False,
                   **{k: cast(k, per[k]) for k in ("threshold_frac", "visible_only")})
    return cfg


def _to_o3d(points: np.ndarray) -> o3d.geometry.PointCloud:
    pc = o3d.geometry.PointCloud()
    pc.points = o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64))
    return pc


class IcpRefiner:
    """Per-object ICP, point-to-plane or generalized (implements :class:`spore_core.refine.api.Refiner`).

    Args:
        threshold_frac: fine correspondence distance as a fraction of each model's diameter (> 0).
        iterations: ICP iterations per object and pass, split across the schedule stages (the paper: 30).
        visible_only: source = the model surface visible under the initial pose (True) or all of it.
        min_points: objects with fewer observed points are passed through.
        voxel_m: voxel size in metres used to thin target and source (0 = no thinning); 2.5 mm keeps roughly one
            point per 2-3 pixels at YCB-V distances, far more than point-to-plane needs.
        outlier_nb, outlier_std: statistical outlier removal (neighbours, std ratio); outlier_nb = 0 disables it.
        max_source_points: cap on source points (random subset, fixed seed).
        estimator: "point_to_plane" (the paper's P2Pl-ICP) or "generalized" (Open3D generalized ICP).
        passes: ICP runs of ``iterations`` each; every pass re-renders the visible source at the current pose.
        schedule: multipliers of the fine threshold, coarse to fine (non-increasing, > 0); ``(1.0,)`` is the
            single-threshold ICP of the paper.
        centroid_init: move the translation onto the observed centroid before the first stage.
    """

    name = "icp"

    def __init__(
        self,
        threshold_frac: float = TUNED_THRESHOLD_FRAC,
        iterations: int = TUNED_ITERATIONS,
        visible_only: bool = TUNED_VISIBLE_ONLY,
        *,
        min_points: int = MIN_OBSERVED_POINTS,
        voxel_m: float = 0.0025,
        outlier_nb: int = 20,
        outlier_std: float = 2.0,
        max_source_points: int = 4096,
        estimator: str = TUNED_ESTIMATOR,
        passes: int = TUNED_PASSES,
        schedule: Sequence[float] = TUNED_SCHEDULE,
        centroid_init: bool = TUNED_CENTROID_INIT,
    ) -> None:
        schedule = tuple(float(m) for m in schedule)
        if not schedule or not all(np.isfinite(m) and m > 0 for m in schedule):
            raise ValueError(f"schedule must be a non-empty sequence of positive multipliers, got {schedule}")
        if list(schedule) != sorted(schedule, reverse=True):
            raise ValueError(f"schedule must go from coarse to fine (non-increasing), got {schedule}")
        if int(iterations) < len(schedule):
            raise ValueError(f"iterations ({iterations}) must be >= the number of schedule stages ({len(schedule)})")
        if int(passes) < 1:
            raise ValueError(f"passes must be >= 1, got {passes}")
        if estimator not in ESTIMATORS:
            raise ValueError(f"estimator must be one of {ESTIMATORS}, got {estimator!r}")
        if not threshold_frac > 0:
            raise ValueError(f"threshold_frac must be positive, got {threshold_frac}")
        if int(iterations) < 1:
            raise ValueError(f"iterations must be >= 1, got {iterations}")
        if int(min_points) < 3:
            raise ValueError(f"min_points must be >= 3 (point-to-plane needs a non-degenerate fit), got {min_points}")
        if voxel_m < 0:
            raise ValueError(f"voxel_m must be >= 0, got {voxel_m}")
        self.threshold_frac = float(threshold_frac)
        self.iterations = int(iterations)
        self.visible_only = bool(visible_only)
        self.min_points = int(min_points)
        self.voxel_m = float(voxel_m)
        self.outlier_nb = int(outlier_nb)
        self.outlier_std = float(outlier_std)
        self.max_source_points = int(max_source_points)
        self.estimator = estimator
        self.passes = int(passes)
        self.schedule = schedule
        self.centroid_init = bool(centroid_init)

    @classmethod
    def from_config(
        cls, path: str | Path | None = None, estimator: str | None = None, **overrides: Any
    ) -> "IcpRefiner":
        """Build from ``config/icp.yaml`` (see :func:`load_icp_config`); keyword overrides win."""
        cfg = load_icp_config(path, estimator)
        cfg.update(overrides)
        return cls(**cfg)

    def __repr__(self) -> str:
        return (
            f"IcpRefiner(threshold_frac={self.threshold_frac}, iterations={self.iterations}, "
            f"visible_only={self.visible_only}, estimator={self.estimator!r}, passes={self.passes}, "
            f"schedule={self.schedule}, centroid_init={self.centroid_init})"
        )

    # -- the two clouds -------------------------------------------------------------------------------------
    def target_cloud(self, frame: Frame, obj_id: int) -> o3d.geometry.PointCloud:
        """Observed points of one object (camera frame, metres), thinned, cleaned, with camera-facing normals."""
        pc = _to_o3d(frame.points_of(obj_id))
        if self.voxel_m > 0 and len(pc.points) > 0:
            pc = pc.voxel_down_sample(self.voxel_m)
        if self.outlier_nb > 0 and len(pc.points) > self.outlier_nb:
            pc, _ = pc.remove_statistical_outlier(nb_neighbors=self.outlier_nb, std_ratio=self.outlier_std)
        if len(pc.points) >= 3:
            pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=NORMAL_RADIUS_M, max_nn=NORMAL_MAX_NN))
            pc.orient_normals_towards_camera_location(np.zeros(3))
        return pc

    def source_points(self, model: ObjectModel, T_init: np.ndarray, frame: Frame) -> np.ndarray:
        """(N, 3) object-frame model points used as ICP source: visible under ``T_init`` or all samples."""
        if not self.visible_only:
            pts = model.points
        else:
            window = project_bbox(model, T_init, frame.K, frame.size)
            v0, v1, u0, u1 = window
            pts = np.zeros((0, 3))
            if v1 > v0 and u1 > u0:
                depth, _ = raycaster_for(model).cast(T_init, frame.K, window, frame.size)
                full = np.zeros(frame.size, np.float32)
                full[v0:v1, u0:u1] = depth[0]
                pts = transform_points(invert_pose(T_init), backproject(full, frame.K))
            if len(pts) < self.min_points:  # off-screen or behind the camera: nothing visible to align
                pts = model.points
        if self.voxel_m > 0:
            pts = np.asarray(_to_o3d(pts).voxel_down_sample(self.voxel_m).points)
        if len(pts) > self.max_source_points:
            pts = pts[np.random.default_rng(0).choice(len(pts), self.max_source_points, replace=False)]
        return pts

    # -- one object and the frame ------------------------------------------------------------------------
    def stage_iterations(self) -> list[int]:
        """ICP iterations of each schedule stage: ``iterations`` split across the stages (earlier ones get the
        remainder), so a schedule spends the same total as a single threshold."""
        n = len(self.schedule)
        base, extra = divmod(self.iterations, n)
        return [base + (1 if k < extra else 0) for k in range(n)]

    def stage_thresholds(self, model: ObjectModel) -> list[float]:
        """Correspondence distance in metres of each schedule stage (coarse to fine)."""
        return [m * self.threshold_frac * model.diameter for m in self.schedule]

    def refine_object(self, frame: Frame, model: ObjectModel, T_init: np.ndarray) -> tuple[np.ndarray, str]:
        """Refine one (4, 4) pose; returns the pose and a note ("" when refined).

        With ``centroid_init`` the translation is first moved so that the centroid of the visible source matches
        the centroid of the observed points. Then every schedule stage runs ``stage_iterations()`` ICP
        iterations at its threshold, re-rendering the visible source at the current pose; a stage that finds no
        correspondence leaves the pose as it is and the next stage goes on from there. Only when no stage of
        any pass found correspondences (or a fit is not rigid / not finite) is the initial pose kept.
        """
        target = self.target_cloud(frame, model.id)
        n_obs = len(target.points)
        if n_obs < self.min_points:
            return T_init.copy(), f"too few observed points ({n_obs} < {self.min_points})"
        reg = o3d.pipelines.registration
        T = np.ascontiguousarray(T_init, dtype=np.float64)
        src = self.source_points(model, T, frame)
        if self.centroid_init:
            # a PoseCNN-like init is mostly off in translation: moving the visible surface onto the observed
            # points' centroid brings it within reach of the fine thresholds (the rotation is left alone)
            T = T.copy()
            T[:3, 3] += np.asarray(target.points).mean(axis=0) - transform_points(T, src).mean(axis=0)
            src = None
        matched = False
        thresholds = self.stage_thresholds(model)
        iterations = self.stage_iterations()
        for p in range(self.passes):
            for k, (dist, n_it) in enumerate(zip(thresholds, iterations)):
                # each stage (and pass) re-renders the visible surface at the current pose: the initial pose
                # shows a slightly different surface than the one the camera saw
                if src is None or (self.visible_only and (p > 0 or k > 0)):
                    src = self.source_points(model, T, frame)
                criteria = reg.ICPConvergenceCriteria(max_iteration=n_it)
                args = (_to_o3d(src), target, dist, T)
                if self.estimator == "generalized":
                    result = reg.registration_generalized_icp(
                        *args, reg.TransformationEstimationForGeneralizedICP(), criteria
                    )
                else:
                    result = reg.registration_icp(*args, reg.TransformationEstimationPointToPlane(), criteria)
                if result.fitness <= 0.0:  # nothing within this threshold: the next stage may still see it
                    continue
                T_new = np.asarray(result.transformation, dtype=np.float64)
                if not np.all(np.isfinite(T_new)) or abs(np.linalg.det(T_new[:3, :3]) - 1.0) > 1e-3:
                    return T_init.copy(), "icp diverged (non-rigid or non-finite result); kept init"
                T = np.ascontiguousarray(T_new)
                matched = True
            if not self.visible_only:  # the source does not depend on the pose: another pass changes nothing
                break
        if not matched:
            return T_init.copy(), "icp found no correspondences at any stage (or drifted off them); kept init"
        return T, ""

    def refine(self, frame: Frame, registry: ObjectRegistry) -> RefineResult:
        """Refine every object of ``frame`` independently (ICP has no scene reasoning)."""
        t0 = time.perf_counter()
        m = len(frame.object_ids)
        poses = np.array(frame.init_poses, dtype=np.float64, copy=True).reshape(m, 4, 4)
        notes: list[str] = []
        refined = np.zeros(m, dtype=bool)
        for i, obj_id in enumerate(frame.object_ids):
            poses[i], note = self.refine_object(frame, registry[int(obj_id)], poses[i])
            refined[i] = note == ""
            notes.append(note)
        return RefineResult(
            poses=poses,
            chosen_iteration=np.where(refined, self.iterations * self.passes, 0).astype(np.int64),
            refined_mask=refined,
            notes=notes,
            timings_ms={"icp": 1e3 * (time.perf_counter() - t0)},
        )
