"""Multi-hypothesis refinement: K starting poses per object, refined as K scenes, the scene-level choice made by
the rendering score with physical plausibility as the scene term.

    backend = with_hypotheses(make_backend("spore_icp", registry), k=4)   # k = 1 returns the backend itself

1. **Hypotheses** (:func:`hypotheses`): per object the initial pose, then the poses a depth image can tell from it
   by a gross rotation about the model's principal axes through its centroid: 180-degree flips that are not
   symmetries of its class, then quarter turns that are not (:func:`spore_core.objects.symmetry.distinct_axis_rotations`,
   each rotation once up to the object's symmetries). An object with fewer than K - 1 of them fills the rest with
   its initial pose. These are the tail of a real detector's init: flips (PoseCNN confuses the ends of
   near-symmetric objects) and lying-versus-standing confusions.
2. **Refinement** (:class:`MultiHypothesisRefiner`): hypothesis set k (the k-th hypothesis of every object) is one
   scene, refined by the wrapped backend as a whole, so the learned backend's surface-distance channel sees a
   consistent scene. The K scenes are K calls of the backend on the same observation
   (:meth:`spore_core.frame.Frame.remembering`): what depends on the observation alone (the observed normals, the
   table plane, the policy's observed clouds, the polish's targets) is computed once, and no scene's plausibility
   is evaluated (the chosen combination is judged once, by :func:`spore_core.refine.frame_refine.refine_frame`).
3. **Choice** (:func:`choose_combination`): every candidate (K per object) is scored by rendering
   (:func:`spore_core.assessment.scoring.score_candidates`: the scores the backend returned with its poses, else
   one call for all); the combination maximises
   ``sum of scores - INTERSECTION_PENALTY x (objects that intersect the table or another object)``, where a
   hypothesis other than the init counts ``HYPOTHESIS_MARGIN`` less (ties keep the detector's pose). The
   penalty exceeds any score difference (scores lie in [0, 1]), so a combination in which objects intersect loses
   against any in which they do not. Search: start from the best-scoring candidate of every object, then best
   improvement by one object's switch at a time until none improves (coordinate ascent; intersections of
   candidate pairs are computed once and cached). Objects the backend did not refine keep hypothesis 0 (their
   initial pose), as with one hypothesis.
"""
from __future__ import annotations

import copy
import time
from dataclasses import dataclass, replace
from typing import Sequence

import numpy as np

from spore_core.frame import Frame
from spore_core.objects.registry import ObjectModel, ObjectRegistry
from spore_core.objects.symmetry import distinct_axis_rotations, principal_axes
from spore_core.refine.api import RefineResult, Refiner

#: hypotheses per object of the ``*_mh`` benchmark rows (``bench/refine.py --hypotheses``)
DEFAULT_HYPOTHESES = 4
#: largest ``refiner.hypotheses``: each hypothesis is one more backend call per frame
MAX_HYPOTHESES = 16
#: score cost of one intersecting object in the choice; > 1 = the largest score difference of one object
INTERSECTION_PENALTY = 2.0
#: score an alternative hypothesis must gain over the initial pose's to be chosen: the init carries what the
#: detector saw (texture), which a depth rendering cannot tell between symmetric equivalents; without it ties
#: went to an alternative at random (15-frame heavy-tail run without it: ADI AUC up, ADD AUC down)
HYPOTHESIS_MARGIN = 0.03
#: model samples per object of the intersection test (as the plausibility classes use)
CHOICE_POINTS = 1024
#: candidates of one object closer than this (metres of translation, degrees of rotation) are one candidate
SAME_POSE_M, SAME_POSE_DEG = 1e-3, 1.0
#: gross rotations of the hypotheses, in this order: flips, then quarter turns
HYPOTHESIS_ANGLES_DEG = (180.0, 90.0, -90.0)


def object_alternatives(model: ObjectModel) -> np.ndarray:
    """(n, 4, 4) object-from-object gross rotations of ``model`` (:data:`HYPOTHESIS_ANGLES_DEG` about its principal
    axes through its centroid, none equal to another or to a symmetry of its class)."""
    axes = principal_axes(model.points, model.symmetry)
    return distinct_axis_rotations(axes, model.centroid, model.symmetries, HYPOTHESIS_ANGLES_DEG)


def hypotheses(init_poses: np.ndarray, models: Sequence[ObjectModel], k: int) -> np.ndarray:
    """(k, M, 4, 4) starting poses: row 0 = ``init_poses`` exactly, row j the j-th alternative of each object
    (``T_init @ F_j``, :func:`object_alternatives`) or its initial pose where it has fewer.

    Args:
        init_poses: (M, 4, 4) camera-from-object initial poses, metres; models: the M objects; k >= 1.
    """
    if not 1 <= k <= MAX_HYPOTHESES:
        raise ValueError(f"hypotheses must be in [1, {MAX_HYPOTHESES}], got {k}")
    T0 = np.asarray(init_poses, dtype=np.float64)
    if T0.shape != (len(models), 4, 4):
        raise ValueError(f"init_poses must be (M={len(models)}, 4, 4), got {T0.shape}")
    out = np.repeat(T0[None], k, axis=0)
    for i, model in enumerate(models):
        alt = object_alternatives(model)[: k - 1]
        out[1: 1 + len(alt), i] = T0[i] @ alt
    return out


