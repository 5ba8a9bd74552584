"""Signed distance of object points to the rest of the scene (the table plane and the other objects).

For a point x of object i and another object j, the k nearest surface samples y_1..y_k of j (with outward normals
n_1..n_k) decide: x is inside j when more than ``quorum * k`` of them satisfy ``n . (y - x) > 0`` (x lies behind
their tangent planes). The distance magnitude is that to the nearest sample, negative inside. The plane distance is
the height ``n_p . x + d``. The scene distance is the minimum over the plane and all other objects (and, for
the plausibility classes, the observed clutter of :mod:`spore_core.scene.clutter`); it is the policy's 7th
observation channel (objects and plane only) and what the plausibility classes are built on.

Two implementations of this rule exist, for two different jobs (tests/test_surface_distance.py checks they agree):
- here, :func:`scene_contacts` / :func:`surface_distance`: numpy float64 + scipy k-d trees (one per model, built
  once, queried in the model frame) over the *full* model samples, exact k nearest neighbours, plus the support
  flags the plausibility classes need (the neighbours' normals against gravity). Run once per frame on the CPU by
  :mod:`spore_core.assessment.plausibility`. Points outside another object's bounding box grown by ``cutoff_m``
  (tested in that object's frame) skip it, so the scene distance is exact wherever it is below ``cutoff_m`` and at
  least ``cutoff_m`` elsewhere (the plane term is always exact).
- :func:`spore_core.agent.scene_distance.scene_surface_distance`: the policy's 7th channel, recomputed after every
  one of the ~10 steps per frame for all objects at once, batched torch (float32, on the policy's device) on the
  policy's few hundred reference samples per object. A k-d tree cannot be rebuilt and queried per step on the
  GPU, and on the CPU a top-k over the distance matrix costs ~10x the matrix itself, so it votes with the samples
  within a band of the nearest one instead of exactly k. Same nearest-sample magnitude; the inside vote can
  differ within a few millimetres of a surface.
"""

from __future__ import annotations

import weakref
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial import cKDTree

from spore_core.objects.registry import ObjectModel

if TYPE_CHECKING:
    from spore_core.scene.clutter import ClutterSurface

DEFAULT_K = 10
DEFAULT_QUORUM = 0.8
DEFAULT_EPS_M = 0.01
DEFAULT_CUTOFF_M = 0.1
DEFAULT_SUPPORT_ANGLE_DEG = 20.0
DEFAULT_EDGE_BAND_M = 0.002

_TREES: weakref.WeakKeyDictionary[ObjectModel, cKDTree] = weakref.WeakKeyDictionary()


def _tree_for(model: ObjectModel) -> cKDTree:
    """The model's k-d tree over its object-frame surface samples (cached per model object)."""
    tree = _TREES.get(model)
    if tree is None:
        tree = cKDTree(np.asarray(model.points, dtype=np.float64))
        _TREES[model] = tree
    return tree


@dataclass
class SceneContacts:
    """Per-point scene distances of M objects with N query points each.

    Attributes:
        distance: (M, N) signed distance to the scene (min over plane and other objects), metres.
        plane_distance: (M, N) signed height above the plane, metres (+inf without a plane).
        object_distance: (M, N) min signed distance to the other objects and the observed clutter, metres (+inf
            when none is near).
        supported: (M, N) bool: in contact (|d| < eps) with the plane, or with another object (or the clutter)
            whose k nearest normals point against gravity by the quorum.
        eps: the contact tolerance used, metres.
    """

    distance: np.ndarray
    plane_distance: np.ndarray
    object_distance: np.ndarray
    supported: np.ndarray
    eps: float

    @property
    def contact(self) -> np.ndarray:
        """(M, N) bool |d| < eps."""
        return np.abs(self.distance) < self.eps

    @property
    def intersecting(self) -> np.ndarray:
        """(M, N) bool d < -eps."""
        return self.distance < -self.eps


