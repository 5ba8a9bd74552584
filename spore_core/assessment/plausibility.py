"""Scene-level physical plausibility of object poses (SporeAgent's intersecting / floating / stable classes).

Per object, from the scene distances of its model samples under its pose (:mod:`spore_core.scene.surface_distance`):
- intersecting: any point deeper than eps inside the table, another object or the observed clutter (objects
  without a pose, :mod:`spore_core.scene.clutter`);
- floating: no point in contact (|d| < eps);
- feasible: neither;
- stable: feasible, and the centre of mass (the mesh's volume centroid) projected along gravity lies inside the
  2-D convex hull of the supported points, in the plane frame; a supported point is in contact with the table
  or an upward-facing object (or clutter) surface *and faces it* (normals anti-parallel within 20 deg, see
  :func:`spore_core.scene.surface_distance.scene_contacts`);
- plausible: feasible and stable.
Without a plausible supporting plane there is no gravity, so every object is "unknown" (flags None).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from spore_core.frame import Frame
from spore_core.objects.registry import ObjectModel, ObjectRegistry
from spore_core.scene.clutter import ClutterSurface, clutter_surface
from spore_core.scene.plane import PlaneFit, as_plane_fit, fit_plane, plane_basis
from spore_core.scene.surface_distance import DEFAULT_EPS_M, scene_contacts

STATUSES = ("intersecting", "floating", "unstable", "plausible", "unknown")
DEFAULT_N_POINTS = 1024


@dataclass
class ObjectPlausibility:
    """Plausibility of one object's pose.

    Attributes:
        obj_id, name: the object.
        status: one of :data:`STATUSES` (the first class that applies, in that order).
        intersecting, floating, feasible, stable, plausible: class flags, None when unknown (no plane).
        n_contact: points with |d| < eps; n_intersecting: points with d < -eps; n_supported: supported points.
        penetration_m: deepest penetration (>= 0), metres.
        support_margin_m: signed 2-D distance of the projected centre of mass to the support polygon's boundary,
            + inside (distance to the nearest edge), - outside (largest violated edge distance); -inf when there
            is no supported point, and the distance to the points' segment (negative) when they are collinear.
    """

    obj_id: int
    name: str
    status: str
    intersecting: bool | None
    floating: bool | None
    feasible: bool | None
    stable: bool | None
    plausible: bool | None
    n_contact: int
    n_intersecting: int
    n_supported: int
    penetration_m: float
    support_margin_m: float


@dataclass
class FramePlausibility:
    """The objects' records (list-like, in ``poses`` order) and a scene summary."""

    objects: list[ObjectPlausibility]
    plane: PlaneFit | None
    eps: float = DEFAULT_EPS_M
    notes: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.objects)

    def __iter__(self) -> Iterator[ObjectPlausibility]:
        return iter(self.objects)

    def __getitem__(self, i: int) -> ObjectPlausibility:
        return self.objects[i]

    @property
    def n_known(self) -> int:
        return sum(o.status != "unknown" for o in self.objects)

    @property
    def n_plausible(self) -> int:
        return sum(o.status == "plausible" for o in self.objects)

    @property
    def rate(self) -> float | None:
        """Plausible fraction of the objects with a known status; None when none is known."""
        return self.n_plausible / self.n_known if self.n_known else None

    def counts(self) -> dict[str, int]:
        """status -> number of objects."""
        return {s: sum(o.status == s for o in self.objects) for s in STATUSES}


def support_margin(support_2d: np.ndarray, com_2d: np.ndarray) -> float:
    """Signed distance (+ inside) of a 2-D point to the convex hull of (S, 2) points; see ObjectPlausibility."""
    support_2d = np.asarray(support_2d, dtype=np.float64)
    com_2d = np.asarray(com_2d, dtype=np.float64)
    if len(support_2d) == 0:
        return float("-inf")
    centred = support_2d - support_2d.mean(axis=0)
    sv = np.linalg.svd(centred, compute_uv=False) if len(support_2d) > 1 else np.zeros(2)
    # A (near-)collinear set has no area: its hull is a segment, nothing can balance on it.
    if len(support_2d) < 3 or sv[1] < 1e-6 * max(1.0, np.sqrt(len(support_2d))):
        a = support_2d[np.argmin(centred @ (sv_dir := _main_dir(centred)))]
        b = support_2d[np.argmax(centred @ sv_dir)]
        ab = b - a
        s = np.clip(((com_2d - a) @ ab) / max(ab @ ab, 1e-18), 0.0, 1.0)
        return -float(np.linalg.norm(com_2d - (a + s * ab)))
    try:
        hull = ConvexHull(support_2d)
    except QhullError:
        return float("-inf")
    # equations: rows (nx, ny, off) with nx*x + ny*y + off <= 0 inside, unit normals
    return float(-np.max(hull.equations[:, :2] @ com_2d + hull.equations[:, 2]))


def _main_dir(centred: np.ndarray) -> np.ndarray:
    if len(centred) < 2 or not np.any(centred):
        return np.array([1.0, 0.0])
    return np.linalg.svd(centred, full_matrices=False)[2][0]


def unknown_plausibility(obj_id: int, name: str) -> ObjectPlausibility:
    """The record of an object whose plausibility is not known (no plane, or not evaluated)."""
    return ObjectPlausibility(
        obj_id, name, "unknown", None, None, None, None, None, 0, 0, 0, float("nan"), float("nan")
    )


