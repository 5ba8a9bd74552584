"""ICP baseline (Open3D), per object: the SporeAgent paper's "P2Pl-ICP" row and a tuned generalized-ICP variant.

Per object of a frame:

1. target = the object's segmented observed points (``frame.labels == id``, back-projected), voxel-thinned,
   with statistical outlier removal (mask-edge "flying pixels"), normals estimated on the cloud (radius 10 mm,
   at most 30 neighbours, as the paper) and oriented towards the camera;
2. source = the model surface VISIBLE from the camera under the initial pose: the model is ray-cast with
   :mod:`spore_core.render` and the hit points are taken back into the object frame (the rest of the model has
   no counterpart in the observation and would only pull the fit); ``visible_only=False`` uses all surface
   samples instead;
3. ``o3d.pipelines.registration.registration_icp`` with ``TransformationEstimationPointToPlane`` (the paper's
   baseline) or ``registration_generalized_icp`` (``estimator="generalized"``, which won the validation sweep:
   point-to-plane slides along a single visible planar face), correspondence threshold
   ``threshold_frac * model.diameter``; source in the object frame and the initial pose as the initial
   transformation, so the result is directly the refined camera-from-object pose.

Objects with fewer than ``min_points`` observed points, and fits that found no correspondences (fitness 0) or are
not finite, keep their initial pose with a note in :attr:`RefineResult.notes`.

Configuration: the tuned defaults are the module constants below (``bench/tune_icp.py`` prints the line to paste);
``IcpRefiner.from_config()`` reads ``config/icp.yaml`` (written by the same script) from the source tree or from an
installed ``share/spore_ros/config``, falling back to the constants when no file is found.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import open3d as o3d

from .frame import Frame, backproject
from .geometry import invert_pose, transform_points
from .refine_api import RefineResult
from .registry import ObjectModel, ObjectRegistry
from .render import project_bbox, raycaster_for

# Tuned on a validation split by bench/tune_icp.py (see config/icp.yaml for the sweep table).
TUNED_THRESHOLD_FRAC = 0.05
TUNED_ITERATIONS = 30
TUNED_VISIBLE_ONLY = True
TUNED_ESTIMATOR = "generalized"
TUNED_PASSES = 1
#: best setting of each estimator on the same sweep (for the point-to-plane row next to the tuned one)
TUNED_PER_ESTIMATOR = {
    "point_to_plane": {"threshold_frac": 0.02, "visible_only": True},
    "generalized": {"threshold_frac": 0.05, "visible_only": True},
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
    candidates = [here.parents[1] / "config" / CONFIG_NAME]
    # setup.py installs config/*.yaml into <prefix>/share/spore_ros/config; with colcon this file sits at
    # <prefix>/lib/pythonX.Y/site-packages/spore_core/icp.py, i.e. <prefix> = parents[4]
    prefixes = [Path(sys.prefix)] + ([here.parents[4]] if len(here.parents) > 4 else [])
    candidates += [pre / "share" / "spore_ros" / "config" / CONFIG_NAME for pre in prefixes]
    for c in candidates:
        if c.is_file():
            return c
    return None


def load_icp_config(path: str | Path | None = None, estimator: str | None = None) -> dict[str, Any]:
    """Constructor keyword arguments from ``icp.yaml`` (threshold_frac, iterations, visible_only, estimator, passes).

    Args:
        path: the yaml file; None searches :func:`config_path` and uses the module constants if none exists.
        estimator: None for the overall best setting; "point_to_plane" or "generalized" for the best setting of
            that estimator (the file's ``per_estimator`` section, else :data:`TUNED_PER_ESTIMATOR`).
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
    }
    p = Path(path) if path is not None else config_path()
    data: dict[str, Any] = {}
    if p is not None:
        if not p.is_file():
            raise ValueError(f"ICP config {p} does not exist")
        data = yaml.safe_load(p.read_text()) or {}
        if not isinstance(data, dict):
            raise ValueError(f"ICP config {p} must be a mapping, got {type(data).__name__}")
    for key in cfg:
        if key in data:
            cfg[key] = type(cfg[key])(data[key])
    if estimator is not None and estimator != cfg["estimator"]:
        per = (data.get("per_estimator") or {}).get(estimator) or TUNED_PER_ESTIMATOR[estimator]
        cfg.update(estimator=estimator, **{k: type(cfg[k])(per[k]) for k in ("threshold_frac", "visible_only")})
    return cfg


def _to_o3d(points: np.ndarray) -> o3d.geometry.PointCloud:
    pc = o3d.geometry.PointCloud()
    pc.points = o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64))
    return pc


class IcpRefiner:
    """Per-object point-to-plane ICP (implements :class:`spore_core.refine_api.Refiner`).

    Args:
        threshold_frac: correspondence distance as a fraction of each model's diameter (> 0).
        iterations: ICP iterations (the paper: 30).
        visible_only: source = the model surface visible under the initial pose (True) or all of it.
        min_points: objects with fewer observed points are passed through.
        voxel_m: voxel size in metres used to thin target and source (0 = no thinning); 2.5 mm keeps roughly one
            point per 2-3 pixels at YCB-V distances, far more than point-to-plane needs.
        outlier_nb, outlier_std: statistical outlier removal (neighbours, std ratio); outlier_nb = 0 disables it.
        max_source_points: cap on source points (random subset, fixed seed).
        estimator: "point_to_plane" (the paper's P2Pl-ICP) or "generalized" (Open3D generalized ICP).
        passes: ICP runs of ``iterations`` each; every pass re-renders the visible source at the current pose.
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
    ) -> None:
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
            f"visible_only={self.visible_only}, estimator={self.estimator!r}, passes={self.passes})"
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
    def refine_object(self, frame: Frame, model: ObjectModel, T_init: np.ndarray) -> tuple[np.ndarray, str]:
        """Refine one (4, 4) pose; returns the pose and a note ("" when refined)."""
        target = self.target_cloud(frame, model.id)
        n_obs = len(target.points)
        if n_obs < self.min_points:
            return T_init.copy(), f"too few observed points ({n_obs} < {self.min_points})"
        reg = o3d.pipelines.registration
        criteria = reg.ICPConvergenceCriteria(max_iteration=self.iterations)
        T = np.ascontiguousarray(T_init, dtype=np.float64)
        for _ in range(self.passes):
            # each pass re-renders the visible surface at the current pose: the first pass aligns what the
            # (wrong) initial pose shows, which is not quite the surface the camera saw
            source = _to_o3d(self.source_points(model, T, frame))
            args = (source, target, self.threshold_frac * model.diameter, T)
            if self.estimator == "generalized":
                result = reg.registration_generalized_icp(
                    *args, reg.TransformationEstimationForGeneralizedICP(), criteria
                )
            else:
                result = reg.registration_icp(*args, reg.TransformationEstimationPointToPlane(), criteria)
            T_new = np.asarray(result.transformation, dtype=np.float64)
            if result.fitness <= 0.0:
                return T_init.copy(), "icp found no correspondences; kept init"
            if not np.all(np.isfinite(T_new)) or abs(np.linalg.det(T_new[:3, :3]) - 1.0) > 1e-3:
                return T_init.copy(), "icp diverged (non-rigid or non-finite result); kept init"
            T = np.ascontiguousarray(T_new)
            if not self.visible_only:  # the source does not depend on the pose: another pass changes nothing
                break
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
