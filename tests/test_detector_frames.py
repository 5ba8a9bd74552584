"""Detector-like frames: missed objects stay as clutter, masks rendered at the inits, real-sensor depth artefacts."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from spore_core.frame import CLUTTER_LABEL_BASE
from spore_core.synthesis.depth_noise import discontinuity_mask
from spore_core.synthesis.detector import SensorArtefacts, add_sensor_artefacts, detector_frame, detector_frames


@pytest.fixture(scope="module")
def ycbv_frames_small():
    """(registry, one generated 5-object frame of the YCB-V stand-ins)."""
    from spore_core.objects.ycbv_models import ycbv_registry
    from spore_core.synthesis.scene_gen import generate_frames

    registry = ycbv_registry()
    return registry, generate_frames(registry, 1, 11, n_objects=(5, 5))


def test_missed_objects_keep_their_pixels_and_leave_the_pose_arrays(ycbv_frames_small) -> None:
    registry, frames = ycbv_frames_small
    f = frames[0]
    out = detector_frame(f, registry, np.random.default_rng(0), miss_share=0.5, artefacts=None)
    missed = out.meta["missed_ids"]
    assert len(out.object_ids) >= 1 and len(out.object_ids) + len(missed) == len(f.object_ids)
    assert set(out.object_ids) | set(missed) == set(f.object_ids)
    assert out.init_poses.shape == (len(out.object_ids), 4, 4) and out.gt_poses.shape == out.init_poses.shape
    assert set(out.clutter_ids) == set(missed)
    for i in missed:  # observed clutter on the object's own pixels, never background
        assert np.array_equal(out.labels == CLUTTER_LABEL_BASE + i, f.labels == i)
        assert (f.labels == i).any()


def test_rendered_masks_follow_the_initial_poses(ycbv_frames_small) -> None:
    registry, frames = ycbv_frames_small
    noisy, rendered = (detector_frames(frames[:1], registry, 3, m, miss_share=0.0)[0] for m in ("noisy", "rendered"))
    assert np.array_equal(noisy.init_poses, rendered.init_poses) and np.array_equal(noisy.depth, rendered.depth)
    for i in rendered.object_ids:
        a, b = rendered.labels == i, noisy.labels == i
        iou = (a & b).sum() / max((a | b).sum(), 1)
        assert 0.2 < iou < 0.999  # the same object, shifted by the detector's error
    assert not (rendered.labels[rendered.depth <= 0]).any()


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), flying=st.floats(0.0, 1.0), dark=st.floats(0.0, 1.0))
def test_sensor_artefacts_only_remove_or_mix_depth(seed: int, flying: float, dark: float) -> None:
    rng = np.random.default_rng(seed)
    depth = np.full((40, 50), 1.2, np.float32)
    labels = np.zeros((40, 50), np.int32)
    depth[10:30, 15:35] = 0.8  # an object in front of the table
    labels[10:30, 15:35] = 3
    depth[0, :5] = 0.0
    cfg = SensorArtefacts(flying_prob=flying, dark_prob=dark, disparity_step=2.9e-3)
    out = add_sensor_artefacts(depth, labels, rng, cfg)
    assert out.shape == depth.shape and out.dtype == np.float32 and np.all(np.isfinite(out))
    assert not out[depth == 0].any()  # missing stays missing
    valid = out > 0
    assert np.all(out[valid] >= 0.8 * 0.99) and np.all(out[valid] <= 1.2 * 1.01)  # between the two sides
    edge = discontinuity_mask(depth, cfg.edge_jump_m)
    calm = (depth > 0) & ~edge  # away from the jumps: only the disparity steps, or a dark patch on the object
    step = 2.9e-3 * depth[calm] ** 2
    kept = out[calm] > 0
    assert np.all(np.abs(out[calm][kept] - depth[calm][kept]) <= 0.5 * step[kept] + 1e-6)
    assert np.all(out[calm & (labels == 0)] > 0)  # dark patches lie on objects only
    if dark == 0.0:
        assert np.all(out[calm] > 0)
