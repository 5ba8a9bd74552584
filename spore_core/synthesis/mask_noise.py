"""Segmentation errors like those of a learned instance segmenter (PoseCNN / Mask R-CNN on YCB-Video).

Each object's mask independently suffers one of: nothing, erosion (the border is lost to the background),
dilation (the mask grows over background and neighbours), or bleeding (the mask grows into one neighbouring
object only, on one side). All operations read the clean label image, so the result does not depend on the
order in which objects are processed, except where two grown masks overlap (the later object in a seeded
random order wins).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from spore_core.frame import label_ids


@dataclass(frozen=True)
class MaskNoiseConfig:
    """Probabilities of each error per object, and their sizes in pixels."""

    p_erode: float = 0.25
    p_dilate: float = 0.2
    p_bleed: float = 0.15
    radius_px: tuple[int, int] = (1, 4)  #: erosion / dilation radius range
    bleed_px: tuple[int, int] = (3, 10)  #: how far a mask bleeds into a neighbour

    def __post_init__(self) -> None:
        total = self.p_erode + self.p_dilate + self.p_bleed
        if min(self.p_erode, self.p_dilate, self.p_bleed) < 0 or total > 1:
            raise ValueError(f"mask error probabilities must be >= 0 and sum to <= 1, got total {total}")


def _disk(r: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))


def perturb_labels(
    labels: np.ndarray,
    rng: np.random.Generator,
    config: MaskNoiseConfig = MaskNoiseConfig(),
    object_ids: np.ndarray | None = None,
) -> np.ndarray:
    """Apply seeded mask errors to a label image.

    Args:
        labels: (H, W) integer label image, 0 = background.
        rng: the only source of randomness.
        config: error probabilities and sizes.
        object_ids: ids to perturb (default: every non-zero id present).
    Returns:
        (H, W) label image of the same dtype.
    """
    labels = np.asarray(labels)
    if labels.ndim != 2 or not np.issubdtype(labels.dtype, np.integer):
        raise ValueError(f"labels must be an (H, W) integer image, got {labels.shape} {labels.dtype}")
    ids = label_ids(labels) if object_ids is None else np.asarray(object_ids)
    out = labels.copy()
    grown: list[tuple[int, np.ndarray]] = []
    for obj_id in rng.permutation(ids):
        mask = (labels == obj_id).astype(np.uint8)
        if not mask.any():
            continue
        r = rng.random()
        if r < config.p_erode:
            k = int(rng.integers(config.radius_px[0], config.radius_px[1] + 1))
            lost = mask.astype(bool) & ~cv2.erode(mask, _disk(k)).astype(bool)
            out[lost & (out == obj_id)] = 0
        elif r < config.p_erode + config.p_dilate:
            k = int(rng.integers(config.radius_px[0], config.radius_px[1] + 1))
            grown.append((int(obj_id), cv2.dilate(mask, _disk(k)).astype(bool) & ~mask.astype(bool)))
        elif r < config.p_erode + config.p_dilate + config.p_bleed:
            k = int(rng.integers(config.bleed_px[0], config.bleed_px[1] + 1))
            ring = cv2.dilate(mask, _disk(k)).astype(bool) & ~mask.astype(bool)
            neighbours = np.unique(labels[ring])
            neighbours = neighbours[(neighbours > 0) & (neighbours != obj_id)]
            if len(neighbours) == 0:
                continue
            other = rng.choice(neighbours)
            # One side only: keep the half-plane facing a random direction from the mask centre.
            vv, uu = np.nonzero(mask)
            ang = rng.uniform(0, 2 * np.pi)
            gv, gu = np.mgrid[0 : labels.shape[0], 0 : labels.shape[1]]
            side = (gu - uu.mean()) * np.cos(ang) + (gv - vv.mean()) * np.sin(ang) > 0
            grown.append((int(obj_id), ring & (labels == other) & side))
    for obj_id, region in grown:
        out[region] = obj_id
    return out
