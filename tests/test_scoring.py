"""Rendering-based pose scores on a table scene rendered here, and observed normals of analytic depth."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from spore_core.assessment.scoring import observe, scene_score, score_candidates
from spore_core.frame import YCBV_K, YCBV_SIZE, Frame
from spore_core.geometry import axis_angle_to_matrix, make_pose
from spore_core.objects.ycbv_models import ycbv_registry
from spore_core.scene.observed_normals import observed_normals, smooth_depth
from spore_core.scene.render import render_scene

IDS = [1, 2, 5, 13, 15, 21]
REG = ycbv_registry()


def _table_scene(seed: int, pitch_deg: float = -130.0):
    """Six YCB-V stand-ins standing apart on a table seen from above; noisy depth, clean labels."""
    reg = REG
    rng = np.random.default_rng(seed)
    T_cam_table = make_pose(
        axis_angle_to_matrix(np.array([1.0, 0, 0]), np.deg2rad(pitch_deg)), np.array([0, 0.05, 0.9])
    )
    n = T_cam_table[:3, 2]
    plane = np.append(n, -n @ T_cam_table[:3, 3])
    models = [reg[i] for i in IDS]
    poses = []
    for k, m in enumerate(models):
        lo = m.mesh.bounds[0]
        R = axis_angle_to_matrix(np.array([0, 0, 1.0]), rng.uniform(0, 2 * np.pi))
        xy = np.array([(k % 3 - 1) * 0.17, (k // 3 - 0.5) * 0.18]) + rng.uniform(-0.02, 0.02, 2)
        poses.append(T_cam_table @ make_pose(R, np.array([*xy, -lo[2]])))
    poses = np.stack(poses)
    sr = render_scene(models, poses, YCBV_K, YCBV_SIZE, plane=plane)
    depth = np.where(sr.depth > 0, sr.depth + rng.normal(0, 0.002, sr.depth.shape), 0).astype(np.float32)
    frame = Frame(depth=depth, K=YCBV_K, labels=sr.labels, object_ids=np.array(IDS), init_poses=poses, gt_poses=poses)
    return frame, models, poses


def _perturbations(models, poses, rng, n: int, trans_m: float = 0.02, rot_deg: float = 10.0) -> np.ndarray:
    """(n, M, 4, 4): alternately a `trans_m` shift in a random direction and a `rot_deg` turn about a random axis
    through the object's centroid."""
    out = np.repeat(poses[None], n, axis=0)
    for c in range(n):
        for j, (m, T) in enumerate(zip(models, poses)):
            if c % 2 == 0:
                d = rng.normal(size=3)
                out[c, j, :3, 3] += trans_m * d / np.linalg.norm(d)
            else:
                R = axis_angle_to_matrix(rng.normal(size=3), np.deg2rad(rot_deg))
                ctr = T[:3, :3] @ m.centroid + T[:3, 3]
                out[c, j, :3, :3] = R @ T[:3, :3]
                out[c, j, :3, 3] = R @ (T[:3, 3] - ctr) + ctr
    return out


@pytest.mark.parametrize("seed", [0, 1])
def test_ground_truth_beats_every_perturbation(seed: int) -> None:
    frame, models, poses = _table_scene(seed)
    obs = observe(frame)
    cands = np.concatenate([poses[None], _perturbations(models, poses, np.random.default_rng(seed), 8)])
    s = score_candidates(obs, models, cands)
    assert s.shape == (9, len(IDS))
    assert np.all((s >= 0) & (s <= 1))
    assert np.all(s[0] > 0.8)
    wins = (s[0][None] > s[1:]).all(axis=0)
    assert wins.mean() >= 0.95, s
    sc = scene_score(s)
    assert sc.shape == (9,) and np.argmax(sc) == 0


def test_score_falls_with_the_error_and_object_order_is_free() -> None:
    frame, models, poses = _table_scene(2)
    obs = observe(frame)
    rng = np.random.default_rng(0)
    scores = [
        score_candidates(obs, models, _perturbations(models, poses, rng, 1, trans_m=t))[0] for t in (0.0, 0.005, 0.03)
    ]
    assert np.all(scores[0] >= scores[1] - 0.02) and np.all(scores[1] > scores[2])
    perm = [3, 0, 5, 1, 4, 2]
    s_perm = score_candidates(obs, [models[i] for i in perm], poses[perm][None])
    np.testing.assert_allclose(s_perm[0], scores[0][perm])


