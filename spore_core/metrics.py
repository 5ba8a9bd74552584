"""Pose-error metrics and their summaries (ADD, ADI / ADD-S, AD, VOCap AUC, AD recall).

One small function per metric, named as in the papers:

- ADD (Hinterstoisser et al., ACCV 2012): mean distance between corresponding model points under the two poses.
- ADI / ADD-S (Hinterstoisser et al. 2012; Xiang et al., PoseCNN, RSS 2018): mean distance from each point under
  the estimate to the *nearest* point under the ground truth; invariant to the object's symmetries.
- AD: ADI for symmetric objects, ADD otherwise. On YCB-Video the convention (PoseCNN, SporeAgent) is ADI for ids
  13, 16, 19, 20, 21 only (:data:`YCBV_AD_SYMMETRIC_IDS`), so ``ad`` takes the choice explicitly.
- AUC: the YCB-Video toolbox's VOCap area under the accuracy-threshold curve up to 10 cm, in percent.
- Recall: share of objects whose error is below a fraction of the object diameter (LINEMOD style, 0.1d etc.).

All distances are metres; all summaries are percent.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Iterable, Mapping, Sequence

import numpy as np
from scipy.spatial import cKDTree

from spore_core.geometry import transform_points
from spore_core.objects.registry import ObjectModel, ObjectRegistry

#: YCB-Video ids evaluated with ADI inside AD (bowl, wood block, the two clamps, foam brick), as PoseCNN does.
YCBV_AD_SYMMETRIC_IDS = frozenset({13, 16, 19, 20, 21})

#: the YCB-Video toolbox's AUC upper threshold, metres.
AUC_MAX_THRESHOLD_M = 0.1

#: diameter fractions of the AD recall columns (column suffix -> fraction).
RECALL_FRACTIONS = {"01d": 0.1, "005d": 0.05, "002d": 0.02}


def _check_pose(T: np.ndarray, name: str) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{name} must be a (4, 4) pose, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{name} contains non-finite values")
    return T


def _check_points(points: np.ndarray) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {points.shape}")
    if len(points) == 0:
        raise ValueError("points must not be empty (an error over zero model points is undefined)")
    return points


def add(T_est: np.ndarray, T_gt: np.ndarray, points: np.ndarray) -> float:
    """ADD: mean distance of corresponding model points, metres.

    Args:
        T_est: (4, 4) estimated camera-from-object pose, metres.
        T_gt: (4, 4) ground-truth camera-from-object pose, metres.
        points: (N, 3) model points in the object frame, metres (N >= 1).
    """
    T_est, T_gt, points = _check_pose(T_est, "T_est"), _check_pose(T_gt, "T_gt"), _check_points(points)
    return float(np.linalg.norm(transform_points(T_est, points) - transform_points(T_gt, points), axis=-1).mean())


def adi(T_est: np.ndarray, T_gt: np.ndarray, points: np.ndarray) -> float:
    """ADI (ADD-S): mean distance from each estimated point to the nearest ground-truth point, metres.

    Args: as :func:`add`. Always <= ADD (the corresponding point is one candidate of the nearest-neighbour search).
    """
    T_est, T_gt, points = _check_pose(T_est, "T_est"), _check_pose(T_gt, "T_gt"), _check_points(points)
    p_est = transform_points(T_est, points)
    p_gt = transform_points(T_gt, points)
    dist, _ = cKDTree(p_gt).query(p_est, k=1)
    return float(np.mean(dist))


def ad(T_est: np.ndarray, T_gt: np.ndarray, model: ObjectModel, symmetric: bool | None = None) -> float:
    """AD: ADI when the object counts as symmetric, ADD otherwise, metres.

    Args:
        T_est, T_gt: (4, 4) poses as in :func:`add`.
        model: the object (its ``points`` are used).
        symmetric: whether to use ADI; None uses ``model.is_symmetric``. Pass
            ``model.id in YCBV_AD_SYMMETRIC_IDS`` for YCB-Video-comparable numbers.
    """
    sym = model.is_symmetric if symmetric is None else bool(symmetric)
    return adi(T_est, T_gt, model.points) if sym else add(T_est, T_gt, model.points)


@dataclass
class PoseErrors:
    """Per-object errors of one method over a set of objects (all arrays (M,), metres except ids)."""

    object_ids: np.ndarray
    diameters: np.ndarray
    add: np.ndarray
    adi: np.ndarray
    ad: np.ndarray

    @staticmethod
    def concatenate(parts: Sequence["PoseErrors"]) -> "PoseErrors":
        """Join errors of several frames into one set."""
        if not parts:
            empty = np.zeros(0)
            return PoseErrors(np.zeros(0, dtype=np.int64), empty, empty, empty, empty)
        return PoseErrors(
            object_ids=np.concatenate([p.object_ids for p in parts]).astype(np.int64),
            diameters=np.concatenate([p.diameters for p in parts]),
            add=np.concatenate([p.add for p in parts]),
            adi=np.concatenate([p.adi for p in parts]),
            ad=np.concatenate([p.ad for p in parts]),
        )


def pose_errors(
    T_est: np.ndarray,
    T_gt: np.ndarray,
    object_ids: Iterable[int],
    registry: ObjectRegistry | Mapping[int, ObjectModel],
    ad_symmetric_ids: Iterable[int] | None = None,
) -> PoseErrors:
    """ADD, ADI and AD of a batch of objects (e.g. all objects of a frame).

    Args:
        T_est: (M, 4, 4) estimated poses, metres.
        T_gt: (M, 4, 4) ground-truth poses, metres.
        object_ids: (M,) ids of the objects, looked up in ``registry``.
        registry: id -> model.
        ad_symmetric_ids: ids using ADI inside AD; None uses each model's ``is_symmetric``.
    """
    T_est = np.asarray(T_est, dtype=np.float64)
    T_gt = np.asarray(T_gt, dtype=np.float64)
    ids = np.asarray(list(object_ids), dtype=np.int64)
    if T_est.ndim != 3 or T_est.shape[1:] != (4, 4) or T_est.shape != T_gt.shape or len(ids) != len(T_est):
        raise ValueError(
            f"expected T_est and T_gt of shape (M, 4, 4) and M ids, got {T_est.shape}, {T_gt.shape}, {len(ids)} ids"
        )
    sym_ids = None if ad_symmetric_ids is None else {int(i) for i in ad_symmetric_ids}
    n = len(ids)
    out = {k: np.zeros(n) for k in ("add", "adi", "ad")}
    diameters = np.zeros(n)
    for i, obj_id in enumerate(ids):
        model = registry[int(obj_id)]
        diameters[i] = model.diameter
        out["add"][i] = add(T_est[i], T_gt[i], model.points)
        out["adi"][i] = adi(T_est[i], T_gt[i], model.points)
        sym = model.is_symmetric if sym_ids is None else int(obj_id) in sym_ids
        out["ad"][i] = out["adi"][i] if sym else out["add"][i]
    return PoseErrors(object_ids=ids, diameters=diameters, **out)


def vocap(rec: np.ndarray, prec: np.ndarray) -> float:
    """The YCB-Video toolbox's ``VOCap``: area under a monotone accuracy curve, as a fraction in [0, 1].

    Args:
        rec: (n,) sorted errors in metres with errors above the threshold set to inf (the toolbox's naming).
        prec: (n,) cumulative accuracy at each sorted error.
    Returns the area up to 0.1 m times 10 (so a perfect method scores 1).
    """
    rec = np.asarray(rec, dtype=np.float64)
    prec = np.asarray(prec, dtype=np.float64)
    keep = np.isfinite(rec)
    rec, prec = rec[keep], prec[keep]
    if len(rec) == 0:  # every error above the threshold (the toolbox would index an empty array here)
        return 0.0
    mrec = np.concatenate([[0.0], rec, [AUC_MAX_THRESHOLD_M]])
    mpre = np.concatenate([[0.0], prec, [prec[-1]]])
    mpre = np.maximum.accumulate(mpre)  # "for i = 2:numel(mpre), mpre(i) = max(mpre(i), mpre(i-1))"
    i = np.nonzero(mrec[1:] != mrec[:-1])[0] + 1
    return float(np.sum((mrec[i] - mrec[i - 1]) * mpre[i]) * 10.0)


def auc(errors_m: np.ndarray, max_threshold: float = AUC_MAX_THRESHOLD_M) -> float:
    """Area under the accuracy-threshold curve up to ``max_threshold``, percent (YCB-Video toolbox VOCap).

    The toolbox sorts the errors, marks those above ``max_threshold`` as inf, takes the cumulative accuracy
    ``(1..n) / n`` and integrates it with :func:`vocap`. All-zero errors give 100, all errors above the
    threshold give 0.

    Args:
        errors_m: (n,) errors in metres (n >= 1), finite and non-negative.
        max_threshold: upper threshold in metres; the toolbox uses 0.1 (its ``* 10`` normalisation assumes it,
            so other values are rescaled here to keep 100 as the maximum).
    """
    errors = np.asarray(errors_m, dtype=np.float64).ravel()
    if len(errors) == 0:
        raise ValueError("auc of an empty error list is undefined")
    if not np.all(np.isfinite(errors)) or np.any(errors < 0):
        raise ValueError("errors must be finite and non-negative metres")
    if not max_threshold > 0:
        raise ValueError(f"max_threshold must be positive, got {max_threshold}")
    # Scale so that the toolbox's fixed 0.1 m axis maps onto [0, max_threshold].
    d = np.sort(errors) * (AUC_MAX_THRESHOLD_M / max_threshold)
    d[d > AUC_MAX_THRESHOLD_M] = np.inf
    accuracy = np.arange(1, len(d) + 1) / len(d)
    return 100.0 * vocap(d, accuracy)


def mean_class_auc(
    errors_m: np.ndarray, class_ids: np.ndarray, max_threshold: float = AUC_MAX_THRESHOLD_M
) -> float:
    """Mean over classes of the per-class :func:`auc`, percent (how the YCB-Video tables average).

    Args:
        errors_m: (n,) errors in metres.
        class_ids: (n,) class (object) id of each error.
    """
    errors = np.asarray(errors_m, dtype=np.float64).ravel()
    classes = np.asarray(class_ids).ravel()
    if errors.shape != classes.shape:
        raise ValueError(f"errors {errors.shape} and class_ids {classes.shape} must have the same length")
    if len(errors) == 0:
        raise ValueError("mean_class_auc of an empty error list is undefined")
    return float(np.mean([auc(errors[classes == c], max_threshold) for c in np.unique(classes)]))


def recall(errors_m: np.ndarray, diameters_m: np.ndarray, frac: float) -> float:
    """Share of objects with ``error < frac * diameter``, percent (LINEMOD-style AD recall).

    Args:
        errors_m: (n,) errors in metres.
        diameters_m: (n,) object diameters in metres.
        frac: diameter fraction, e.g. 0.1, 0.05, 0.02.
    """
    errors = np.asarray(errors_m, dtype=np.float64).ravel()
    diam = np.asarray(diameters_m, dtype=np.float64).ravel()
    if errors.shape != diam.shape:
        raise ValueError(f"errors {errors.shape} and diameters {diam.shape} must have the same length")
    if len(errors) == 0:
        raise ValueError("recall of an empty error list is undefined")
    if not frac > 0:
        raise ValueError(f"frac must be positive, got {frac}")
    return float(100.0 * np.mean(errors < frac * diam))


def share_above(errors_m: np.ndarray, diameters_m: np.ndarray, frac: float) -> float:
    """Share of objects with ``error > frac * diameter``, percent: the failures a :func:`recall` counts the other
    way (``share_above(ad, d, 0.1)``: objects with AD above 0.1 d, the benchmark's tail column).

    Args:
        errors_m: (n,) errors in metres; diameters_m: (n,) object diameters in metres; frac: diameter fraction.
    """
    errors = np.asarray(errors_m, dtype=np.float64).ravel()
    diam = np.asarray(diameters_m, dtype=np.float64).ravel()
    if errors.shape != diam.shape or len(errors) == 0:
        raise ValueError(f"need as many errors {errors.shape} as diameters {diam.shape}, at least one")
    if not frac > 0:
        raise ValueError(f"frac must be positive, got {frac}")
    return float(100.0 * np.mean(errors > frac * diam))


@dataclass
class MethodMetrics:
    """The accuracy columns of one method's benchmark row (all percent)."""

    add_auc: float
    ad_auc: float
    adi_auc: float
    ad_recall_01d: float
    ad_recall_005d: float
    ad_recall_002d: float

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


def summarize(errors: PoseErrors, per_class: bool = True) -> dict[str, float]:
    """The accuracy columns of one method over a set of objects.

    Args:
        errors: per-object errors (see :func:`pose_errors`).
        per_class: AUCs as the mean over object classes (YCB-Video tables) if True, else pooled over objects.
    Returns:
        dict with add_auc, ad_auc, adi_auc, ad_recall_01d, ad_recall_005d, ad_recall_002d, in percent.
    """
    if len(errors.add) == 0:
        raise ValueError("cannot summarize zero objects")

    def area(e: np.ndarray) -> float:
        return mean_class_auc(e, errors.object_ids) if per_class else auc(e)

    return MethodMetrics(
        add_auc=area(errors.add),
        ad_auc=area(errors.ad),
        adi_auc=area(errors.adi),
        **{f"ad_recall_{k}": recall(errors.ad, errors.diameters, f) for k, f in RECALL_FRACTIONS.items()},
    ).as_dict()
