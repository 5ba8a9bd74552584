"""Masks rendered from the tracks' poses, for the frames without a detection (no mask of their own).

:func:`render_track_labels`: the tracked objects' models ray-cast at their last poses
(:func:`spore_core.scene.render.render_scene`, z-buffered, at every ``mask_stride``-th pixel), each silhouette
dilated by ``mask_dilation_px`` into unlabelled pixels and kept where the observed depth lies within
``mask_depth_gate_m`` of the rendered surface (so a removed object's mask is empty rather than the table behind it).
The casts are those of the ICP polish's visible sources at the same start poses (the same rays: the ray caster
keeps its last casts, so the polish does not cast again), and :meth:`spore_core.tracking.tracker.Tracker.compose`
hands the window the masks can cover (:func:`render_window`) to a ``prefetch`` before rendering them: the pipeline
starts the tracking backend's observed normals there on the other core meanwhile.
"""

from __future__ import annotations

import cv2
import numpy as np

from spore_core.frame import Frame, grow_window
from spore_core.objects.registry import ObjectRegistry
from spore_core.scene.render import project_bbox, render_scene, union_window
from spore_core.tracking.state import TrackingParams


def _dilate(mask: np.ndarray, px: int) -> np.ndarray:
    if px <= 0:
        return mask
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * px + 1, 2 * px + 1))
    return cv2.dilate(mask.astype(np.uint8), k).astype(bool)


def render_window(
    models: list, poses: np.ndarray, K: np.ndarray, size: tuple[int, int], p: TrackingParams
) -> tuple[int, int, int, int] | None:
    """(v0, v1, u0, u1) window holding every pixel :func:`render_track_labels` can label for ``models`` at
    ``poses`` (K, 4, 4): their projected boxes (what :func:`render_scene` casts in) grown by ``mask_dilation_px``,
    clipped to the image; None when every box is empty (off-screen)."""
    win = union_window(project_bbox(m, T, K, size) for m, T in zip(models, poses))
    return None if win is None else grow_window(win, int(p.mask_dilation_px), size)


def render_track_labels(
    frame: Frame, registry: ObjectRegistry, ids: np.ndarray, poses: np.ndarray, p: TrackingParams
) -> np.ndarray:
    """(H, W) int32 labels of objects ``ids`` (K,) at ``poses`` (K, 4, 4) rendered with ``frame.K``: z-buffered
    silhouettes, each dilated by ``p.mask_dilation_px`` into unlabelled pixels (nearer objects first), kept where
    ``frame.depth`` is valid and within ``p.mask_depth_gate_m`` of the (dilated) rendered depth.

    Each object is worked on inside its silhouette's bounding box grown by the dilation radius (nothing outside it
    can change), not over the whole image."""
    from scipy.ndimage import find_objects

    H, W = frame.size
    out = np.zeros((H, W), np.int32)
    if len(ids) == 0:
        return out
    models = [registry[int(i)] for i in ids]
    r = render_scene(
        models, np.asarray(poses, dtype=np.float64), frame.K, (H, W), with_normals=False, stride=int(p.mask_stride)
    )
    boxes = find_objects(r.labels)  # boxes[id - 1]: the slices of label id, None where absent
    px = int(p.mask_dilation_px)
    windows, medians = [], []
    for m in models:
        box = boxes[m.id - 1] if m.id <= len(boxes) else None
        if box is None:
            windows.append(None)
            medians.append(np.inf)
            continue
        v0, v1, u0, u1 = grow_window((box[0].start, box[0].stop, box[1].start, box[1].stop), px, (H, W))
        win = (slice(v0, v1), slice(u0, u1))
        windows.append(win)
        medians.append(np.median(r.depth[win][r.labels[win] == m.id]))
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * px + 1, 2 * px + 1)) if px > 0 else None
    for j in np.argsort(medians):
        win = windows[j]
        if win is None:
            continue
        lab, dep, obs, dst = r.labels[win], r.depth[win], frame.depth[win], out[win]
        own = lab == models[j].id
        grown = _dilate(own, px) & ((dst == 0) & ((lab == 0) | own))
        ref = np.where(own, dep, 0.0).astype(np.float32)
        if kernel is not None:  # the ring takes the nearest rendered depth around it
            ref = np.where(own, ref, cv2.dilate(ref, kernel))
        keep = grown & (obs > 0) & (np.abs(obs - ref) < p.mask_depth_gate_m)
        dst[keep] = models[j].id
    return out
