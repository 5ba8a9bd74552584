"""The learned SporeAgent refiner: all objects of a frame refined together by the trained policy.

Per frame: observed normals and the supporting plane once; per object the target cloud once (and its embedding);
then ``iterations`` steps, each one batched forward pass over all objects, after which every object's surface
distance to the plane and the others' *new* poses is recomputed. The pose returned per object is the one of the
best rendering-based score over the iterations (iteration 0 = the initial pose included), optionally polished by
a short ICP, and its physical plausibility is evaluated on the returned poses.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from spore_core.agent.actions import decode_actions
from spore_core.agent.observation import SceneTensors, build_scene_tensors, extract_targets, observed_normal_image
from spore_core.agent.policy import SporePolicy, load_policy
from spore_core.agent.refine_params import RefineParams
from spore_core.agent.rollout import rollout
from spore_core.frame import Frame, PrefetchedNormals, grow_window, mask_window
from spore_core.geometry import rotation_angle
from spore_core.objects.registry import ObjectModel, ObjectRegistry
from spore_core.objects.symmetry import closest_symmetric_poses
from spore_core.refiner_api import RefineResult

#: the shipped checkpoint (safetensors + ``.json`` sidecar with its config)
DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "spore_default.safetensors"
_POLICY_CACHE: dict[tuple[str, str], SporePolicy] = {}
_SECOND_CORE: dict[int, ThreadPoolExecutor] = {}  # process id -> its worker thread (a fork gets its own)


def _second_core() -> ThreadPoolExecutor:
    """This process's one worker thread for the stages :func:`refine` runs beside its own: one thread for the
    process's life, so the thread pools OpenCV and Open3D keep per calling thread are made once, not per frame."""
    pid = os.getpid()
    if pid not in _SECOND_CORE:
        _SECOND_CORE[pid] = ThreadPoolExecutor(max_workers=1, thread_name_prefix="spore-refine")
    return _SECOND_CORE[pid]


def prefetch_normals(frame: Frame, window: tuple[int, int, int, int], params: RefineParams) -> PrefetchedNormals:
    """Start the observed normals of ``frame``'s depth in ``window`` grown by ``params.normals_margin_px`` on the
    second core (:meth:`spore_core.tracking.tracker.Tracker.compose` does while it renders a tracked frame's masks)."""
    grown = grow_window(window, int(params.normals_margin_px), frame.size)
    return PrefetchedNormals(
        grown, _second_core().submit(observed_normal_image, frame.depth, frame.K, window=grown).result
    )


def _observed_normals(frame: Frame, params: RefineParams, second_core: ThreadPoolExecutor) -> Any:
    """The frame's observed normals, a future-like ``.result()``: its :class:`PrefetchedNormals` where their window
    holds the labelled pixels grown by the margin, else started on ``second_core`` (once per remembering frame)."""
    pre = frame.normals
    if pre is not None:
        need = mask_window(frame.labels > 0, int(params.normals_margin_px))
        v0, v1, u0, u1 = pre.window
        if need is None or (v0 <= need[0] and need[1] <= v1 and u0 <= need[2] and need[3] <= u1):
            return pre
    return frame.memo(
        ("observed_normals", tuple(int(i) for i in frame.object_ids), params.normals_margin_px),
        lambda: second_core.submit(
            observed_normal_image,
            frame.depth,
            frame.K,
            roi=np.isin(frame.labels, frame.object_ids),
            margin_px=params.normals_margin_px,
        ),
    )


def default_policy(device: torch.device | str = "cpu", weights: str | Path | None = None) -> SporePolicy:
    """The policy of ``weights`` (default: the shipped checkpoint), loaded once per path and device."""
    path = Path(weights) if weights is not None else DEFAULT_WEIGHTS
    key = (str(path.resolve()), str(torch.device(device)))
    if key not in _POLICY_CACHE:
        _POLICY_CACHE[key] = load_policy(path, device)
    return _POLICY_CACHE[key]


def _frame_plane(frame: Frame, params: RefineParams) -> np.ndarray | None:
    """(4,) the given table plane, or the RANSAC fit of the frame's background (once per observation and seed)."""
    if params.plane is not None:
        return np.asarray(params.plane, dtype=np.float64)
    from spore_core.scene.plane import fit_plane

    fit = frame.memo(("plane", params.seed), lambda: fit_plane(frame.depth, frame.K, frame.labels, params.seed))
    return np.asarray(fit.plane, dtype=np.float64) if fit.ok else None