def _same_pose(a: np.ndarray, b: np.ndarray) -> bool:
    from spore_core.geometry import rotation_angle

    return (float(np.linalg.norm(a[:3, 3] - b[:3, 3])) < SAME_POSE_M
            and float(np.rad2deg(rotation_angle(a[:3, :3].T @ b[:3, :3]))) < SAME_POSE_DEG)


class _Intersections:
    """Whether object i under candidate a intersects the table, or object j under candidate b (cached)."""

    def __init__(self, models: Sequence[ObjectModel], candidates: np.ndarray, plane: np.ndarray | None,
                 eps: float) -> None:
        from spore_core.assessment.plausibility import sample_model_points

        self.models, self.P, self.eps = models, candidates, eps
        self.pts = np.stack([sample_model_points(models, P, CHOICE_POINTS) for P in candidates])  # (K, M, n, 3)
        if plane is None:
            self.table = np.zeros(candidates.shape[:2], dtype=bool)
        else:
            n = np.asarray(plane[:3], dtype=np.float64)
            height = self.pts @ (n / np.linalg.norm(n)) + plane[3] / np.linalg.norm(n)
            self.table = (height < -eps).any(axis=-1)  # (K, M)
        ctr = 0.5 * (self.pts.min(axis=2) + self.pts.max(axis=2))  # (K, M, 3) bounding spheres
        self.ctr, self.rad = ctr, np.linalg.norm(self.pts - ctr[:, :, None], axis=-1).max(axis=-1)
        self.cache: dict[tuple[int, int, int, int], tuple[bool, bool]] = {}

    def pair(self, i: int, a: int, j: int, b: int) -> tuple[bool, bool]:
        """(i intersects j, j intersects i) under candidates a of i and b of j."""
        key = (i, a, j, b)
        if key not in self.cache:
            from spore_core.scene.surface_distance import scene_contacts

            gap = np.linalg.norm(self.ctr[a, i] - self.ctr[b, j]) - self.rad[a, i] - self.rad[b, j]
            if gap > 2.0 * self.eps:
                hit = (False, False)
            else:
                sc = scene_contacts(np.stack([self.pts[a, i], self.pts[b, j]]), [self.models[i], self.models[j]],
                                    np.stack([self.P[a, i], self.P[b, j]]), None, eps=self.eps,
                                    cutoff_m=2.0 * self.eps)
                hit = tuple(bool(x) for x in (sc.object_distance < -self.eps).any(axis=1))
            self.cache[key] = hit
            self.cache[(j, b, i, a)] = (hit[1], hit[0])
        return self.cache[key]

    def count(self, choice: np.ndarray) -> int:
        """Objects of the combination ``choice`` (M,) that intersect the table or another object."""
        M = len(choice)
        hit = self.table[choice, np.arange(M)].copy()
        for i in range(M):
            for j in range(i + 1, M):
                hi, hj = self.pair(i, int(choice[i]), j, int(choice[j]))
                hit[i] |= hi
                hit[j] |= hj
        return int(hit.sum())


def choose_combination(scores: np.ndarray, candidates: np.ndarray, models: Sequence[ObjectModel],
                       plane: np.ndarray | None, allowed: np.ndarray | None = None, *,
                       eps: float | None = None, max_rounds: int = 32) -> np.ndarray:
    """(M,) candidate index per object of the best combination (see the module docstring).

    Args:
        scores: (K, M) rendering scores in [0, 1] (rows 1.. count :data:`HYPOTHESIS_MARGIN` less); candidates: (K, M, 4, 4) camera-from-object poses, metres.
        models: the M objects; plane: (4,) camera-frame table plane ``[n, d]`` or None (objects only).
        allowed: (K, M) bool candidates that may be chosen (None = all); candidate 0 always may.
        eps: intersection depth, metres (default: the plausibility classes' contact tolerance).
        max_rounds: bound on the switches (each strictly improves the objective).
    """
    from spore_core.scene.surface_distance import DEFAULT_EPS_M

    S = np.asarray(scores, dtype=np.float64).copy()
    K, M = S.shape
    S[1:] -= HYPOTHESIS_MARGIN
    ok = np.ones((K, M), bool) if allowed is None else np.asarray(allowed, bool).copy()
    ok[0] = True
    for i in range(M):  # a candidate equal to an earlier one of the same object adds nothing
        for a in range(1, K):
            ok[a, i] &= not any(ok[b, i] and _same_pose(candidates[a, i], candidates[b, i]) for b in range(a))
    choice = np.argmax(np.where(ok, S, -np.inf), axis=0)
    if M == 0 or ok.sum() == M:
        return choice
    inter = _Intersections(models, np.asarray(candidates, dtype=np.float64), plane,
                           DEFAULT_EPS_M if eps is None else eps)

    def objective(c: np.ndarray) -> float:
        return float(S[c, np.arange(M)].sum()) - INTERSECTION_PENALTY * inter.count(c)

    best = objective(choice)
    for _ in range(max_rounds):
        trial_best, trial = best, None
        for i in range(M):
            for a in np.nonzero(ok[:, i])[0]:
                if a == choice[i]:
                    continue
                c = choice.copy()
                c[i] = a
                value = objective(c)
                if value > trial_best + 1e-12:
                    trial_best, trial = value, c
        if trial is None:
            break
        best, choice = trial_best, trial
    return choice


