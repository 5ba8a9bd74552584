"""Initial pose errors: PoseCNN-like errors for evaluation and uniform errors for training augmentation.

Errors are applied in the camera frame, the rotation about the model's (volume) centroid, so the translation
error is the displacement of the centroid and the rotation error is ``rotation_angle(R_init R_gt^T)``.

Profiles:
- ``"posecnn"``: most errors (about 75 %) within 1-3 cm and 5-15 degrees, a heavy tail up to 75 degrees and
  0.75 object radii, and occasional (5 %) 180-degree flips about a bounding-box axis, the typical confusion of
  PoseCNN on (near-)symmetric YCB-Video objects (an exact symmetry for box-like objects, a gross error
  otherwise). The sampled error on top of the (flipped) pose is capped at 75 degrees / 0.75 radii.
- ``"train"``: angle uniform in [0, 75] degrees about a uniformly random axis, translation magnitude uniform in
  [0, 0.75] object radii in a uniformly random direction (SporeAgent's YCB-V augmentation range).
- ``"heavy"``: the heavy-tail benchmark set (``bench/refine.py --tail heavy``), the failure modes a real
  PoseCNN init has and the ``"posecnn"`` profile keeps rare, in the shares of :data:`HEAVY_SHARES`: the bulk as
  above; *flips* that the geometry can tell, i.e. 180 degrees about a principal axis that is not a symmetry of
  the object's class (upside-down bowl, clamp or mustard; any axis of an asymmetric object), or a quarter turn
  for classes whose flips are all symmetries (cans, boxes), with the bulk error on top; *large rotations* of
  45-75 degrees about a random axis; and *detector-like misses*, the pose displaced sideways (across the
  viewing ray) by 0.75-1.25 radii, beyond the training range, with a rotation up to 30 degrees.
- ``"detector"``: current RGB pose estimators (MegaPose, FoundationPose, GDRNPP, CosyPose class): the centroid
  1-4 cm off, mostly along the viewing ray (depth is what an RGB estimator sees worst), a rotation of 0.5-5 degrees,
  and now and then (:data:`DETECTOR_FLIP_SHARE`) a flip the geometry can tell, as above. Missed objects are a
  property of the frame, not of a pose: :func:`spore_core.synthesis.detector.detector_frames`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import replace

import numpy as np

from spore_core.frame import Frame
from spore_core.geometry import axis_angle_to_matrix
from spore_core.objects.registry import ObjectModel
from spore_core.objects.symmetry import distinct_axis_rotations, principal_axes

PROFILES = ("posecnn", "train", "heavy", "detector")
MAX_ANGLE_DEG = 75.0
MAX_TRANS_RADII = 0.75

#: ``"heavy"`` profile: share of each error mode. PoseCNN's own YCB-V init scores 51.5 ADD AUC (seed facts)
#: where the ``"posecnn"`` profile's synthetic frames score about 75: the difference is the tail (flips,
#: gross rotations, misses), so the heavy set gives it half of the objects
HEAVY_SHARES = {"bulk": 0.5, "flip": 0.2, "large_rotation": 0.2, "miss": 0.1}
#: ``"heavy"`` large rotations: the range where the paper's policy (trained to 75 deg) and ICP both degrade
HEAVY_LARGE_ANGLE_DEG = (45.0, 75.0)
#: ``"heavy"`` misses: sideways displacement in radii (past the 0.75 radii of training, the init still
#: overlapping its mask for most views) and the rotation cap of the same init, degrees
HEAVY_MISS_RADII = (0.75, 1.25)
HEAVY_MISS_MAX_ANGLE_DEG = 30.0
#: ``"detector"`` profile: centroid error along the viewing ray (metres, either sign), the across-ray part as a
#: fraction of it (Gaussian sigma per axis), the rotation range (degrees) and the share of geometric flips
DETECTOR_RAY_M = (0.01, 0.04)
DETECTOR_ACROSS_FRAC = 0.3
DETECTOR_ANGLE_DEG = (0.5, 5.0)
DETECTOR_FLIP_SHARE = 0.03


def _unit_vectors(rng: np.random.Generator, n: int) -> np.ndarray:
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def perturb_about_centroid(T_gt: np.ndarray, centroid: np.ndarray, dR: np.ndarray, dt: np.ndarray) -> np.ndarray:
    """Apply a camera-frame rotation ``dR`` (3, 3) about the object's centroid, then add ``dt`` (3,) metres.

    Args:
        T_gt: (4, 4) camera-from-object pose; centroid: (3,) in the object frame.
    Returns:
        (4, 4) pose with ``R = dR R_gt`` and the centroid moved by exactly ``dt``.
    """
    c_cam = T_gt[:3, :3] @ centroid + T_gt[:3, 3]
    T = np.eye(4)
    T[:3, :3] = dR @ T_gt[:3, :3]
    T[:3, 3] = c_cam + dt - T[:3, :3] @ centroid
    return T


def _flip(model: ObjectModel, rng: np.random.Generator) -> np.ndarray:
    """(4, 4) object-frame 180-degree rotation about a random bounding-box axis through the box centre."""
    axis = np.eye(3)[rng.integers(3)]
    R = axis_angle_to_matrix(axis, np.pi)
    c = np.asarray(model.mesh.bounds, dtype=np.float64).mean(axis=0)
    F = np.eye(4)
    F[:3, :3] = R
    F[:3, 3] = c - R @ c
    return F


def geometric_flips(model: ObjectModel) -> np.ndarray:
    """(n >= 1 for a solid, 4, 4) object-frame rotations about the model's centroid that a depth image can tell
    from the identity: 180 degrees about its principal axes that are not symmetries of its class, or quarter
    turns where every flip is a symmetry (cylinders, boxes, cuboids); see
    :func:`spore_core.objects.symmetry.distinct_axis_rotations`."""
    axes = principal_axes(model.points, model.symmetry)
    flips = distinct_axis_rotations(axes, model.centroid, model.symmetries, (180.0,))
    return flips if len(flips) else distinct_axis_rotations(axes, model.centroid, model.symmetries, (90.0, -90.0))


def _bulk_error(rng: np.random.Generator) -> tuple[float, float]:
    """(angle rad, translation m) of the ``"posecnn"`` bulk: about 9 +- 3.5 degrees, 1.8 +- 0.6 cm."""
    angle = np.deg2rad(np.clip(rng.normal(9.0, 3.5), 1.0, 20.0))
    return float(angle), float(np.clip(rng.normal(0.018, 0.006), 0.003, 0.04))


def heavy_init_pose(T_gt: np.ndarray, model: ObjectModel, rng: np.random.Generator) -> tuple[np.ndarray, str]:
    """One ``"heavy"`` initial pose (4, 4) of ground truth ``T_gt`` and its mode (a key of :data:`HEAVY_SHARES`).

    A miss moves the centroid in the camera's x-y plane (across the viewing direction +z).
    """
    modes = list(HEAVY_SHARES)
    mode = modes[int(rng.choice(len(modes), p=np.array([HEAVY_SHARES[m] for m in modes])))]
    axis, direction = _unit_vectors(rng, 2)
    T_base = T_gt
    if mode == "miss":
        angle = rng.uniform(0.0, np.deg2rad(HEAVY_MISS_MAX_ANGLE_DEG))
        direction = np.array([direction[0], direction[1], 0.0]) / max(np.linalg.norm(direction[:2]), 1e-9)
        t_mag = rng.uniform(*HEAVY_MISS_RADII) * model.radius
    elif mode == "large_rotation":
        angle = np.deg2rad(rng.uniform(*HEAVY_LARGE_ANGLE_DEG))
        _, t_mag = _bulk_error(rng)
    else:
        angle, t_mag = _bulk_error(rng)
        if mode == "flip":
            flips = geometric_flips(model)
            T_base = T_gt @ flips[int(rng.integers(len(flips)))]
    dR = axis_angle_to_matrix(axis, angle)
    return perturb_about_centroid(T_base, model.centroid, dR, t_mag * direction), mode


def detector_init_pose(T_gt: np.ndarray, model: ObjectModel, rng: np.random.Generator) -> tuple[np.ndarray, str]:
    """One ``"detector"`` initial pose (4, 4) of ground truth ``T_gt`` and its mode ("bulk" or "flip").

    The centroid moves by ``s`` along the viewing ray through it (``|s|`` uniform in :data:`DETECTOR_RAY_M`, either
    sign) plus a Gaussian across the ray (sigma :data:`DETECTOR_ACROSS_FRAC` x ``|s|`` per axis); the rotation is
    uniform in :data:`DETECTOR_ANGLE_DEG` about a random axis through the centroid.
    """
    flip = rng.random() < DETECTOR_FLIP_SHARE
    axis = _unit_vectors(rng, 1)[0]
    c_cam = T_gt[:3, :3] @ model.centroid + T_gt[:3, 3]
    ray = c_cam / max(float(np.linalg.norm(c_cam)), 1e-9)
    s = rng.uniform(*DETECTOR_RAY_M) * (1.0 if rng.random() < 0.5 else -1.0)
    dt = s * ray + DETECTOR_ACROSS_FRAC * abs(s) * rng.normal(size=2) @ _across_basis(ray)
    dR = axis_angle_to_matrix(axis, np.deg2rad(rng.uniform(*DETECTOR_ANGLE_DEG)))
    T_base = T_gt
    if flip:
        flips = geometric_flips(model)
        T_base = T_gt @ flips[int(rng.integers(len(flips)))]
    return perturb_about_centroid(T_base, model.centroid, dR, dt), "flip" if flip else "bulk"


def _across_basis(ray: np.ndarray) -> np.ndarray:
    """(2, 3) orthonormal rows spanning the plane perpendicular to the unit vector ``ray``."""
    helper = np.eye(3)[int(np.argmin(np.abs(ray)))]
    e1 = np.cross(ray, helper)
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(ray, e1)])


def sample_init_poses(
    gt_poses: np.ndarray,
    models: Sequence[ObjectModel],
    rng: np.random.Generator,
    profile: str = "posecnn",
    max_angle_deg: float = MAX_ANGLE_DEG,
    max_trans_radii: float = MAX_TRANS_RADII,
    p_flip: float = 0.05,
) -> np.ndarray:
    """Perturb ground-truth poses into initial estimates.

    Args:
        gt_poses: (M, 4, 4) camera-from-object ground truth, metres.
        models: the M objects (their centroid and radius scale the errors).
        rng: the only source of randomness.
        profile: ``"posecnn"``, ``"train"``, ``"heavy"`` or ``"detector"`` (see the module docstring; ``"heavy"`` and
            ``"detector"`` ignore the caps and ``p_flip``: their modes have their own ranges).
        max_angle_deg / max_trans_radii: caps of the error (the ``"train"`` profile's uniform range).
        p_flip: probability of a 180-degree flip (``"posecnn"`` only).
    Returns:
        (M, 4, 4) initial poses.
    """
    gt = np.asarray(gt_poses, dtype=np.float64)
    if gt.ndim != 3 or gt.shape[1:] != (4, 4):
        raise ValueError(f"gt_poses must be (M, 4, 4), got {gt.shape}")
    if len(models) != gt.shape[0]:
        raise ValueError(f"got {gt.shape[0]} poses but {len(models)} models")
    if profile not in PROFILES:
        raise ValueError(f"unknown init error profile {profile!r}; expected one of {PROFILES}")
    if max_angle_deg < 0 or max_trans_radii < 0:
        raise ValueError("max_angle_deg and max_trans_radii must be non-negative")
    M = gt.shape[0]
    max_angle = np.deg2rad(max_angle_deg)
    out = np.empty_like(gt)
    axes = _unit_vectors(rng, M)
    dirs = _unit_vectors(rng, M)
    for i, (T, model) in enumerate(zip(gt, models)):
        if profile in ("heavy", "detector"):
            out[i] = (heavy_init_pose if profile == "heavy" else detector_init_pose)(T, model, rng)[0]
            continue
        t_cap = max_trans_radii * model.radius
        if profile == "train":
            angle = rng.uniform(0.0, max_angle)
            t_mag = rng.uniform(0.0, t_cap)
        elif rng.random() < 0.75:  # the bulk: 5-15 degrees, 1-3 cm
            angle, t_mag = _bulk_error(rng)
        else:  # heavy tail, roughly log-uniform so that gross errors stay rarer than moderate ones
            angle = np.deg2rad(np.exp(rng.uniform(np.log(10.0), np.log(max(max_angle_deg, 10.0)))))
            t_mag = np.exp(rng.uniform(np.log(0.01), np.log(max(t_cap, 0.0101))))
        angle = min(angle, max_angle)
        t_mag = min(t_mag, t_cap)
        T_base = T
        if profile == "posecnn" and rng.random() < p_flip:
            T_base = T @ _flip(model, rng)
        dR = axis_angle_to_matrix(axes[i], angle)
        out[i] = perturb_about_centroid(T_base, model.centroid, dR, t_mag * dirs[i])
    return out


def with_init_profile(
    frames: Sequence[Frame], models_of: Callable[[Frame], Sequence[ObjectModel]], profile: str, seed: int
) -> list[Frame]:
    """Copies of ``frames`` whose initial poses are redrawn from their ground truth with ``profile``: the same
    scenes, views and noise, another initial error (``bench/refine.py --tail heavy``). Frame i draws from the
    generator seeded ``(seed, i)``; ``meta["init_source"]`` names the profile.

    Args:
        frames: frames with ``gt_poses``; models_of: frame -> its M object models (in ``object_ids`` order).
    """
    out = []
    for i, f in enumerate(frames):
        if f.gt_poses is None:
            raise ValueError(f"frame {i} has no ground truth to draw initial poses from")
        init = sample_init_poses(f.gt_poses, models_of(f), np.random.default_rng([int(seed), i]), profile=profile)
        out.append(replace(f, init_poses=init, meta={**f.meta, "init_source": profile}))
    return out