def test_occluded_pixels_do_not_penalise() -> None:
    # the same object, rendered alone, is partly hidden behind a box put in front of it: the hidden part
    # is labelled with the box, whose observed depth lies in front -> the ground truth still scores high
    reg = REG
    can, box = reg[1], reg[2]
    T_can = make_pose(np.eye(3), np.array([0.0, 0.0, 0.8]))
    T_box = make_pose(np.eye(3), np.array([0.06, 0.0, 0.6]))
    sr = render_scene([can, box], np.stack([T_can, T_box]), YCBV_K, YCBV_SIZE)
    assert 0 < sr.visib_fract[0] < 0.9
    s = score_candidates((sr.depth, YCBV_K, sr.labels), [can], T_can[None, None])
    assert s[0, 0] > 0.8  # not 1: the blurred observed normals smear across the occluding edge
    # without the label of the occluder, the same pixels count against it
    labels = np.where(sr.labels == box.id, 0, sr.labels)
    s_bg = score_candidates((sr.depth, YCBV_K, labels), [can], T_can[None, None])
    assert s_bg[0, 0] < s[0, 0] - 0.05


@settings(max_examples=10, deadline=None)
@given(ax=st.floats(-40, 40), ay=st.floats(-40, 40), dist=st.floats(0.5, 1.5))
def test_observed_normals_of_a_plane(ax: float, ay: float, dist: float) -> None:
    n = (
        axis_angle_to_matrix(np.array([1.0, 0, 0]), np.deg2rad(ax))
        @ axis_angle_to_matrix(np.array([0, 1.0, 0]), np.deg2rad(ay))
        @ np.array([0, 0, -1.0])
    )
    H, W = YCBV_SIZE
    uu, vv = np.meshgrid(np.arange(W), np.arange(H))
    rays = np.stack([(uu - YCBV_K[0, 2]) / YCBV_K[0, 0], (vv - YCBV_K[1, 2]) / YCBV_K[1, 1], np.ones((H, W))], -1)
    depth = (dist / -(rays @ n)).astype(np.float32)
    depth[200:220, 300:340] = 0.0  # a hole: inpainted
    nrm = observed_normals(depth, YCBV_K)
    keep = np.zeros((H, W), bool)
    keep[20:-20, 20:-20] = True
    keep[190:230, 290:350] = False  # the inpainted hole and the blur around it: no observed depth there
    inner = nrm[keep]
    cos = inner @ n
    assert np.all(cos > np.cos(np.deg2rad(2.0)))
    assert np.allclose(np.linalg.norm(inner, axis=1), 1.0, atol=1e-4)
    assert np.all(smooth_depth(depth)[205:215, 310:330] > 0)


def test_big_holes_are_masked_not_inpainted_and_windows_match() -> None:
    # the void beyond a table edge: normals next to it stay right, inside it they are 0
    n = axis_angle_to_matrix(np.array([1.0, 0, 0]), np.deg2rad(30.0)) @ np.array([0, 0, -1.0])
    H, W = YCBV_SIZE
    uu, vv = np.meshgrid(np.arange(W), np.arange(H))
    rays = np.stack([(uu - YCBV_K[0, 2]) / YCBV_K[0, 0], (vv - YCBV_K[1, 2]) / YCBV_K[1, 1], np.ones((H, W))], -1)
    depth = (0.8 / -(rays @ n)).astype(np.float32)
    depth[:150] = 0.0
    nrm = observed_normals(depth, YCBV_K)
    assert np.all(nrm[:150] == 0)
    assert np.all(nrm[150:155, 20:-20].reshape(-1, 3) @ n > np.cos(np.deg2rad(20.0)))  # the blur's reach
    assert np.all(nrm[155:-20, 20:-20].reshape(-1, 3) @ n > np.cos(np.deg2rad(1.0)))  # exact past it
    win = (200, 300, 100, 400)
    nw = observed_normals(depth, YCBV_K, win)
    assert np.all(nw[:200] == 0) and np.allclose(nw[210:290, 110:390], nrm[210:290, 110:390], atol=1e-3)


def test_bad_input_raises() -> None:
    frame, models, poses = _table_scene(0)
    with pytest.raises(ValueError, match="candidate_poses"):
        score_candidates(frame, models, poses[None, :2])
    with pytest.raises(ValueError, match="finite"):
        score_candidates(frame, models, np.full((1, 6, 4, 4), np.nan))
    with pytest.raises(ValueError, match="tau"):
        score_candidates(frame, models, poses, tau_d=0.0)
    with pytest.raises(ValueError, match="labels"):
        observe((frame.depth, frame.K, frame.labels[:10]))
    with pytest.raises(ValueError, match="Frame"):
        observe(frame.depth)
    with pytest.raises(ValueError, match="K"):
        observed_normals(frame.depth, np.eye(2))
    with pytest.raises(ValueError, match="window"):
        observed_normals(frame.depth, frame.K, (0, 1000, 0, 10))
    with pytest.raises(ValueError, match="weights"):
        scene_score(np.ones((2, 3)), np.zeros(3))


@pytest.fixture(scope="module")
def generated():
    """Two generated frames (settled, mutually occluding objects, depth noise and mask errors: scene_gen's defaults)."""
    from spore_core.synthesis.scene_gen import generate_frames

    return generate_frames(REG, 2, seed=5, n_objects=(6, 6))


