"""Frames as current RGB pose estimators hand them over (``bench/refine.py --tail detector``).

From generated frames (:mod:`spore_core.synthesis.scene_gen`, whose depth already carries the Kinect-like noise of
:mod:`spore_core.synthesis.depth_noise` and whose masks the segmenter errors of :mod:`mask_noise`):

1. **Initial poses** of the ``"detector"`` profile (:func:`spore_core.synthesis.init_error.detector_init_pose`:
   1-4 cm mostly along the viewing ray, 0.5-5 degrees, a rare geometric flip).
2. **Missed objects**: each object is missed with probability ``miss_share`` (one object per frame is always
   found): it leaves ``object_ids`` and the pose arrays and stays in the scene as observed clutter
   (:meth:`Frame.with_clutter`; :attr:`Frame.meta` ``"missed_ids"``).
3. **Masks**: ``"noisy"`` keeps the frame's noisy ground-truth masks; ``"rendered"`` replaces the objects' masks
   by the silhouettes of the models at their initial poses (z-buffered, on valid depth only): what a stack without
   an instance segmenter has; the clutter keeps its pixels where no silhouette covers them.
4. **Sensor artefacts** (:func:`add_sensor_artefacts`): flying pixels at depth discontinuities, missing depth on
   dark or shiny patches of objects, and the depth steps of a disparity sensor.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import cv2
import numpy as np

from spore_core.frame import Frame, is_clutter
from spore_core.objects.registry import ObjectRegistry
from spore_core.synthesis.depth_noise import discontinuity_mask
from spore_core.synthesis.init_error import sample_init_poses

MASK_MODES = ("noisy", "rendered")
#: share of objects a detector misses (each independently; one object per frame is always found)
MISS_SHARE = 0.05


@dataclass(frozen=True)
class SensorArtefacts:
    """Parameters of :func:`add_sensor_artefacts`.

    Attributes:
        edge_jump_m: a 4-neighbour farther than this (times z) marks a discontinuity (as the depth noise).
        flying_prob: probability that a valid discontinuity pixel reads a mix of the two sides.
        dark_prob: probability per object of a patch without depth (a dark or shiny surface).
        dark_area: range of the patch's area as a share of the object's pixels.
        disparity_step: depth step of a disparity sensor per metre squared (``dz = step z^2``; 2.9e-3 is a
            Kinect-class structured-light sensor: 2.9 mm at 1 m), 0 = none.
    """

    edge_jump_m: float = 0.02
    flying_prob: float = 0.5
    dark_prob: float = 0.15
    dark_area: tuple[float, float] = (0.1, 0.4)
    disparity_step: float = 2.9e-3


def _quantize_disparity(depth: np.ndarray, step: float) -> np.ndarray:
    """(H, W) depth (metres) rounded in inverse depth so the step is ``step z^2``; 0 stays 0."""
    if step <= 0:
        return depth
    valid = depth > 0
    inv = np.where(valid, 1.0 / np.where(valid, depth, 1.0), 0.0)
    q = np.round(inv / step) * step
    return np.where(valid & (q > 0), 1.0 / np.where(q > 0, q, 1.0), 0.0).astype(np.float32)


def add_sensor_artefacts(
    depth: np.ndarray, labels: np.ndarray, rng: np.random.Generator, config: SensorArtefacts = SensorArtefacts()
) -> np.ndarray:
    """Real-sensor artefacts on a (noisy) depth image.

    Args:
        depth: (H, W) depth in metres, 0 = no measurement; labels: (H, W) object ids (0 = background), which
            place the dark patches; rng: the only source of randomness.
    Returns:
        (H, W) float32 depth: discontinuity pixels mixed between the nearest and farthest valid depth of their
        3 x 3 neighbourhood (flying pixels), patches of objects without depth, disparity steps.
    """
    d = np.asarray(depth, dtype=np.float32).copy()
    valid = d > 0
    edge = discontinuity_mask(d, config.edge_jump_m) & (rng.random(d.shape) < config.flying_prob)
    if edge.any():
        kernel = np.ones((3, 3), np.uint8)
        near = -cv2.dilate(np.where(valid, -d, -np.inf).astype(np.float32), kernel)
        far = cv2.dilate(np.where(valid, d, 0.0).astype(np.float32), kernel)
        a = rng.uniform(0.2, 0.8, size=d.shape).astype(np.float32)
        mixed = a * near + (1.0 - a) * far
        d = np.where(edge & np.isfinite(mixed), mixed, d)
    for obj in np.unique(labels[labels > 0]):
        if rng.random() >= config.dark_prob:
            continue
        v, u = np.nonzero(labels == obj)
        k = int(rng.integers(len(v)))
        radius = np.sqrt(rng.uniform(*config.dark_area) * len(v) / np.pi)
        patch = np.zeros(d.shape, np.uint8)
        cv2.circle(patch, (int(u[k]), int(v[k])), max(int(round(radius)), 1), 1, -1)
        d[(patch > 0) & (labels == obj)] = 0.0
    return _quantize_disparity(d, config.disparity_step)


def render_masks(frame: Frame, registry: ObjectRegistry, poses: np.ndarray) -> np.ndarray:
    """(H, W) int32 labels of ``frame.object_ids`` at ``poses`` (M, 4, 4): z-buffered silhouettes on the pixels
    of valid depth."""
    from spore_core.scene.render import render_scene

    if len(frame.object_ids) == 0:
        return np.zeros(frame.size, np.int32)
    r = render_scene([registry[int(i)] for i in frame.object_ids], poses, frame.K, frame.size, with_normals=False)
    return np.where(frame.depth > 0, r.labels, 0).astype(np.int32)


def detector_frame(
    frame: Frame,
    registry: ObjectRegistry,
    rng: np.random.Generator,
    masks: str = "noisy",
    miss_share: float = MISS_SHARE,
    artefacts: SensorArtefacts | None = SensorArtefacts(),
) -> Frame:
    """One frame of ``frame``'s scene and view as an RGB detector's output on a real sensor (module docstring)."""
    if masks not in MASK_MODES:
        raise ValueError(f"masks must be one of {MASK_MODES}, got {masks!r}")
    if frame.gt_poses is None:
        raise ValueError("the frame has no ground truth to draw detector poses from")
    M = len(frame.object_ids)
    found = rng.random(M) >= miss_share
    if M and not found.any():
        found[int(rng.integers(M))] = True
    missed = frame.object_ids[~found]
    sub = frame.with_clutter(missed)
    init = sample_init_poses(sub.gt_poses, [registry[int(i)] for i in sub.object_ids], rng, profile="detector")
    depth = frame.depth if artefacts is None else add_sensor_artefacts(frame.depth, frame.labels, rng, artefacts)
    labels = sub.labels
    if masks == "rendered":
        rendered = render_masks(replace(sub, depth=depth), registry, init)
        labels = np.where(rendered > 0, rendered, np.where(is_clutter(labels), labels, 0)).astype(labels.dtype)
    return replace(
        sub,
        depth=depth,
        labels=labels,
        init_poses=init,
        meta={**frame.meta, "init_source": "detector", "masks": masks, "missed_ids": missed.astype(np.int64)},
    )


def detector_frames(
    frames: Sequence[Frame], registry: ObjectRegistry, seed: int, masks: str = "noisy", miss_share: float = MISS_SHARE
) -> list[Frame]:
    """:func:`detector_frame` of every frame; frame i draws from the generator seeded ``(seed, i)``, so both mask
    modes of one seed share the initial poses, the misses and the artefacts."""
    return [
        detector_frame(f, registry, np.random.default_rng([int(seed), i]), masks, miss_share)
        for i, f in enumerate(frames)
    ]