def _check_inputs(
    points: np.ndarray, models: Sequence[ObjectModel], poses: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    points = np.asarray(points, dtype=np.float64)
    poses = np.asarray(poses, dtype=np.float64)
    if points.ndim != 3 or points.shape[2] != 3:
        raise ValueError(f"points must be (M, N, 3), got {points.shape}")
    if poses.shape != (points.shape[0], 4, 4):
        raise ValueError(f"poses must be (M={points.shape[0]}, 4, 4), got {poses.shape}")
    if len(models) != points.shape[0]:
        raise ValueError(f"got {len(models)} models for {points.shape[0]} point sets")
    if not np.all(np.isfinite(points)) or not np.all(np.isfinite(poses)):
        raise ValueError("points and poses must be finite")
    return points, poses


def scene_contacts(
    points: np.ndarray,
    models: Sequence[ObjectModel],
    poses: np.ndarray,
    plane: np.ndarray | None,
    *,
    eps: float = DEFAULT_EPS_M,
    k: int = DEFAULT_K,
    quorum: float = DEFAULT_QUORUM,
    cutoff_m: float = DEFAULT_CUTOFF_M,
    normals: np.ndarray | None = None,
    support_angle_deg: float = DEFAULT_SUPPORT_ANGLE_DEG,
    object_support_angle_deg: float | None = None,
    edge_band_m: float = DEFAULT_EDGE_BAND_M,
    clutter: ClutterSurface | None = None,
) -> SceneContacts:
    """Scene distances and support of every query point (numpy / k-d tree path).

    The plausibility path: float64, exact k nearest neighbours among all of a model's samples, support flags, once
    per frame on the CPU. The policy's channel, recomputed after every step for all objects at once on the
    policy's device, is the batched torch kernel :func:`spore_core.agent.scene_distance.scene_surface_distance` (no
    k-d tree per step there, and a band vote instead of a top-k); tests/test_surface_distance.py checks that both
    agree on the same scene.

    Args:
        points: (M, N, 3) query points of each object in the camera frame, metres (usually its model samples
            under its pose).
        models: the M objects (their surface samples and normals represent them as obstacles).
        poses: (M, 4, 4) camera-from-object poses of those objects.
        plane: (4,) table plane ``n . x + d = 0`` with n towards the camera, or None (objects only).
        eps: contact tolerance, metres.
        k: neighbours per other object; quorum: fraction of them that must agree (strictly more than).
        cutoff_m: other objects whose bounding box (grown by this) does not contain a point are ignored for it.
        normals: (M, N, 3) outward camera-frame normals of the query points, or None. When given, a point
            supports on the table only where its surface faces the table (normal within ``support_angle_deg``
            of gravity) or where it is within ``edge_band_m`` of the object's lowest point (the edge or rim a
            tilted object stands on):
            a flat table carries weight only there, and without this the eps band of a tilted face (2 cm deep at
            30 deg for eps = 1 cm) would pass for a support polygon.
        support_angle_deg: that tolerance, degrees.
        edge_band_m: that band above the lowest point, metres.
        object_support_angle_deg: the same test against the mean normal of the supporting object's neighbours,
            or None to skip it (the default: object surfaces are sampled every few mm and often curved, so
            their local normals are too noisy for it; the up-quorum alone decides, as in the reference).
        clutter: the observed surface of objects without a pose (:mod:`spore_core.scene.clutter`), one more
            obstacle within ``cutoff_m`` (inside by its own rule, supporting by the up-quorum), or None.
    """
    points, poses = _check_inputs(points, models, poses)
    if k < 1 or not 0.0 <= quorum < 1.0 or eps <= 0:
        raise ValueError(f"need k >= 1, 0 <= quorum < 1, eps > 0; got k={k}, quorum={quorum}, eps={eps}")
    if normals is not None:
        normals = np.asarray(normals, dtype=np.float64)
        if normals.shape != points.shape:
            raise ValueError(f"normals {normals.shape} must match points {points.shape}")
    cos_obj = None if object_support_angle_deg is None else float(np.cos(np.deg2rad(object_support_angle_deg)))
    n_up, d_plane, supported = _plane_contacts(points, plane, normals, eps, support_angle_deg, edge_band_m)
    rule = _VoteRule(eps=eps, k=k, need=int(np.floor(quorum * k)) + 1, cutoff_m=cutoff_m, cos_obj=cos_obj)
    d_obj = np.full(points.shape[:2], np.inf)
    spheres = _bounding_spheres(points)
    for j in range(len(models)):
        _add_object_contacts(j, points, spheres, models, poses, n_up, normals, rule, d_obj, supported)
    if clutter is not None and points.shape[0] * points.shape[1]:
        _add_clutter_contacts(clutter, points, n_up, rule, d_obj, supported)
    distance = np.minimum(d_plane, d_obj)
    return SceneContacts(distance=distance, plane_distance=d_plane, object_distance=d_obj, supported=supported, eps=eps)


def _plane_contacts(
    points: np.ndarray,
    plane: np.ndarray | None,
    normals: np.ndarray | None,
    eps: float,
    support_angle_deg: float,
    edge_band_m: float,
) -> tuple[np.ndarray | None, np.ndarray, np.ndarray]:
    """The table's part of :func:`scene_contacts`.

    Args:
        points: (M, N, 3) camera-frame query points, metres; normals: (M, N, 3) their outward normals or None.
        plane: (4,) camera-frame plane or None; eps, support_angle_deg, edge_band_m: as in :func:`scene_contacts`.
    Returns:
        the (3,) unit up direction (None without a plane), (M, N) signed heights above the plane in metres (+inf
        without a plane) and (M, N) bool support by the table.
    """
    M, N, _ = points.shape
    if plane is None:
        return None, np.full((M, N), np.inf), np.zeros((M, N), dtype=bool)
    plane = np.asarray(plane, dtype=np.float64)
    if plane.shape != (4,):
        raise ValueError(f"plane must be (4,), got {plane.shape}")
    cos_face = float(np.cos(np.deg2rad(support_angle_deg)))
    n_up = plane[:3] / np.linalg.norm(plane[:3])
    d_plane = points @ n_up + plane[3] / np.linalg.norm(plane[:3])
    supported = np.abs(d_plane) < eps  # the table always supports
    if normals is not None:
        # an object's lowest samples are where it touches the table (its edge or rim when tilted); they
        # sit up to a few mm above the true contact because the samples are a few mm apart
        lowest = d_plane - d_plane.min(axis=1, keepdims=True) < edge_band_m
        supported &= (normals @ n_up < -cos_face) | lowest
    return n_up, d_plane, supported


@dataclass(frozen=True)
class _VoteRule:
    """The settings of :func:`scene_contacts` its obstacle steps share: ``need`` = the votes of the k nearest
    samples that make "more than quorum * k"; ``cos_obj`` = the cosine of ``object_support_angle_deg`` or None."""

    eps: float
    k: int
    need: int
    cutoff_m: float
    cos_obj: float | None


def _bounding_spheres(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(M, N, 3) query points -> (M, 3) centres and (M,) radii (metres) of spheres around each object's points."""
    M, N, _ = points.shape
    q_ctr = 0.5 * (points.min(axis=1) + points.max(axis=1)) if N else np.zeros((M, 3))  # (M, 3)
    q_rad = np.linalg.norm(points - q_ctr[:, None], axis=-1).max(axis=1) if N else np.zeros(M)  # (M,)
    return q_ctr, q_rad


def _near_points(
    j: int,
    points: np.ndarray,
    spheres: tuple[np.ndarray, np.ndarray],
    model: ObjectModel,
    pose: np.ndarray,
    cutoff_m: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The query points of the other objects within object ``j``'s bounding box grown by ``cutoff_m``.

    The bounding spheres of each object's query points go first: a pair whose spheres are apart has no point in
    the other's grown box, so it is skipped before any per-point work (most pairs of a scene); in cluttered scenes
    the points in the grown box are a small fraction.

    Args:
        points: (M, N, 3) camera-frame query points, metres; spheres: their :func:`_bounding_spheres`;
        model, pose: object j and its (4, 4) camera-from-object pose.
    Returns:
        (n,) object and (n,) point indices of the near points and their (n, 3) coordinates in object j's frame,
        or None when there are none.
    """
    M = points.shape[0]
    q_ctr, q_rad = spheres
    R, t = pose[:3, :3], pose[:3, 3]
    lo, hi = np.asarray(model.mesh.bounds, dtype=np.float64)
    lo, hi = lo - cutoff_m, hi + cutoff_m
    box_ctr = R @ (0.5 * (lo + hi)) + t
    box_rad = 0.5 * float(np.linalg.norm(hi - lo))
    reach = np.linalg.norm(q_ctr - box_ctr, axis=1) - q_rad  # lower bound on a point's distance to box_ctr
    others = [i for i in range(M) if i != j and reach[i] <= box_rad * (1.0 + 1e-9) + 1e-12]
    if not others:
        return None
    x_all = (points[others] - t) @ R  # (len(others), N, 3) = R^T (x - t)
    near = np.all((x_all > lo) & (x_all < hi), axis=-1)
    if not np.any(near):
        return None
    oi, pi = np.nonzero(near)
    return np.asarray(others)[oi], pi, x_all[oi, pi]


def _add_object_contacts(
    j: int,
    points: np.ndarray,
    spheres: tuple[np.ndarray, np.ndarray],
    models: Sequence[ObjectModel],
    poses: np.ndarray,
    n_up: np.ndarray | None,
    normals: np.ndarray | None,
    rule: _VoteRule,
    d_obj: np.ndarray,
    supported: np.ndarray,
) -> None:
    """Object ``j`` as an obstacle of the others' points: lowers ``d_obj`` (M, N) to the signed distances to it
    and sets ``supported`` (M, N) where it carries a point, in place (arguments as in :func:`scene_contacts`)."""
    mj = models[j]
    found = _near_points(j, points, spheres, mj, poses[j], rule.cutoff_m)
    if found is None:
        return
    qi, pi, x = found
    R = poses[j, :3, :3]
    need, eps, cos_obj = rule.need, rule.eps, rule.cos_obj
    kk = min(rule.k, len(mj.points))
    dist, idx = _tree_for(mj).query(x, k=kk)
    dist, idx = dist.reshape(len(x), kk), idx.reshape(len(x), kk)
    y, ny = mj.points[idx], mj.normals[idx]  # (n, k, 3)
    inside = (np.einsum("nkc,nkc->nk", ny, y - x[:, None]) > 0).sum(axis=1) >= min(need, kk)
    d = np.where(inside, -dist[:, 0], dist[:, 0])
    np.minimum.at(d_obj, (qi, pi), d)
    if n_up is None:
        return
    ok = ((ny @ (R.T @ n_up) > 0).sum(axis=1) >= min(need, kk)) & (np.abs(d) < eps)
    if normals is not None and cos_obj is not None:  # facing the neighbours' mean normal (j frame)
        mean_n = ny.mean(axis=1)
        mean_n /= np.maximum(np.linalg.norm(mean_n, axis=1, keepdims=True), 1e-12)
        ok &= np.einsum("nc,nc->n", normals[qi, pi] @ R, mean_n) < -cos_obj
    supported[qi[ok], pi[ok]] = True


def _add_clutter_contacts(
    clutter: ClutterSurface,
    points: np.ndarray,
    n_up: np.ndarray | None,
    rule: _VoteRule,
    d_obj: np.ndarray,
    supported: np.ndarray,
) -> None:
    """The observed clutter as one more obstacle: lowers ``d_obj`` (M, N) and sets ``supported`` (M, N) in place."""
    M, N, _ = points.shape
    d_clu, up_clu = clutter.contacts(points.reshape(-1, 3), n_up, k=rule.k, need=rule.need, cutoff_m=rule.cutoff_m)
    d_clu, up_clu = d_clu.reshape(M, N), up_clu.reshape(M, N)
    np.minimum(d_obj, d_clu, out=d_obj)
    supported |= up_clu & (np.abs(d_clu) < rule.eps)


def surface_distance(
    points: np.ndarray,
    normals: np.ndarray | None,
    models: Sequence[ObjectModel],
    poses: np.ndarray,
    plane: np.ndarray | None,
    **kwargs,
) -> np.ndarray:
    """(M, N) signed distance in metres of each object's points to the scene (see :func:`scene_contacts`).

    ``normals`` (M, N, 3) of the query points are accepted but unused: the sign comes from the *other* surfaces'
    normals, so they may be None.
    """
    if normals is not None and np.shape(normals) != np.shape(points):
        raise ValueError(f"normals {np.shape(normals)} must match points {np.shape(points)}")
    return scene_contacts(points, models, poses, plane, **kwargs).distance