@pytest.mark.slow
def test_generated_frames_ground_truth_wins(generated) -> None:
    rng = np.random.default_rng(0)
    wins = n = 0
    for f in generated:
        models = [REG[int(i)] for i in f.object_ids]
        cands = np.concatenate([f.gt_poses[None], _perturbations(models, f.gt_poses, rng, 9)])
        s = score_candidates(f, models, cands)
        wins += int(np.sum(np.all(s[0][None] > s[1:], axis=0)))
        n += len(models)
    assert n >= 8 and wins / n >= 0.9  # the >= 95 % figure over 50 frames comes from bench/plausibility.py


def _reference_normals(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Observed normals the long way: the cross product of the back-projected tangents, pixel by pixel formula."""
    import cv2

    from spore_core.scene.observed_normals import _PREWITT_U, _PREWITT_V, _smooth_depth

    z, big = _smooth_depth(depth)
    z64 = z.astype(np.float64)
    zu = cv2.filter2D(z, cv2.CV_32F, _PREWITT_U, borderType=cv2.BORDER_REPLICATE).astype(np.float64)
    zv = cv2.filter2D(z, cv2.CV_32F, _PREWITT_V, borderType=cv2.BORDER_REPLICATE).astype(np.float64)
    H, W = z.shape
    u = ((np.arange(W) - K[0, 2]) / K[0, 0])[None, :] * np.ones((H, 1))
    v = ((np.arange(H) - K[1, 2]) / K[1, 1])[:, None] * np.ones((1, W))
    a = np.stack([u * zu + z64 / K[0, 0], v * zu, zu], -1)
    b = np.stack([u * zv, v * zv + z64 / K[1, 1], zv], -1)
    n = np.cross(a, b)
    ray = np.stack([u, v, np.ones_like(u)], -1)
    n *= np.where(np.sum(n * ray, -1) > 0, -1.0, 1.0)[..., None]
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    n = np.where(norm > 1e-12, n / np.maximum(norm, 1e-12), 0.0)
    n[(z <= 0) | big] = 0.0
    return n


def _reference_scores(frame: Frame, models, cands: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """(C, M) scores the long way: one full-resolution ray cast per candidate and object, per-pixel formulas,
    restricted to the crop and stride score_candidates documents (the mask box grown by 25 % + 8 px)."""
    from spore_core.scene.render import ObjectRaycaster

    H, W = frame.depth.shape
    out = np.zeros(cands.shape[:2])
    for j, m in enumerate(models):
        vs, us = np.nonzero(frame.labels == m.id)
        if len(vs) == 0:
            continue
        mv, mu = int(8 + 0.25 * (vs.max() - vs.min() + 1)), int(8 + 0.25 * (us.max() - us.min() + 1))
        v0, v1 = max(0, vs.min() - mv), min(H, vs.max() + 1 + mv)
        u0, u1 = max(0, us.min() - mu), min(W, us.max() + 1 + mu)
        s = max(1, int(np.ceil(np.sqrt((v1 - v0) * (u1 - u0) / 1600))))
        rc = ObjectRaycaster(m)
        for c in range(len(cands)):
            rd, rn = rc.cast(cands[c, j], frame.K, (v0, v1, u0, u1), (H, W))
            rd, rn = rd[0, ::s, ::s].astype(np.float64), rn[0, ::s, ::s].astype(np.float64)
            od = frame.depth[v0:v1:s, u0:u1:s].astype(np.float64)
            on = normals[v0:v1:s, u0:u1:s]
            lab = frame.labels[v0:v1:s, u0:u1:s]
            own, rendered = lab == m.id, rd > 0
            occluded = rendered & (lab > 0) & ~own & (od < rd - 0.02)
            use = (rendered | own) & (od > 0) & ~occluded
            f_d = np.where(rendered, 1.0 - np.minimum(1.0, np.abs(rd - od) / 0.02), 0.0)
            cos = np.maximum(0.0, np.sum(rn * on, axis=-1))
            f_n = np.where(rendered, 1.0 - np.minimum(1.0, (1.0 - cos) / 0.7), 0.0)
            out[c, j] = 0.5 * (f_d[use].mean() + f_n[use].mean()) if use.any() else 0.0
    return out


@pytest.mark.slow
def test_fast_scores_and_normals_match_the_long_way(generated) -> None:
    rng = np.random.default_rng(1)
    for f in generated:
        models = [REG[int(i)] for i in f.object_ids]
        ref_n = _reference_normals(f.depth, f.K)
        obs = observe((f.depth, f.K, f.labels, observed_normals(f.depth, f.K)))
        np.testing.assert_allclose(obs.normals, ref_n, rtol=0, atol=2e-5)
        cands = np.concatenate([f.gt_poses[None], _perturbations(models, f.gt_poses, rng, 3)])
        fast = score_candidates(obs, models, cands)
        ref = _reference_scores(f, models, cands, ref_n)
        np.testing.assert_allclose(fast, ref, rtol=0, atol=1e-5)
        np.testing.assert_array_equal(np.argmax(fast, axis=0), np.argmax(ref, axis=0))
