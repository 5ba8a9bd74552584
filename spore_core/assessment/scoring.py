"""Rendering-based pose scoring: how well candidate poses explain the observed depth and normals.

Per pixel (seed facts, SporeAgent): ``f_d = 1 - min(1, |z_rendered - z_observed| / tau_d)`` and
``f_n = 1 - min(1, (1 - max(0, n_rendered . n_observed)) / tau_n)``; an object's score is the mean of the
per-pixel means of ``f_d`` and ``f_n`` over its pixels: those its rendering covers or its mask labels, where there
is an observed depth. Every object is rendered alone, once per candidate, in a crop around its mask (all its
candidates in one ray-cast call), optionally on a pixel stride.

Occlusion: rendering one object alone ignores the others, so a pixel its rendering covers but the label image
gives to another object whose observed surface lies more than ``tau_d`` in front of the rendering is explained by
that occluder and is left out. A rendered pixel where the observation lies behind the rendering (background or
another object) stays in: the object would have hidden it, which is evidence against the pose. A mask pixel the
rendering misses scores 0 on both terms.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from spore_core.frame import Frame, mask_window
from spore_core.objects.registry import ObjectModel
from spore_core.scene.observed_normals import observed_normals
from spore_core.scene.render import project_bbox, raycaster_for, union_window

TAU_D_M = 0.02
TAU_N = 0.7
DEFAULT_MAX_PIXELS = 1600  # per object crop after striding; keeps 10 x 6 candidates fast on a CPU

__all__ = ["TAU_D_M", "TAU_N", "ObservedScene", "observe", "observed_normals", "scene_score", "score_candidates"]


@dataclass
class ObservedScene:
    """What the score compares against, prepared once per frame.

    Attributes:
        depth: (H, W) float32 metres, 0 = invalid.
        K: (3, 3) intrinsics.
        labels: (H, W) int object ids, 0 = background.
        normals: (H, W, 3) float32 observed camera-frame normals (:func:`observed_normals`).
    """

    depth: np.ndarray
    K: np.ndarray
    labels: np.ndarray
    normals: np.ndarray

    @property
    def size(self) -> tuple[int, int]:
        return int(self.depth.shape[0]), int(self.depth.shape[1])


def observe(frame: Frame | ObservedScene | tuple) -> ObservedScene:
    """An :class:`ObservedScene` from a Frame, a (depth, K, labels[, normals]) tuple, or itself."""
    if isinstance(frame, ObservedScene):
        return frame
    if isinstance(frame, Frame):
        depth, K, labels, normals = frame.depth, frame.K, frame.labels, None
    elif isinstance(frame, tuple) and len(frame) in (3, 4):
        depth, K, labels = frame[:3]
        normals = frame[3] if len(frame) == 4 else None
    else:
        raise ValueError("expected a Frame, an ObservedScene or a (depth, K, labels[, normals]) tuple")
    depth = np.asarray(depth, dtype=np.float32)
    K = np.asarray(K, dtype=np.float64)
    labels = np.asarray(labels)
    if depth.ndim != 2 or labels.shape != depth.shape:
        raise ValueError(f"depth {depth.shape} must be (H, W) and labels {labels.shape} the same size")
    if normals is None:
        # only around the labelled objects (where scores look), grown by the blur and crop margins
        win = mask_window(labels > 0, 24, 0.25)
        normals = observed_normals(depth, K, win if win is not None else (0, 0, 0, 0))
    elif np.shape(normals) != depth.shape + (3,):
        raise ValueError(f"normals must be (H, W, 3) = {depth.shape + (3,)}, got {np.shape(normals)}")
    return ObservedScene(depth=depth, K=K, labels=labels, normals=np.asarray(normals, dtype=np.float32))


def score_candidates(
    frame: Frame | ObservedScene | tuple,
    models: Sequence[ObjectModel],
    candidate_poses: np.ndarray,
    *,
    tau_d: float = TAU_D_M,
    tau_n: float = TAU_N,
    margin_frac: float = 0.25,
    margin_px: int = 8,
    max_pixels: int = DEFAULT_MAX_PIXELS,
    stride: int | None = None,
) -> np.ndarray:
    """Scores (C, M) in [0, 1] of C candidate pose sets of the M objects (higher = better explained).

    Args:
        frame: the observation (a Frame, a prepared :class:`ObservedScene`, or (depth, K, labels[, normals])).
            Prepare it once with :func:`observe` when scoring the same frame repeatedly.
        models: the M objects; object ``models[m]`` owns the pixels labelled ``models[m].id``.
        candidate_poses: (C, M, 4, 4) camera-from-object poses, metres (or (M, 4, 4) for C = 1).
        tau_d: depth tolerance, metres; tau_n: normal tolerance.
        margin_frac, margin_px: the crop is the mask's bounding box grown by this fraction of its size plus
            pixels (an object without mask pixels uses its projected bounding boxes instead).
        max_pixels: the stride is chosen so a crop has at most about this many sampled pixels.
        stride: fixed pixel stride instead (1 = every pixel).
    """
    obs = observe(frame)
    P = np.asarray(candidate_poses, dtype=np.float64)
    if P.ndim == 3:
        P = P[None]
    if P.ndim != 4 or P.shape[1:] != (len(models), 4, 4):
        raise ValueError(f"candidate_poses must be (C, M={len(models)}, 4, 4), got {np.shape(candidate_poses)}")
    if not np.all(np.isfinite(P)):
        raise ValueError("candidate_poses must be finite")
    if tau_d <= 0 or tau_n <= 0:
        raise ValueError(f"tau_d and tau_n must be > 0, got {tau_d}, {tau_n}")
    if stride is not None and stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    C, M = P.shape[:2]
    H, W = obs.size
    K = obs.K
    scores = np.zeros((C, M))
    for j, model in enumerate(models):
        mask_full = obs.labels == model.id
        win = mask_window(mask_full, margin_px, margin_frac)
        if win is None:  # fully occluded or unlabelled: look where the candidates project
            win = union_window(project_bbox(model, T, K, (H, W)) for T in P[:, j])
            if win is None:
                continue
        v0, v1, u0, u1 = win
        s = stride or max(1, int(np.ceil(np.sqrt((v1 - v0) * (u1 - u0) / max_pixels))))
        # Strided rendering = rendering with a camera whose pixels are s times larger: pixel (v', u') of the
        # strided window is pixel (v0 + s v', u0 + s u') of the full image.
        hs, ws = (v1 - v0 + s - 1) // s, (u1 - u0 + s - 1) // s
        Ks = K.copy()
        Ks[0, 0], Ks[1, 1] = K[0, 0] / s, K[1, 1] / s
        Ks[0, 2], Ks[1, 2] = (K[0, 2] - u0) / s, (K[1, 2] - v0) / s
        r_depth, r_norm = raycaster_for(model).cast(P[:, j], Ks, None, (hs, ws))  # (C, hs, ws), (C, hs, ws, 3)
        sl = (slice(v0, v1, s), slice(u0, u1, s))
        o_depth = obs.depth[sl]
        o_norm = obs.normals[sl]
        lab = obs.labels[sl]
        own = lab == model.id
        other = (lab > 0) & ~own  # any labelled object may occlude, scored here or not
        rendered = r_depth > 0
        valid_obs = o_depth > 0
        occluded = rendered & other[None] & (o_depth[None] < r_depth - tau_d)
        use = (rendered | own[None]) & valid_obs[None] & ~occluded  # (C, hs, ws)
        f_d = 1.0 - np.minimum(1.0, np.abs(r_depth - o_depth[None]) / tau_d)
        f_d = np.where(rendered, f_d, 0.0)
        cos = np.maximum(0.0, np.einsum("chwk,hwk->chw", r_norm, o_norm))
        f_n = 1.0 - np.minimum(1.0, (1.0 - cos) / tau_n)
        f_n = np.where(rendered, f_n, 0.0)
        n_use = use.sum(axis=(1, 2))
        with np.errstate(invalid="ignore", divide="ignore"):
            sc = 0.5 * ((f_d * use).sum(axis=(1, 2)) + (f_n * use).sum(axis=(1, 2))) / n_use
        scores[:, j] = np.where(n_use > 0, sc, 0.0)
    return scores


def scene_score(scores: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """(C,) per-scene score: the (weighted) mean of the (C, M) object scores over the objects."""
    scores = np.asarray(scores, dtype=np.float64)
    if scores.ndim != 2:
        raise ValueError(f"scores must be (C, M), got {scores.shape}")
    if weights is None:
        return scores.mean(axis=1) if scores.shape[1] else np.zeros(scores.shape[0])
    w = np.asarray(weights, dtype=np.float64)
    if w.shape != (scores.shape[1],) or np.any(w < 0) or w.sum() <= 0:
        raise ValueError(f"weights must be (M={scores.shape[1]},), non-negative, not all zero")
    return scores @ (w / w.sum())