def sample_model_points(
    models: Sequence[ObjectModel], poses: np.ndarray, n_points: int, with_normals: bool = False
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """(M, n, 3) camera-frame surface samples of each model under its pose (an even-stride subset, deterministic),
    and their (M, n, 3) camera-frame normals when ``with_normals``."""
    pts, nrm = [], []
    for m, T in zip(models, np.asarray(poses, dtype=np.float64)):
        idx = np.linspace(0, len(m.points) - 1, min(n_points, len(m.points))).astype(np.int64)
        pts.append(m.points[idx] @ T[:3, :3].T + T[:3, 3])
        nrm.append(m.normals[idx] @ T[:3, :3].T)
    n = min(len(p) for p in pts) if pts else 0
    P = np.stack([p[:n] for p in pts]) if pts else np.zeros((0, 0, 3))
    if not with_normals:
        return P
    return P, (np.stack([q[:n] for q in nrm]) if nrm else np.zeros((0, 0, 3)))


def evaluate_poses(
    models: Sequence[ObjectModel],
    poses: np.ndarray,
    plane: PlaneFit | np.ndarray | None,
    *,
    eps: float = DEFAULT_EPS_M,
    n_points: int = DEFAULT_N_POINTS,
    clutter: ClutterSurface | None = None,
    **contact_kwargs,
) -> FramePlausibility:
    """Classify M object poses against a plane (see the module docstring).

    Args:
        models: the M objects; poses: (M, 4, 4) camera-from-object, metres.
        plane: a :class:`PlaneFit`, a (4,) plane (taken as given), or None / a failed fit -> all "unknown".
        eps: contact tolerance, metres; n_points: model samples per object.
        clutter: the observed clutter of the frame (:func:`spore_core.scene.clutter.clutter_surface`), an
            obstacle as the other objects are, or None.
        contact_kwargs: forwarded to :func:`spore_core.scene.surface_distance.scene_contacts` (k, quorum, cutoff_m,
            support_angle_deg).
    """
    poses = np.asarray(poses, dtype=np.float64)
    if poses.shape != (len(models), 4, 4):
        raise ValueError(f"poses must be (M={len(models)}, 4, 4), got {poses.shape}")
    if eps <= 0:
        raise ValueError(f"eps must be > 0, got {eps}")
    if n_points < 3:
        raise ValueError(f"n_points must be >= 3, got {n_points}")
    fit = None if plane is None else as_plane_fit(plane)
    if fit is None or not fit.ok:
        why = "no plane given" if fit is None else f"no plausible plane: {fit.reason}"
        return FramePlausibility([unknown_plausibility(m.id, m.name) for m in models], fit, eps, [why])
    pts, nrm = sample_model_points(models, poses, n_points, with_normals=True)
    # the classes only look at |d| < eps, so farther object distances need not be exact
    contact_kwargs.setdefault("cutoff_m", 2.0 * eps)
    sc = scene_contacts(pts, models, poses, fit.plane, eps=eps, normals=nrm, clutter=clutter, **contact_kwargs)
    basis = plane_basis(fit.plane)  # (2, 3): projecting along the normal = along gravity
    records = []
    for i, m in enumerate(models):
        d = sc.distance[i]
        n_contact = int(np.sum(np.abs(d) < eps))
        n_inter = int(np.sum(d < -eps))
        sup = sc.supported[i] & (np.abs(d) < eps)  # a point pushed into something does not support
        intersecting = n_inter > 0
        floating = n_contact == 0
        feasible = not intersecting and not floating
        com = poses[i, :3, :3] @ m.centroid + poses[i, :3, 3]
        margin = support_margin(pts[i, sup] @ basis.T, basis @ com)
        stable = bool(feasible and margin > 0)
        status = "intersecting" if intersecting else "floating" if floating else "plausible" if stable else "unstable"
        records.append(
            ObjectPlausibility(
                obj_id=int(m.id),
                name=m.name,
                status=status,
                intersecting=intersecting,
                floating=floating,
                feasible=feasible,
                stable=stable,
                plausible=stable,
                n_contact=n_contact,
                n_intersecting=n_inter,
                n_supported=int(sup.sum()),
                penetration_m=float(max(0.0, -d.min())) if len(d) else 0.0,
                support_margin_m=margin,
            )
        )
    return FramePlausibility(records, fit, eps)


def evaluate_frame(
    frame: Frame,
    registry: ObjectRegistry,
    poses: np.ndarray,
    plane: PlaneFit | np.ndarray | None = None,
    eps: float = DEFAULT_EPS_M,
    n_points: int = DEFAULT_N_POINTS,
    seed: int = 0,
    **contact_kwargs,
) -> FramePlausibility:
    """Plausibility of ``poses`` (M, 4, 4) of ``frame.object_ids``; the plane is fitted on the frame when None.
    The frame's clutter (labels in the clutter range, :data:`spore_core.frame.CLUTTER_LABEL_BASE`) is excluded
    from the plane fit and is an obstacle through its observed depth (:mod:`spore_core.scene.clutter`).

    Args:
        frame: the observation (depth, K, labels used for the plane fit and the clutter).
        registry: the object models.
        poses: (M, 4, 4) camera-from-object poses in ``frame.object_ids`` order, metres.
        plane: a given plane (:class:`PlaneFit` or (4,) array), or None to RANSAC it on the background.
        eps: contact tolerance, metres (default 1 cm).
        n_points: model samples per object.
        seed: RANSAC seed.
    """
    models = [registry[int(i)] for i in frame.object_ids]
    if plane is None:
        plane = fit_plane(frame.depth, frame.K, frame.labels, seed)
    clutter = frame.memo("clutter_surface", lambda: clutter_surface(frame.depth, frame.K, frame.labels))
    return evaluate_poses(models, poses, plane, eps=eps, n_points=n_points, clutter=clutter, **contact_kwargs)
