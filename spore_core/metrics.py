"""Pose-error metrics and their summaries (ADD, ADI / ADD-S, AD, MSSD, MSPD, VOCap AUC, AD recall, BOP AR).

One small function per metric, named as in the papers:

- ADD (Hinterstoisser et al., ACCV 2012): mean distance between corresponding model points under the two poses.
- ADI / ADD-S (Hinterstoisser et al. 2012; Xiang et al., PoseCNN, RSS 2018): mean distance from each point under
  the estimate to the *nearest* point under the ground truth; invariant to the object's symmetries.
- AD: ADI for symmetric objects, ADD otherwise. On YCB-Video the convention (PoseCNN, SporeAgent) is ADI for ids
  13, 16, 19, 20, 21 only (:data:`YCBV_AD_SYMMETRIC_IDS`), so ``ad`` takes the choice explicitly.
- MSSD / MSPD (Hodan et al., BOP challenge 2019; bop_toolkit ``pose_error.py``): the largest distance of a model
  vertex under the two poses, in 3D (metres) or projected into the image (pixels), minimised over the object's
  symmetry transforms.
- AUC: the YCB-Video toolbox's VOCap area under the accuracy-threshold curve up to 10 cm, in percent.
- Recall: share of objects whose error is below a fraction of the object diameter (LINEMOD style, 0.1d etc.).
- AR (BOP 2019): recall averaged over the correctness thresholds :data:`BOP19_MSSD_FRACTIONS` (of the diameter)
  and :data:`BOP19_MSPD_PIXELS` (at a 640 px wide image), in percent.

All distances are metres, projected distances pixels; all summaries are percent.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass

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

#: BOP 2019 MSSD correctness thresholds, fractions of the object diameter (0.05, 0.10, ..., 0.50; the values of
#: bop_toolkit's ``np.arange(0.05, 0.51, 0.05)``)
BOP19_MSSD_FRACTIONS = np.arange(0.05, 0.51, 0.05)

#: BOP 2019 MSPD correctness thresholds, pixels of an image :data:`BOP_REFERENCE_WIDTH_PX` wide (5, 10, ..., 50)
BOP19_MSPD_PIXELS = np.arange(5, 51, 5).astype(np.float64)

#: image width the MSPD thresholds are given for; an image w pixels wide uses ``r * w / 640``
BOP_REFERENCE_WIDTH_PX = 640.0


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


def _symmetric_poses(T_gt: np.ndarray, symmetries: np.ndarray) -> np.ndarray:
    """(S, 4, 4) ground-truth poses under each symmetry: ``T_gt @ S`` (the symmetries map the object onto itself)."""
    syms = np.asarray(symmetries, dtype=np.float64)
    if syms.ndim != 3 or syms.shape[1:] != (4, 4) or len(syms) == 0:
        raise ValueError(f"symmetries must have shape (S, 4, 4) with S >= 1, got {syms.shape}")
    return T_gt @ syms


#: points of the strided subset whose distances bound each symmetry's error from below in :func:`mssd` / :func:`mspd`
_PROBE_POINTS = 64


def _min_over_symmetries(
    p_est: np.ndarray, T_sym: np.ndarray, points: np.ndarray, image: Callable[[np.ndarray], np.ndarray]
) -> float:
    """min over the (S, 4, 4) ``T_sym`` of the largest distance between ``p_est`` (N, D) and
    ``image(T_sym @ points)``: exact, with the symmetries taken in the order of a lower bound (the largest distance
    over a strided subset of the points) and stopped once that bound reaches the best error found."""

    def worst(T: np.ndarray, sel: slice) -> np.ndarray:  # (s,) largest distance over points[sel]
        return np.linalg.norm(image(transform_points(T, points[sel])) - p_est[sel], axis=-1).max(axis=-1)

    if len(T_sym) == 1:
        return float(worst(T_sym, slice(None))[0])
    bound = worst(T_sym, slice(None, None, max(1, len(points) // _PROBE_POINTS)))
    best = np.inf
    for k in np.argsort(bound, kind="stable"):
        if bound[k] >= best:
            break
        best = min(best, float(worst(T_sym[k : k + 1], slice(None))[0]))
    return best


def mssd(T_est: np.ndarray, T_gt: np.ndarray, points: np.ndarray, symmetries: np.ndarray) -> float:
    """MSSD (maximum symmetry-aware surface distance): ``min_S max_x |T_est x - T_gt S x|``, metres.

    Args:
        T_est, T_gt: (4, 4) estimated / ground-truth camera-from-object poses, metres.
        points: (N, 3) model vertices in the object frame, metres (BOP uses the mesh vertices; the distance is
            convex in x, so the vertices give the largest distance over the whole surface).
        symmetries: (S, 4, 4) object-from-object transforms mapping the model onto itself, identity included
            (``ObjectModel.symmetries``).
    """
    T_est, T_gt, points = _check_pose(T_est, "T_est"), _check_pose(T_gt, "T_gt"), _check_points(points)
    return _min_over_symmetries(
        transform_points(T_est, points), _symmetric_poses(T_gt, symmetries), points, lambda p: p
    )


def _project(K: np.ndarray, p_cam: np.ndarray) -> np.ndarray:
    """(..., N, 2) pixel coordinates of (..., N, 3) camera-frame points under the (3, 3) intrinsics ``K``."""
    uvw = p_cam @ K.T
    return uvw[..., :2] / uvw[..., 2:]


def mspd(T_est: np.ndarray, T_gt: np.ndarray, points: np.ndarray, symmetries: np.ndarray, K: np.ndarray) -> float:
    """MSPD (maximum symmetry-aware projection distance): ``min_S max_x |proj(T_est x) - proj(T_gt S x)|``, pixels.

    Args:
        T_est, T_gt, points, symmetries: as :func:`mssd`.
        K: (3, 3) camera intrinsics, pixels (the points must lie in front of the camera under both poses).
    """
    T_est, T_gt, points = _check_pose(T_est, "T_est"), _check_pose(T_gt, "T_gt"), _check_points(points)
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must be (3, 3), got {K.shape}")
    return _min_over_symmetries(
        _project(K, transform_points(T_est, points)),
        _symmetric_poses(T_gt, symmetries),
        points,
        lambda p: _project(K, p),
    )


@dataclass
class PoseErrors:
    """Per-object errors of one method over a set of objects (all arrays (M,), metres except ids).

    ``mssd`` (metres), ``mspd`` (pixels) and ``image_widths`` (pixels, of each object's image) are None when the
    errors were computed without the camera (:func:`pose_errors` without ``K``).
    """

    object_ids: np.ndarray
    diameters: np.ndarray
    add: np.ndarray
    adi: np.ndarray
    ad: np.ndarray
    mssd: np.ndarray | None = None
    mspd: np.ndarray | None = None
    image_widths: np.ndarray | None = None

    @staticmethod
    def concatenate(parts: Sequence[PoseErrors]) -> PoseErrors:
        """Join errors of several frames into one set (MSSD / MSPD only when every part has them)."""
        if not parts:
            empty = np.zeros(0)
            return PoseErrors(np.zeros(0, dtype=np.int64), empty, empty, empty, empty)
        bop = all(p.mssd is not None for p in parts)
        return PoseErrors(
            object_ids=np.concatenate([p.object_ids for p in parts]).astype(np.int64),
            diameters=np.concatenate([p.diameters for p in parts]),
            add=np.concatenate([p.add for p in parts]),
            adi=np.concatenate([p.adi for p in parts]),
            ad=np.concatenate([p.ad for p in parts]),
            mssd=np.concatenate([p.mssd for p in parts]) if bop else None,
            mspd=np.concatenate([p.mspd for p in parts]) if bop else None,
            image_widths=np.concatenate([p.image_widths for p in parts]) if bop else None,
        )


def pose_errors(
    T_est: np.ndarray,
    T_gt: np.ndarray,
    object_ids: Iterable[int],
    registry: ObjectRegistry | Mapping[int, ObjectModel],
    ad_symmetric_ids: Iterable[int] | None = None,
    K: np.ndarray | None = None,
    image_width: int | None = None,
) -> PoseErrors:
    """ADD, ADI and AD of a batch of objects (e.g. all objects of a frame), and MSSD / MSPD given the camera.

    Args:
        T_est: (M, 4, 4) estimated poses, metres.
        T_gt: (M, 4, 4) ground-truth poses, metres.
        object_ids: (M,) ids of the objects, looked up in ``registry``.
        registry: id -> model.
        ad_symmetric_ids: ids using ADI inside AD; None uses each model's ``is_symmetric``.
        K: (3, 3) intrinsics of the frame, pixels, with ``image_width`` (its width in pixels): also compute
            :func:`mssd` and :func:`mspd` over each model's mesh vertices and symmetries; None leaves them None.
    """
    T_est = np.asarray(T_est, dtype=np.float64)
    T_gt = np.asarray(T_gt, dtype=np.float64)
    ids = np.asarray(list(object_ids), dtype=np.int64)
    if T_est.ndim != 3 or T_est.shape[1:] != (4, 4) or T_est.shape != T_gt.shape or len(ids) != len(T_est):
        raise ValueError(
            f"expected T_est and T_gt of shape (M, 4, 4) and M ids, got {T_est.shape}, {T_gt.shape}, {len(ids)} ids"
        )
    if (K is None) != (image_width is None):
        raise ValueError("give K and image_width together (both are needed for MSPD)")
    sym_ids = None if ad_symmetric_ids is None else {int(i) for i in ad_symmetric_ids}
    n = len(ids)
    out = {k: np.zeros(n) for k in ("add", "adi", "ad")}
    bop = {k: np.zeros(n) for k in ("mssd", "mspd")} if K is not None else {}
    diameters = np.zeros(n)
    for i, obj_id in enumerate(ids):
        model = registry[int(obj_id)]
        diameters[i] = model.diameter
        out["add"][i] = add(T_est[i], T_gt[i], model.points)
        out["adi"][i] = adi(T_est[i], T_gt[i], model.points)
        sym = model.is_symmetric if sym_ids is None else int(obj_id) in sym_ids
        out["ad"][i] = out["adi"][i] if sym else out["add"][i]
        if bop:
            vertices = np.asarray(model.mesh.vertices, dtype=np.float64)
            bop["mssd"][i] = mssd(T_est[i], T_gt[i], vertices, model.symmetries)
            bop["mspd"][i] = mspd(T_est[i], T_gt[i], vertices, model.symmetries, K)
    widths = np.full(n, float(image_width)) if bop else None
    return PoseErrors(object_ids=ids, diameters=diameters, **out, **bop, image_widths=widths)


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


def mean_class_auc(errors_m: np.ndarray, class_ids: np.ndarray, max_threshold: float = AUC_MAX_THRESHOLD_M) -> float:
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


def average_recall(errors: np.ndarray, thresholds: np.ndarray) -> float:
    """BOP's average recall of one error type: mean over ``thresholds`` of the share of errors strictly below each,
    percent (bop_toolkit's pose matching counts an estimate correct when ``error < threshold``).

    Args:
        errors: (n,) errors (n >= 1), finite, in the unit of ``thresholds`` (already normalised, see
            :func:`ar_mssd` / :func:`ar_mspd`).
        thresholds: (T,) correctness thresholds (T >= 1).
    """
    e = np.asarray(errors, dtype=np.float64).ravel()
    th = np.asarray(thresholds, dtype=np.float64).ravel()
    if len(e) == 0 or len(th) == 0:
        raise ValueError(f"average_recall needs errors and thresholds, got {len(e)} and {len(th)}")
    if not np.all(np.isfinite(e)):
        raise ValueError("errors must be finite")
    return float(100.0 * np.mean(e[None, :] < th[:, None]))


def ar_mssd(mssd_m: np.ndarray, diameters_m: np.ndarray) -> float:
    """AR_MSSD, percent: :func:`average_recall` of MSSD / diameter over :data:`BOP19_MSSD_FRACTIONS`.

    Args:
        mssd_m: (n,) MSSD errors, metres; diameters_m: (n,) object diameters, metres.
    """
    e, d = np.asarray(mssd_m, dtype=np.float64).ravel(), np.asarray(diameters_m, dtype=np.float64).ravel()
    if e.shape != d.shape or not np.all(d > 0):
        raise ValueError(f"need as many positive diameters {d.shape} as errors {e.shape}")
    return average_recall(e / d, BOP19_MSSD_FRACTIONS)


def ar_mspd(mspd_px: np.ndarray, image_widths_px: np.ndarray) -> float:
    """AR_MSPD, percent: :func:`average_recall` of MSPD x 640 / image width over :data:`BOP19_MSPD_PIXELS` (the
    same as bop_toolkit's thresholds ``r * w / 640`` on the raw pixels).

    Args:
        mspd_px: (n,) MSPD errors, pixels; image_widths_px: (n,) width of each error's image, pixels.
    """
    e, w = np.asarray(mspd_px, dtype=np.float64).ravel(), np.asarray(image_widths_px, dtype=np.float64).ravel()
    if e.shape != w.shape or not np.all(w > 0):
        raise ValueError(f"need as many positive image widths {w.shape} as errors {e.shape}")
    return average_recall(e * (BOP_REFERENCE_WIDTH_PX / w), BOP19_MSPD_PIXELS)


def bop_average_recalls(errors: PoseErrors, per_class: bool = True) -> dict[str, float]:
    """``ar_mssd`` and ``ar_mspd`` (percent) of errors that carry MSSD / MSPD.

    Args:
        errors: per-object errors from :func:`pose_errors` with the camera (at least one object).
        per_class: mean over object classes of the per-class AR (as the YCB-Video-style AUC columns) if True; else
            pooled over all objects, which is how BOP averages (over every estimated instance of a dataset).
    """
    if errors.mssd is None or errors.mspd is None or errors.image_widths is None:
        raise ValueError("these errors carry no MSSD / MSPD (pose_errors was given no K)")
    if len(errors.mssd) == 0:
        raise ValueError("cannot average zero objects")
    classes = [errors.object_ids == c for c in np.unique(errors.object_ids)] if per_class else [slice(None)]
    return {
        "ar_mssd": float(np.mean([ar_mssd(errors.mssd[s], errors.diameters[s]) for s in classes])),
        "ar_mspd": float(np.mean([ar_mspd(errors.mspd[s], errors.image_widths[s]) for s in classes])),
    }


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
        dict with add_auc, ad_auc, adi_auc, ad_recall_01d, ad_recall_005d, ad_recall_002d, in percent; and
        ar_mssd, ar_mspd (:func:`bop_average_recalls`) when the errors carry MSSD / MSPD.
    """
    if len(errors.add) == 0:
        raise ValueError("cannot summarize zero objects")

    def area(e: np.ndarray) -> float:
        return mean_class_auc(e, errors.object_ids) if per_class else auc(e)

    out = MethodMetrics(
        add_auc=area(errors.add),
        ad_auc=area(errors.ad),
        adi_auc=area(errors.adi),
        **{f"ad_recall_{k}": recall(errors.ad, errors.diameters, f) for k, f in RECALL_FRACTIONS.items()},
    ).as_dict()
    if errors.mssd is not None:
        out.update(bop_average_recalls(errors, per_class))
    return out
