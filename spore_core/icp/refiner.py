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

Configuration: :class:`IcpSettings` (defaults: the setting tuned by ``bench/tune_icp.py``); the node and the tools
take the values of ``config/backends.yaml`` through :mod:`spore_core.refine.backends`.
"""

from __future__ import annotations

import contextlib
import functools
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import replace
from typing import TYPE_CHECKING, Any

import numpy as np
import open3d as o3d

from spore_core.frame import Frame, backproject_pixels
from spore_core.geometry import invert_pose, transform_points
from spore_core.icp.settings import IcpSettings
from spore_core.objects.registry import ObjectModel, ObjectRegistry
from spore_core.refiner_api import RefineResult
from spore_core.scene.render import project_bbox, raycaster_for

if TYPE_CHECKING:
    from spore_core.icp.batched import SceneTargets

NORMAL_RADIUS_M = 0.01  # paper: radius 10 mm ...
NORMAL_MAX_NN = 30  # ... at most 30 neighbours
#: Open3D (oneTBB) threads while :meth:`IcpRefiner.refine_object` runs. Open3D's ICP sums its normal equations in
#: a parallel reduction whose order follows thread scheduling: on several threads one input gives fits a round-off
#: apart, which the iterations (a correspondence at the threshold, the convergence test) can grow to tenths of a
#: millimetre, tens for a fit that converges elsewhere. On one thread every run, serial or in a Ray worker, gives
#: the same bits.
OPEN3D_THREADS = 1


@contextlib.contextmanager
def open3d_threads(n: int = OPEN3D_THREADS) -> Iterator[None]:
    """Limit Open3D to ``n`` threads inside the block and give back the limit it had (the process's other Open3D
    work, e.g. the k-NN searches of the batched polish, which are exact on any thread count, keeps its cores)."""
    before = o3d.utility.get_max_threads()
    if before != n:
        o3d.utility.set_max_threads(n)
    try:
        yield
    finally:
        if before != n:
            o3d.utility.set_max_threads(before)


def _vector3d(values: np.ndarray) -> o3d.utility.Vector3dVector:
    """(N, 3) values (float64) as an Open3D vector, copied in. Open3D refuses a read-only array, which is what a
    registry unpickled from Ray's object store holds: such an array is copied first."""
    return o3d.utility.Vector3dVector(np.require(np.reshape(values, (-1, 3)), np.float64, ["C", "W"]))


def _to_o3d(points: np.ndarray) -> o3d.geometry.PointCloud:
    """(N, 3) points (metres) as an Open3D cloud."""
    pc = o3d.geometry.PointCloud()
    pc.points = _vector3d(points)
    return pc


@functools.lru_cache(maxsize=1024)
def _subsample(n: int, k: int) -> np.ndarray:
    """(k,) indices of a fixed-seed random subset of ``range(n)`` (the same for the same n and k: remembered, as
    drawing it again costs a permutation of n)."""
    idx = np.random.default_rng(0).choice(n, k, replace=False)
    idx.setflags(write=False)
    return idx


def _knn_normals(points: np.ndarray) -> np.ndarray:
    """(N, 3) -> (N, 3) unit normals from the 20 nearest neighbours (what Open3D's generalized ICP estimates for
    a cloud without normals; the sign does not matter to the plane covariances)."""
    if len(points) < 3:
        return np.tile([0.0, 0.0, 1.0], (len(points), 1))
    pc = _to_o3d(points)
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(20))
    return np.asarray(pc.normals)


