"""Multi-hypothesis refinement: K starting poses per object, refined as K scenes, the scene-level choice made by
the rendering score with physical plausibility as the scene term.

    backend = with_hypotheses(make_backend("spore_icp", registry), k=4)   # k = 1 returns the backend itself

1. **Hypotheses** (:func:`hypotheses`): per object the initial pose, then the poses a depth image can tell from it
   by a gross rotation about the model's principal axes through its centroid: 180-degree flips that are not
   symmetries of its class, then quarter turns that are not
   (:func:`spore_core.objects.symmetry.distinct_axis_rotations`, each rotation once up to the object's symmetries).
   An object with fewer than K - 1 of them fills the rest with its initial pose. These are the tail of a real
   detector's init: flips (PoseCNN confuses the ends of near-symmetric objects) and lying-versus-standing
   confusions.
2. **Refinement** (:class:`MultiHypothesisRefiner`): hypothesis set k (the k-th hypothesis of every object) is one
   scene, refined by the wrapped backend as a whole, so the learned backend's surface-distance channel sees a
   consistent scene. The K scenes are K calls of the backend on the same observation
   (:meth:`spore_core.frame.Frame.remembering`): what depends on the observation alone (the observed normals, the
   table plane, the policy's observed clouds, the polish's targets) is computed once, and no scene's plausibility
   is evaluated (the chosen combination is judged once, by :func:`spore_core.refine.frame_refine.refine_frame`).
3. **Choice** (:func:`choose_combination`): every candidate (K per object) is scored by rendering
   (:func:`spore_core.assessment.scoring.score_candidates`: the scores the backend returned with its poses, else
   one call for all); every object takes the candidate of the highest ``score - INTERSECTION_PENALTY x
   (intersects the table or a fixed object)``, where a hypothesis other than the init counts
   ``HYPOTHESIS_MARGIN`` less (ties keep the detector's pose). A fixed object is one whose hypotheses all
   refined to one pose: every start agrees on it and it is in every combination, so an intersection with it, as
   with the observed table, is the candidate's own doing. The penalty exceeds any score difference (scores lie
   in [0, 1]), so such a candidate loses against any that is clear of them. An object with a choice, or one the
   backend left at its init (the detector's pose, never fitted to the depth), penalises no other: its pose may
   be the wrong one, and a wrongly placed neighbour would otherwise push an object off its best-scoring pose (a
   YCB-V cracker box that intersected a neighbour at its init and after every refinement was flipped to a pose
   scoring 0.48-0.64 over the one at 0.86). With the pair terms confined to fixed objects the choice is one per
   object. Objects the backend did not refine keep hypothesis 0 (their initial pose), as with one hypothesis.
4. **Return**: each chosen pose as its symmetric equivalent nearest the initial pose, or nearest the detector's
   own hypothesis where one of those was chosen (:func:`spore_core.objects.symmetry.closest_symmetric_poses`). A
   flip or quarter turn of the init that converged to the object's geometry often ends at an equivalent far from
   the detector's pose (a can standing up from a quarter turn, turned about its axis by whatever the ICP left):
   the same geometry, but not the pose the detector, which saw the texture, would give.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from spore_core.frame import Frame
from spore_core.objects.registry import ObjectModel, ObjectRegistry
from spore_core.objects.symmetry import closest_symmetric_poses, distinct_axis_rotations, principal_axes
from spore_core.refiner_api import Refiner, RefineResult

#: hypotheses per object of the ``*_mh`` benchmark rows (``bench/refine.py --hypotheses``)
DEFAULT_HYPOTHESES = 4
#: largest ``refiner.hypotheses``: each hypothesis is one more backend call per frame
MAX_HYPOTHESES = 16
#: score cost of a candidate that intersects the table or a fixed object; > 1 = the largest score difference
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


def _given_rows(given: np.ndarray | None, m: int) -> np.ndarray:
    """(M, J) bool: which of the detector's further hypotheses ``given`` (M, J, 4, 4) are poses (finite; NaN rows
    pad an object that has fewer); (M, 0) for None."""
    return np.zeros((m, 0), bool) if given is None else np.isfinite(given).all(axis=(-2, -1))


def hypotheses(
    init_poses: np.ndarray, models: Sequence[ObjectModel], k: int, given: np.ndarray | None = None
) -> np.ndarray:
    """(k, M, 4, 4) starting poses: row 0 = ``init_poses`` exactly, then each object's ``given`` poses (a detector's
    other hypotheses), then its alternatives (``T_init @ F_j``, :func:`object_alternatives`), then its initial
    pose where it has fewer.

    Args:
        init_poses: (M, 4, 4) camera-from-object initial poses, metres; models: the M objects; k >= 1.
        given: (M, J, 4, 4) further starting poses, NaN where an object has fewer (``Frame.init_alternatives``),
            or None.
    """
    if not 1 <= k <= MAX_HYPOTHESES:
        raise ValueError(f"hypotheses must be in [1, {MAX_HYPOTHESES}], got {k}")
    T0 = np.asarray(init_poses, dtype=np.float64)
    if T0.shape != (len(models), 4, 4):
        raise ValueError(f"init_poses must be (M={len(models)}, 4, 4), got {T0.shape}")
    out = np.repeat(T0[None], k, axis=0)
    given = None if given is None else np.asarray(given, dtype=np.float64)
    finite = _given_rows(given, len(models))
    for i, model in enumerate(models):
        own = [] if given is None else list(given[i][finite[i]])
        starts = (own + list(T0[i] @ object_alternatives(model)))[: k - 1]
        if starts:
            out[1 : 1 + len(starts), i] = np.stack(starts)
    return out


def _same_pose(a: np.ndarray, b: np.ndarray) -> bool:
    from spore_core.geometry import rotation_angle

    return (
        float(np.linalg.norm(a[:3, 3] - b[:3, 3])) < SAME_POSE_M
        and float(np.rad2deg(rotation_angle(a[:3, :3].T @ b[:3, :3]))) < SAME_POSE_DEG
    )


def _intersecting(
    models: Sequence[ObjectModel],
    candidates: np.ndarray,
    ok: np.ndarray,
    fixed: np.ndarray,
    plane: np.ndarray | None,
    eps: float,
) -> np.ndarray:
    """(K, M) bool: candidate a of object i intersects the table, or (i with a choice) the candidate 0 of a
    ``fixed`` object, by more than ``eps`` metres; False where ``ok`` is False.

    Args:
        models: the M objects; candidates: (K, M, 4, 4) camera-from-object poses, metres; ok: (K, M) bool
            candidates that may be chosen; fixed: (M,) bool objects whose one candidate is candidate 0;
            plane: (4,) camera-frame table plane ``[n, d]`` or None.
    """
    from spore_core.assessment.plausibility import sample_model_points
    from spore_core.scene.surface_distance import scene_contacts

    pts = np.stack([sample_model_points(models, P, CHOICE_POINTS) for P in candidates])  # (K, M, n, 3)
    hit = np.zeros(ok.shape, dtype=bool)
    if plane is not None:
        n = np.asarray(plane[:3], dtype=np.float64)
        height = pts @ (n / np.linalg.norm(n)) + plane[3] / np.linalg.norm(n)
        hit = (height < -eps).any(axis=-1)
    ctr = 0.5 * (pts.min(axis=2) + pts.max(axis=2))  # (K, M, 3) bounding spheres
    rad = np.linalg.norm(pts - ctr[:, :, None], axis=-1).max(axis=-1)
    for a, i in zip(*np.nonzero(ok & (ok.sum(axis=0) > 1))):  # one candidate: its flag is in every combination
        for j in np.nonzero(fixed)[0]:
            if hit[a, i] or np.linalg.norm(ctr[a, i] - ctr[0, j]) - rad[a, i] - rad[0, j] > 2.0 * eps:
                continue
            sc = scene_contacts(
                np.stack([pts[a, i], pts[0, j]]),
                [models[i], models[j]],
                np.stack([candidates[a, i], candidates[0, j]]),
                None,
                eps=eps,
                cutoff_m=2.0 * eps,
            )
            hit[a, i] = bool((sc.object_distance < -eps).any())
    return hit & ok


def choose_combination(
    scores: np.ndarray,
    candidates: np.ndarray,
    models: Sequence[ObjectModel],
    plane: np.ndarray | None,
    allowed: np.ndarray | None = None,
    *,
    eps: float | None = None,
) -> np.ndarray:
    """(M,) candidate index per object of the best combination (see the module docstring).

    Args:
        scores: (K, M) rendering scores in [0, 1] (rows 1.. count :data:`HYPOTHESIS_MARGIN` less);
            candidates: (K, M, 4, 4) camera-from-object poses, metres.
        models: the M objects; plane: (4,) camera-frame table plane ``[n, d]`` or None (objects only).
        allowed: (K, M) bool candidates that may be chosen (None = all); candidate 0 always may, an object
            with no other is one the backend left at its init.
        eps: intersection depth, metres (default: the plausibility classes' contact tolerance).
    """
    from spore_core.scene.surface_distance import DEFAULT_EPS_M

    S = np.asarray(scores, dtype=np.float64).copy()
    K, M = S.shape
    S[1:] -= HYPOTHESIS_MARGIN
    ok = np.ones((K, M), bool) if allowed is None else np.asarray(allowed, bool).copy()
    ok[0] = True
    refined = ok[1:].any(axis=0)  # (M,) hypotheses beyond the init were refined (not left at the init)
    for i in range(M):  # a candidate equal to an earlier one of the same object adds nothing
        for a in range(1, K):
            ok[a, i] &= not any(ok[b, i] and _same_pose(candidates[a, i], candidates[b, i]) for b in range(a))
    if M > 0 and ok.sum() > M:
        fixed = refined & (ok.sum(axis=0) == 1)  # every hypothesis refined to one pose
        S -= INTERSECTION_PENALTY * _intersecting(
            models, np.asarray(candidates, dtype=np.float64), ok, fixed, plane, DEFAULT_EPS_M if eps is None else eps
        )
    return np.argmax(np.where(ok, S, -np.inf), axis=0)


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
        self.name = method_name(str(getattr(self.base, "name", "?")), self.k)
        self._scenes = _without_plausibility(self.base)

    def refine(self, frame: Frame, registry: ObjectRegistry) -> RefineResult:
        """Refine the K hypothesis scenes of ``frame`` with the base backend and choose per object."""
        t_call = time.perf_counter()
        models = [registry[int(i)] for i in frame.object_ids]
        M = len(models)
        H = hypotheses(frame.init_poses, models, self.k, frame.init_alternatives)
        shared = frame.remembering()
        results = [self._scenes.refine(shared.with_poses(H[k]), registry) for k in range(self.k)]
        first = results[0]
        if M == 0:
            return first
        t0 = time.perf_counter()
        P = np.stack([np.asarray(r.poses, dtype=np.float64) for r in results])  # (K, M, 4, 4)
        refined = np.stack(
            [np.ones(M, bool) if r.refined_mask is None else np.asarray(r.refined_mask, bool) for r in results]
        )  # (K, M)
        allowed = refined & refined[0]  # an object the backend left (in its own scene or at its init) keeps row 0
        if all(r.scores is not None for r in results):  # of the poses returned (refiner_api.RefineResult)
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
        return RefineResult(
            poses=closest_symmetric_poses(
                _detector_starts(frame, H, choice), P[choice, idx], [m.symmetries for m in models]
            ),
            chosen_iteration=chosen_it[choice, idx],
            scores=scores[choice, idx],
            refined_mask=refined[choice, idx],
            notes=notes,
            timings_ms=timings,
            plane=first.plane,
            hypothesis=choice.astype(np.int64),
        )


def _detector_starts(frame: Frame, H: np.ndarray, choice: np.ndarray) -> np.ndarray:
    """(M, 4, 4) per object the detector's own start of its chosen hypothesis: the start itself where it is one of
    the detector's further hypotheses (``frame.init_alternatives``, rows 1.. of :func:`hypotheses`), else the
    initial pose (a flip or quarter turn of it is no pose the detector gave).

    Args:
        H: (K, M, 4, 4) the starting poses; choice: (M,) the chosen row per object.
    """
    n_given = _given_rows(frame.init_alternatives, H.shape[1]).sum(axis=1)
    idx = np.arange(H.shape[1])
    return np.where(((choice >= 1) & (choice <= n_given))[:, None, None], H[choice, idx], H[0])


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


def method_name(backend: str, k: int) -> str:
    """The name of backend ``backend`` refining ``k`` hypotheses per object: its own for 1, else with "_mh" (the
    ``*_mh`` rows of ``bench/refine.py``, :attr:`MultiHypothesisRefiner.name`)."""
    return backend if int(k) == 1 else f"{backend}_mh"


def with_hypotheses(backend: Refiner, k: int) -> Refiner:
    """``backend`` itself for ``k`` = 1 (today's behaviour, bit for bit), else a :class:`MultiHypothesisRefiner`."""
    if not 1 <= int(k) <= MAX_HYPOTHESES:
        raise ValueError(f"hypotheses must be in [1, {MAX_HYPOTHESES}], got {k}")
    return backend if int(k) == 1 else MultiHypothesisRefiner(backend, int(k))