def keep_better_scoring(
    obs,
    models,
    poses: np.ndarray,
    candidates: np.ndarray,
    pose_scores: np.ndarray | None = None,
    tolerance: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Per object, ``candidates[i]`` where its rendering score is at least that of ``poses[i]`` less ``tolerance``,
    else ``poses[i]``.

    Args:
        obs: :class:`spore_core.assessment.scoring.ObservedScene` of the frame; models: the M objects.
        poses, candidates: (M, 4, 4) camera-from-object poses (each set scored as a whole scene).
        pose_scores: (M,) scores of ``poses`` when already known (only the candidates are scored then).
        tolerance: how much lower a candidate may score and still be kept (0: at least as high).
    Returns:
        (M, 4, 4) kept poses and their (M,) scores.
    """
    from spore_core.assessment.scoring import score_candidates

    if pose_scores is None:
        pose_scores, new = score_candidates(obs, models, np.stack([poses, candidates]))  # (2, M)
    else:
        new = score_candidates(obs, models, candidates)[0]
    take = new >= pose_scores - tolerance
    return np.where(take[:, None, None], candidates, poses), np.where(take, new, pose_scores)


def _with_init_icp(
    obs,
    models: list[ObjectModel],
    T_init: np.ndarray,
    init_scores: np.ndarray | None,
    poses: np.ndarray,
    scores: np.ndarray | None,
    from_init: np.ndarray,
    params: RefineParams,
) -> tuple[np.ndarray, np.ndarray]:
    """Per object, the better-scoring (:func:`keep_better_scoring`) of the policy's (polished) pose and the ICP from
    the initial pose, the latter only where it turned its start by at most ``params.init_icp_max_turn_deg`` and
    winning ties within ``params.init_icp_tolerance``; then the initial pose itself where the chosen pose does not
    score ``params.init_margin`` above it.

    Args:
        T_init, poses, from_init: (M, 4, 4) the initial poses, the policy's and the ICP's from the initial poses.
        init_scores, scores: (M,) the rendering scores of ``T_init`` and ``poses`` when known (else None).
    Returns:
        (M, 4, 4) poses and their (M,) scores.
    """
    from spore_core.assessment.scoring import score_candidates

    if params.init_icp_max_turn_deg > 0:  # a turn past the limit leaves the policy's pose
        turn = np.rad2deg(rotation_angle(from_init[:, :3, :3] @ np.swapaxes(T_init[:, :3, :3], 1, 2)))
        from_init = np.where((turn <= params.init_icp_max_turn_deg)[:, None, None], from_init, poses)
    poses, scores = keep_better_scoring(obs, models, poses, from_init, scores, params.init_icp_tolerance)
    if params.init_margin <= 0:
        return poses, scores
    if init_scores is None:
        init_scores = score_candidates(obs, models, T_init)[0]
    keep = scores < init_scores + params.init_margin
    return np.where(keep[:, None, None], T_init, poses), np.where(keep, init_scores, scores)


class _Laps:
    """Per-stage wall times in milliseconds: ``lap(name)`` adds the time since the previous lap to ``name``."""

    def __init__(self) -> None:
        self.timings: dict[str, float] = {}
        self.start = self.last = time.perf_counter()

    def __call__(self, name: str) -> None:
        now = time.perf_counter()
        self.timings[name] = self.timings.get(name, 0.0) + 1e3 * (now - self.last)
        self.last = now

    def total(self) -> dict[str, float]:
        """The stage timings with "total" (since construction) added."""
        self.timings["total"] = 1e3 * (time.perf_counter() - self.start)
        return self.timings


def _initial_poses(frame: Frame, initial_poses: np.ndarray | None) -> np.ndarray:
    """(M, 4, 4) float64 camera-from-object starts (default ``frame.init_poses``), checked."""
    T_init = np.asarray(frame.init_poses if initial_poses is None else initial_poses, dtype=np.float64)
    M = len(frame.object_ids)
    if T_init.shape != (M, 4, 4):
        raise ValueError(f"initial_poses must be (M={M}, 4, 4), got {T_init.shape}")
    if not np.all(np.isfinite(T_init)):
        raise ValueError("initial_poses must be finite")
    return T_init


def _policy_candidates(
    policy: SporePolicy, st: SceneTensors, active: np.ndarray, params: RefineParams, lap: _Laps
) -> np.ndarray:
    """(T+1, M, 4, 4) camera-from-object poses of the decoded rollout; index 0 = the initial poses."""
    dev = st.T0.device
    with torch.inference_mode():
        history = rollout(
            policy,
            st,
            params.iterations,
            lambda logits, T_rel: decode_actions(logits, params.decoding),
            active=torch.as_tensor(active, device=dev),
            lap=lap,
        )
    return torch.stack(history).cpu().numpy()


def _policy_stage(
    frame: Frame,
    models: list[ObjectModel],
    T_init: np.ndarray,
    plane: np.ndarray | None,
    normal_image: Callable[[], np.ndarray],
    params: RefineParams,
    policy: SporePolicy,
    dev: torch.device,
    lap: _Laps,
) -> tuple[np.ndarray, np.ndarray]:
    """(T+1, M, 4, 4) candidate poses of the policy's rollout (index 0 = ``T_init``) and (M,) observed points per
    object; ``normal_image()``: the frame's (H, W, 3) observed normals. With ``params.iterations`` 0 (e.g. a
    polish from the last frame's poses) no cloud is built, no network runs and the normals are not waited for:
    the candidates are ``T_init`` alone, the observed points its valid mask pixels."""
    if params.iterations == 0:
        return T_init[None], frame.valid_pixel_counts()
    n_points = params.n_points or policy.config.n_points
    rng = np.random.default_rng(params.seed)

    def observed() -> tuple:  # the clouds and where they leave the generator (the same for every start)
        return extract_targets(frame, models, n_points, rng, normal_image()), rng.bit_generator.state

    ids = tuple(int(i) for i in frame.object_ids)
    targets, rng.bit_generator.state = frame.memo(("policy_targets", ids, n_points, params.seed), observed)
    active = targets.n_observed >= params.min_points
    st = build_scene_tensors(targets, models, T_init, plane, n_points, rng, dev, params.use_plausibility_channel)
    lap("targets")
    return _policy_candidates(policy, st, active, params, lap), targets.n_observed


def _polish(
    frame: Frame,
    models: list[ObjectModel],
    poses: np.ndarray,
    active: np.ndarray,
    params: RefineParams,
    normal_image: Callable[[], np.ndarray],
    from_init: bool = False,
) -> np.ndarray:
    """(M, 4, 4) poses after the short ICP of the active objects (a failed ICP keeps its start): generalized ICP
    of all active objects at once (:meth:`spore_core.icp.refiner.IcpRefiner.refine_objects`); ``normal_image()``:
    the frame's (H, W, 3) observed normals (called once the visible sources are cast). ``from_init``: the ICP
    from the initial poses (``params.init_icp_*``) instead of the polish."""
    from spore_core.icp.refiner import IcpRefiner

    icp = IcpRefiner(
        iterations=params.init_icp_iterations if from_init else params.polish_iterations,
        schedule=params.init_icp_schedule if from_init else params.polish_schedule,
        estimator="generalized",
        threshold_frac=0.05,
        visible_only=True,
        max_source_points=params.polish_max_source_points,
        render_stride=params.polish_render_stride,
        voxel_m=params.polish_voxel_m,
        outlier_nb=params.polish_outlier_nb,
        target_normals=params.polish_target_normals,
        target_stride=params.polish_target_stride,
        source_normals=params.polish_source_normals,
    )
    polished = poses.copy()
    idx = np.nonzero(active)[0]
    if len(idx):
        T_icp, notes = icp.refine_objects(frame, [models[i] for i in idx], poses[idx], normal_image)
        ok = np.array([n == "" for n in notes])
        polished[idx[ok]] = T_icp[ok]
    return polished


def refine(
    frame: Frame,
    registry: ObjectRegistry,
    initial_poses: np.ndarray | None = None,
    params: RefineParams | None = None,
    policy: SporePolicy | None = None,
    device: torch.device | str = "cpu",
) -> RefineResult:
    """Refine all objects of ``frame`` together with the learned policy.

    Args:
        frame: depth (H, W) metres, K, labels, object_ids (M,).
        registry: id -> model (any mesh; no retraining needed).
        initial_poses: (M, 4, 4) camera-from-object starts; default ``frame.init_poses``.
        params: :class:`RefineParams` (defaults: 10 iterations, scoring, plausibility channel).
        policy: the network; default the shipped weights on ``device``.
        device: torch device of the computation.
    Returns:
        :class:`RefineResult` with poses (M, 4, 4), iteration_scores (T+1, M), chosen_iteration (M,), scores,
        plausibility records and per-stage timings in milliseconds.
    """
    params = params or RefineParams()
    dev = torch.device(device)
    policy = policy if policy is not None else default_policy(dev)
    lap = _Laps()
    T_init = _initial_poses(frame, initial_poses)
    M = len(frame.object_ids)
    if M == 0:
        return RefineResult(poses=T_init.copy(), chosen_iteration=np.zeros(0, np.int64), refined_mask=np.zeros(0, bool))
    models = [registry[int(i)] for i in frame.object_ids]

    return _refine_models(frame, registry, models, T_init, params, policy, dev, lap, _second_core())


def _refine_models(
    frame: Frame,
    registry: ObjectRegistry,
    models: list[ObjectModel],
    T_init: np.ndarray,
    params: RefineParams,
    policy: SporePolicy,
    dev: torch.device,
    lap: _Laps,
    second_core: ThreadPoolExecutor,
) -> RefineResult:
    """:func:`refine` of the M >= 1 ``models`` from ``T_init``.

    The observed normals (OpenCV and numpy release the GIL) are computed on ``second_core`` while this thread fits
    the plane and, without policy steps, casts the polish's visible sources; the first stage that needs them
    waits ("observed_normals" times that wait). More stages there were slower on two cores: with the plane fit
    or the polish's start scores on that thread as well, a tracked frame took 5-13 ms more (2026-12-19, runs of
    the tracking bench's functions alternated with this layout).
    """
    from spore_core.assessment.scoring import ObservedScene, score_candidates

    M, T = len(models), params.iterations
    if params.init_icp_schedule and not frame.remembers:  # the two ICPs share the observed targets
        frame = frame.remembering()
    normals = _observed_normals(frame, params, second_core)
    plane = _frame_plane(frame, params)
    lap("plane")
    if T > 0:  # the policy's clouds take their normals from the image
        normals.result()
        lap("observed_normals")
    candidates, n_observed = _policy_stage(frame, models, T_init, plane, normals.result, params, policy, dev, lap)
    active = n_observed >= params.min_points
    notes = ["" if a else f"too few observed points ({n} < {params.min_points})" for a, n in zip(active, n_observed)]
    observed = lambda: ObservedScene(frame.depth, frame.K, frame.labels, normals.result())  # noqa: E731
    iteration_scores = None
    chosen = np.full(M, T, dtype=np.int64)
    if params.use_scoring and T > 0:
        iteration_scores = score_candidates(observed(), models, candidates)
        chosen = np.argmax(iteration_scores, axis=0).astype(np.int64)  # ties -> the earliest iteration
        lap("scoring")
    chosen = np.where(active, chosen, 0)
    poses = candidates[chosen, np.arange(M)]
    scores = None if iteration_scores is None else iteration_scores[chosen, np.arange(M)]
    if params.polish_icp:
        polished = _polish(frame, models, poses, active, params, normals.result)
        if params.polish_select:  # the chosen iteration's scores are those of the polish's starts
            poses, scores = keep_better_scoring(observed(), models, poses, polished, scores)
        else:  # the scores were those of the starts, not of the returned poses
            poses, scores = polished, None
        lap("icp_polish")
    if params.init_icp_schedule and (T > 0 or not params.polish_icp):  # without steps the polish started there
        from_init = _polish(frame, models, T_init, active, params, normals.result, from_init=True)
        lap("init_icp")
        init_scores = None if iteration_scores is None else iteration_scores[0]
        poses, scores = _with_init_icp(observed(), models, T_init, init_scores, poses, scores, from_init, params)
    # depth cannot tell a pose from its symmetric equivalents; the initial pose (a detector saw the texture) can
    poses = closest_symmetric_poses(T_init, poses, [m.symmetries for m in models])
    plausibility = None
    if params.evaluate_plausibility:
        from spore_core.assessment.plausibility import evaluate_frame

        plausibility = (
            evaluate_frame(frame, registry, poses, plane=plane, n_points=params.plausibility_points).objects
            if plane is not None
            else None
        )
        lap("plausibility")
    return RefineResult(
        poses=poses,
        chosen_iteration=chosen,
        scores=scores,
        iteration_scores=iteration_scores,
        plausibility=plausibility,
        refined_mask=active.copy(),
        notes=notes,
        timings_ms=lap.total(),
        plane=plane,
    )


class SporeRefiner:
    """The learned refiner as a :class:`spore_core.refiner_api.Refiner` backend (name "spore", or "spore_icp"
    with the ICP polish).

    Args:
        weights: safetensors checkpoint (with its ``.json`` sidecar); None = the shipped default.
        device: torch device (e.g. "cpu", "cuda:0").
        params: :class:`RefineParams` (None = its defaults).
        threads: torch intra-op threads for the forward passes (None = leave torch's setting).
        **overrides: :class:`RefineParams` fields replacing those of ``params`` (e.g. ``iterations=5``).
    """

    name = "spore"

    def __init__(
        self,
        weights: str | Path | None = None,
        device: torch.device | str = "cpu",
        params: RefineParams | None = None,
        threads: int | None = None,
        **overrides: Any,
    ) -> None:
        self.device = torch.device(device)
        self.params = replace(params or RefineParams(), **overrides)  # TypeError names an unknown field
        self.name = "spore_icp" if self.params.polish_icp else "spore"
        if threads is not None:
            if threads < 1:
                raise ValueError(f"threads must be >= 1, got {threads}")
            torch.set_num_threads(int(threads))
        self.policy = default_policy(self.device, weights)

    def refine(self, frame: Frame, registry: ObjectRegistry) -> RefineResult:
        """Refine ``frame.init_poses`` of all objects in ``frame`` together."""
        return refine(frame, registry, None, self.params, self.policy, self.device)

    def prefetch_normals(self, frame: Frame, window: tuple[int, int, int, int]) -> PrefetchedNormals:
        """:func:`prefetch_normals` with this backend's margin."""
        return prefetch_normals(frame, window, self.params)