class IcpRefiner:
    """Per-object ICP, point-to-plane or generalized (implements :class:`spore_core.refiner_api.Refiner`).

    Args:
        settings: :class:`IcpSettings` (default: the tuned ones).
        **overrides: :class:`IcpSettings` fields replacing those of ``settings``.
    """

    name = "icp"

    def __init__(self, settings: IcpSettings | None = None, **overrides: Any) -> None:
        s = replace(settings or IcpSettings(), **overrides)  # TypeError names an unknown keyword
        self.settings = s
        self.threshold_frac, self.iterations, self.visible_only = s.threshold_frac, s.iterations, s.visible_only
        self.min_points, self.voxel_m, self.max_source_points = s.min_points, s.voxel_m, s.max_source_points
        self.outlier_nb, self.outlier_std = s.outlier_nb, s.outlier_std
        self.estimator, self.passes, self.schedule = s.estimator, s.passes, s.schedule
        self.centroid_init = s.centroid_init
        self.render_stride, self.target_stride = s.render_stride, s.target_stride

    def __repr__(self) -> str:
        return (
            f"IcpRefiner(threshold_frac={self.threshold_frac}, iterations={self.iterations}, "
            f"visible_only={self.visible_only}, estimator={self.estimator!r}, passes={self.passes}, "
            f"schedule={self.schedule}, centroid_init={self.centroid_init})"
        )

    # -- the two clouds -------------------------------------------------------------------------------------
    def target_pixels(self, frame: Frame, ids: Sequence[int]) -> list[tuple[np.ndarray, np.ndarray]]:
        """(v, u) pixels of each of ``ids`` that make its observed target: :meth:`Frame.pixels_by_id`, on every
        :attr:`IcpSettings.target_stride`-th row and column."""
        pixels = frame.pixels_by_id(ids)
        k = self.target_stride
        if k == 1:
            return pixels
        out = []
        for v, u in pixels:
            keep = (v % k == 0) & (u % k == 0)
            out.append((v[keep], u[keep]))
        return out

    def target_points(self, frame: Frame, obj_id: int) -> np.ndarray:
        """(N, 3) camera-frame observed points of ``obj_id`` at its :meth:`target_pixels`, metres."""
        ((v, u),) = self.target_pixels(frame, [obj_id])
        return backproject_pixels(u, v, frame.depth[v, u], frame.K)

    def target_cloud(
        self, frame: Frame, obj_id: int, points: np.ndarray | None = None, normals: np.ndarray | None = None
    ) -> o3d.geometry.PointCloud:
        """Observed points of one object (camera frame, metres; ``points``: :meth:`target_points` when already
        known), thinned, cleaned, with camera-facing normals: ``normals`` (N, 3) of the points, averaged in the
        voxels, when given, else estimated (:data:`NORMAL_RADIUS_M`)."""
        pc = _to_o3d(self.target_points(frame, obj_id) if points is None else points)
        if normals is not None:
            pc.normals = _vector3d(normals)
        if self.voxel_m > 0 and len(pc.points) > 0:
            pc = pc.voxel_down_sample(self.voxel_m)
        if self.outlier_nb > 0 and len(pc.points) > self.outlier_nb:
            pc, _ = pc.remove_statistical_outlier(nb_neighbors=self.outlier_nb, std_ratio=self.outlier_std)
        if normals is not None:
            n = np.asarray(pc.normals)
            norm = np.linalg.norm(n, axis=1, keepdims=True)
            towards_camera = -np.asarray(pc.points) / np.maximum(np.linalg.norm(pc.points, axis=1, keepdims=True), 1e-9)
            pc.normals = o3d.utility.Vector3dVector(np.where(norm > 1e-6, n / np.maximum(norm, 1e-12), towards_camera))
        elif len(pc.points) >= 3:
            pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=NORMAL_RADIUS_M, max_nn=NORMAL_MAX_NN))
            pc.orient_normals_towards_camera_location(np.zeros(3))
        return pc

    def source_points(self, model: ObjectModel, T_init: np.ndarray, frame: Frame) -> np.ndarray:
        """(N, 3) object-frame model points used as ICP source: visible under ``T_init`` or all samples."""
        return self.source_cloud(model, T_init, frame, with_normals=False)[0]

    def source_cloud(
        self, model: ObjectModel, T_init: np.ndarray, frame: Frame, with_normals: bool = True
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """(N, 3) object-frame source points (:meth:`source_points`) and, ``with_normals``, their (N, 3) object-frame
        unit normals: those of the model's triangles the rays hit (averaged in the voxels), or of its surface
        samples where all of it is the source."""
        pts, normals = np.zeros((0, 3)), np.zeros((0, 3))
        if self.visible_only:
            k = self.render_stride
            window = project_bbox(model, T_init, frame.K, frame.size)  # a tracked frame's mask casts these rays
            v0, v1, u0, u1 = window
            if v1 > v0 and u1 > u0:
                depth, hit_normals = raycaster_for(model).cast_depth_normals(T_init, frame.K, window, frame.size, k)
                # the hits only, in the row-major pixel order of the full image (as backproject gives)
                v, u = np.nonzero(depth > 0)
                p_cam = backproject_pixels(k * u + u0, k * v + v0, depth[v, u], frame.K)
                pts, normals = transform_points(invert_pose(T_init), p_cam), hit_normals[v, u].astype(np.float64)
        if not self.visible_only or len(pts) < self.min_points:  # or off-screen / behind the camera
            pts, normals = model.points, model.normals
        if self.voxel_m > 0:
            pc = _to_o3d(pts)
            if with_normals:
                pc.normals = _vector3d(normals)
            pc = pc.voxel_down_sample(self.voxel_m)
            pts, normals = np.asarray(pc.points), np.asarray(pc.normals) if with_normals else None
        if len(pts) > self.max_source_points:
            pick = _subsample(len(pts), self.max_source_points)
            pts, normals = pts[pick], None if normals is None else normals[pick]
        if not with_normals:
            return pts, None
        norm = np.linalg.norm(normals, axis=1, keepdims=True)
        return pts, np.where(norm > 1e-9, normals / np.maximum(norm, 1e-12), np.array([0.0, 0.0, 1.0]))

    # -- one object and the frame ------------------------------------------------------------------------
    def stage_iterations(self) -> list[int]:
        """ICP iterations of each schedule stage: ``iterations`` split across the stages (earlier ones get the
        remainder), so a schedule spends the same total as a single threshold."""
        n = len(self.schedule)
        base, extra = divmod(self.iterations, n)
        return [base + (1 if k < extra else 0) for k in range(n)]

    def stage_thresholds(self, model: ObjectModel) -> list[float]:
        """Correspondence distance in metres of each schedule stage (coarse to fine)."""
        if self.settings.thresholds_m:
            return list(self.settings.thresholds_m)
        return [m * self.threshold_frac * model.diameter for m in self.schedule]

    def refine_object(self, frame: Frame, model: ObjectModel, T_init: np.ndarray) -> tuple[np.ndarray, str]:
        """Refine one (4, 4) pose; returns the pose and a note ("" when refined).

        With ``centroid_init`` the translation is first moved so that the centroid of the visible source matches
        the centroid of the observed points. Then every schedule stage runs ``stage_iterations()`` ICP
        iterations at its threshold, re-rendering the visible source at the current pose; a stage that finds no
        correspondence leaves the pose as it is and the next stage goes on from there. Only when no stage of
        any pass found correspondences (or a fit is not rigid / not finite) is the initial pose kept.
        Runs Open3D on one thread meanwhile (:func:`open3d_threads`): the same input gives the same pose.
        """
        with open3d_threads():
            return self._refine_object(frame, model, T_init)

    def _refine_object(self, frame: Frame, model: ObjectModel, T_init: np.ndarray) -> tuple[np.ndarray, str]:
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

    def refine_objects(
        self,
        frame: Frame,
        models: Sequence[ObjectModel],
        poses: np.ndarray,
        normal_image: np.ndarray | Callable[[], np.ndarray] | None = None,
    ) -> tuple[np.ndarray, list[str]]:
        """All objects of a frame at once (generalized ICP only): :meth:`refine_object`'s schedule, passes,
        re-rendered visible source and notes, with every stage one batched Gauss-Newton over all objects
        (:func:`spore_core.icp.batched.batched_gicp`, each target's k-NN index built once) instead of one Open3D
        call per object. Agrees with :meth:`refine_object` to round-off, not bit for bit.

        Args:
            models: the M objects; poses: (M, 4, 4) camera-from-object starts.
            normal_image: (H, W, 3) observed camera-frame normals of the frame
                (:func:`spore_core.agent.observation.observed_normal_image`), or a function that returns them
                (called after the first visible sources are cast: the caller may be computing them on another
                thread): the targets' normals where :attr:`IcpSettings.target_normals` is "image".
        Returns:
            (M, 4, 4) poses and M notes ("" when refined; a note = the start kept, as :meth:`refine_object`).
        """
        if self.estimator != "generalized":
            raise ValueError(f"refine_objects runs generalized ICP only, got estimator {self.estimator!r}")
        T_init = np.array(poses, dtype=np.float64, copy=True).reshape(len(models), 4, 4)
        # the first stage's visible sources (and their normals) before the targets: they need no normal image
        sources = source_normals = None
        if not self.centroid_init:
            sources, source_normals = self._sources(models, T_init, frame, np.ones(len(models), bool))
        clouds, scene = self._polish_targets(frame, models, normal_image)
        n_obs = np.array([len(c.points) for c in clouds])
        notes = [f"too few observed points ({n} < {self.min_points})" if n < self.min_points else "" for n in n_obs]
        live = n_obs >= self.min_points
        T = T_init.copy()
        if self.centroid_init:
            for i in np.nonzero(live)[0]:
                T[i, :3, 3] += np.asarray(clouds[i].points).mean(axis=0) - transform_points(
                    T[i], self.source_points(models[i], T[i], frame)
                ).mean(axis=0)
        src = src_normals = None
        if sources is not None:  # the objects without a target have no source
            src = [s if ok else np.zeros((0, 3)) for s, ok in zip(sources, live)]
            src_normals = [n if ok else np.zeros((0, 3)) for n, ok in zip(source_normals, live)]
        matched = self._batched_stages(frame, models, scene, T, live, src, src_normals)
        for i in np.nonzero(live)[0]:
            if not matched[i]:
                notes[i] = "icp found no correspondences at any stage (or drifted off them); kept init"
            elif not np.all(np.isfinite(T[i])) or abs(np.linalg.det(T[i, :3, :3]) - 1.0) > 1e-3:
                notes[i] = "icp diverged (non-rigid or non-finite result); kept init"
            else:
                continue
            T[i] = T_init[i]
        T[~live] = T_init[~live]
        return T, notes

    def _polish_targets(
        self,
        frame: Frame,
        models: Sequence[ObjectModel],
        normal_image: np.ndarray | Callable[[], np.ndarray] | None,
    ) -> tuple[list[o3d.geometry.PointCloud], SceneTargets]:
        """The observed targets of :meth:`refine_objects`: M Open3D clouds and their :class:`SceneTargets` (empty for
        objects under ``min_points``), remembered by a remembering frame (hypotheses: the same for every start)."""
        from spore_core.icp.batched import SceneTargets

        image_normals = normal_image is not None and self.settings.target_normals == "image"

        def observed() -> tuple[list[o3d.geometry.PointCloud], SceneTargets]:
            normals = normal_image() if image_normals and callable(normal_image) else normal_image
            pixels = self.target_pixels(frame, [model.id for model in models])
            clouds = [
                self.target_cloud(
                    frame,
                    model.id,
                    backproject_pixels(u, v, frame.depth[v, u], frame.K),
                    normals[v, u] if image_normals else None,
                )
                for model, (v, u) in zip(models, pixels)
            ]
            ok = [len(c.points) >= self.min_points for c in clouds]
            return clouds, SceneTargets(
                [np.asarray(c.points) if k else np.zeros((0, 3)) for c, k in zip(clouds, ok)],
                [np.asarray(c.normals) if k else np.zeros((0, 3)) for c, k in zip(clouds, ok)],
            )

        key = (
            "polish_targets",
            tuple(int(m.id) for m in models),
            self.voxel_m,
            self.outlier_nb,
            self.outlier_std,
            self.settings.target_normals if image_normals else "pca",
            self.target_stride,
        )
        return frame.memo(key, observed)

    def _batched_stages(
        self,
        frame: Frame,
        models: Sequence[ObjectModel],
        scene: SceneTargets,
        T: np.ndarray,
        live: np.ndarray,
        src: list[np.ndarray] | None,
        src_normals: list[np.ndarray] | None,
    ) -> np.ndarray:
        """Every pass and schedule stage of :meth:`refine_objects` as one batched generalized ICP over the ``live``
        objects, updating their (M, 4, 4) poses ``T`` in place where a stage matched; ``src`` / ``src_normals``:
        the first stage's visible sources, or None to cast them. Returns (M,) bool: some stage matched."""
        from spore_core.icp.batched import batched_gicp

        matched = np.zeros(len(models), dtype=bool)
        for p in range(self.passes):
            for k, n_it in enumerate(self.stage_iterations()):
                if src is None or (self.visible_only and (p > 0 or k > 0)):
                    src, src_normals = self._sources(models, T, frame, live)
                dist = np.array([self.stage_thresholds(model)[k] for model in models])
                result = batched_gicp(src, src_normals, scene, T, dist, n_it)
                hit = live & (result.fitness > 0.0)  # nothing within this threshold: the next stage may see it
                T[hit] = result.poses[hit]
                matched |= hit
            if not self.visible_only:
                break
        return matched

    def _sources(
        self, models: Sequence[ObjectModel], poses: np.ndarray, frame: Frame, live: np.ndarray
    ) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """The visible sources of ``models`` at ``poses`` (M, 4, 4) and their normals
        (:attr:`IcpSettings.source_normals`);
        empty for the objects not ``live``."""
        empty = np.zeros((0, 3))
        if self.settings.source_normals == "render":
            clouds = [self.source_cloud(m, T, frame) if ok else (empty, empty) for m, T, ok in zip(models, poses, live)]
            return [c[0] for c in clouds], [c[1] for c in clouds]
        src = [self.source_points(m, T, frame) if ok else empty for m, T, ok in zip(models, poses, live)]
        return src, [_knn_normals(s) for s in src]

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