@dataclass
class MultiHypothesisRefiner:
    """A backend refining ``k`` hypotheses per object (see the module docstring); ``name`` = the base's + "_mh".

    Attributes:
        base: the wrapped :class:`Refiner`; k: hypotheses per object (>= 2; :func:`with_hypotheses` returns the
        base itself for 1).
    """

    base: Refiner
    k: int = DEFAULT_HYPOTHESES

    def __post_init__(self) -> None:
        if not 2 <= self.k <= MAX_HYPOTHESES:
            raise ValueError(f"MultiHypothesisRefiner needs k in [2, {MAX_HYPOTHESES}], got {self.k}")
        self.name = f"{getattr(self.base, 'name', '?')}_mh"
        self._scenes = _without_plausibility(self.base)

    def refine(self, frame: Frame, registry: ObjectRegistry) -> RefineResult:
        """Refine the K hypothesis scenes of ``frame`` with the base backend and choose per object."""
        t_call = time.perf_counter()
        models = [registry[int(i)] for i in frame.object_ids]
        M = len(models)
        H = hypotheses(frame.init_poses, models, self.k)
        shared = frame.remembering()
        results = [self._scenes.refine(shared.with_poses(H[k]), registry) for k in range(self.k)]
        first = results[0]
        if M == 0:
            return first
        t0 = time.perf_counter()
        P = np.stack([np.asarray(r.poses, dtype=np.float64) for r in results])  # (K, M, 4, 4)
        refined = np.stack([np.ones(M, bool) if r.refined_mask is None else np.asarray(r.refined_mask, bool)
                            for r in results])  # (K, M)
        allowed = refined & refined[0]  # an object the backend left (in its own scene or at its init) keeps row 0
        if all(r.scores is not None for r in results):  # of the poses returned (refine.api.RefineResult)
            scores = np.stack([np.asarray(r.scores, dtype=np.float64).reshape(M) for r in results])
        else:
            from spore_core.assessment.scoring import score_candidates

            scores = score_candidates(frame, models, P)
        plane = first.plane if first.plane is not None else _fit_plane(frame)
        choice = choose_combination(scores, P, models, plane, allowed)
        idx = np.arange(M)
        timings: dict[str, float] = {}
        for r in results:
            for stage, ms in r.timings_ms.items():
                timings[stage] = timings.get(stage, 0.0) + ms
        timings["hypothesis_choice"] = 1e3 * (time.perf_counter() - t0)
        timings["total"] = 1e3 * (time.perf_counter() - t_call)  # the K backend calls and the choice
        chosen_it = np.stack([np.asarray(r.chosen_iteration, dtype=np.int64).reshape(M) for r in results])
        notes = [results[c].notes[i] if len(results[c].notes) == M else "" for i, c in enumerate(choice)]
        return RefineResult(poses=P[choice, idx], chosen_iteration=chosen_it[choice, idx],
                            scores=scores[choice, idx], refined_mask=refined[choice, idx], notes=notes,
                            timings_ms=timings, plane=first.plane, hypothesis=choice.astype(np.int64))


def _without_plausibility(base: Refiner) -> Refiner:
    """``base``, or a copy of it that does not evaluate plausibility (a learned backend's
    ``params.evaluate_plausibility``): the K scenes' records would be thrown away."""
    params = getattr(base, "params", None)
    if not getattr(params, "evaluate_plausibility", False):
        return base
    quiet = copy.copy(base)
    quiet.params = replace(params, evaluate_plausibility=False)
    return quiet


def _fit_plane(frame: Frame) -> np.ndarray | None:
    """(4,) RANSAC table plane of ``frame`` (what the plausibility classes judge against), or None."""
    from spore_core.scene.plane import fit_plane

    fit = fit_plane(frame.depth, frame.K, frame.labels, 0)
    return np.asarray(fit.plane, dtype=np.float64) if fit.ok else None


def with_hypotheses(backend: Refiner, k: int) -> Refiner:
    """``backend`` itself for ``k`` = 1 (today's behaviour, bit for bit), else a :class:`MultiHypothesisRefiner`."""
    if not 1 <= int(k) <= MAX_HYPOTHESES:
        raise ValueError(f"hypotheses must be in [1, {MAX_HYPOTHESES}], got {k}")
    return backend if int(k) == 1 else MultiHypothesisRefiner(backend, int(k))
