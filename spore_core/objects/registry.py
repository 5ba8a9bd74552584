"""Object models and the registry that maps ids to them.

An :class:`ObjectModel` holds everything the refiner, the plausibility module and the metrics need about one
object: its mesh in its canonical frame (metres), sampled surface points with normals, diameter, volume
centroid, symmetry class and the discrete set of symmetry transforms.
"""

from __future__ import annotations

import re
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace

import numpy as np
import trimesh

from spore_core.objects.symmetry import SYMMETRY_CLASSES, symmetry_transforms

N_SURFACE_POINTS = 4096  # as the reference code samples each model
#: a BOP-style class name, as pose estimators publish it ("ycbv-obj_000002", "obj_000002"): the number is the id
BOP_CLASS_NAME = re.compile(r"^(?:[A-Za-z0-9]+-)?obj_(\d{1,6})$")
#: instance models kept per registry (:meth:`ObjectRegistry.instances`), beyond which the oldest are dropped
MAX_INSTANCE_MODELS = 1024


#: Largest coordinate of a model in its own frame, metres: the objects a refiner sees are well under a metre
MAX_MODEL_COORDINATE_M = 10.0
#: Smallest extent of a model (its bounding box's longest side), metres
MIN_MODEL_EXTENT_M = 1e-3
#: Smallest thickness of a model's points about their plane of best fit (RMS distance, metres): below it the
#: points are taken as coplanar (or fewer than 4 distinct), which surface reconstruction cannot close
MIN_MODEL_THICKNESS_M = 1e-6


def check_model_points(points: np.ndarray, where: str) -> np.ndarray:
    """(N, 3) float64 model points or mesh vertices (metres), checked in numpy before a mesh library sees them:
    every value finite, within :data:`MAX_MODEL_COORDINATE_M`, spanning at least :data:`MIN_MODEL_EXTENT_M` and
    not coplanar (:data:`MIN_MODEL_THICKNESS_M`).

    Raises:
        ValueError: ``where`` and the reason, in one line.
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < 4:
        raise ValueError(f"{where}: need at least 4 points of 3 coordinates, got shape {p.shape}")
    bad = ~np.isfinite(p).all(axis=1)
    if bad.any():
        k = int(np.argmax(bad))
        raise ValueError(f"{where}: point {k} has a non-finite coordinate {p[k].tolist()}")
    far = np.abs(p).max(axis=1) >= MAX_MODEL_COORDINATE_M
    if far.any():
        k = int(np.argmax(far))
        raise ValueError(f"{where}: point {k} {p[k].tolist()} lies beyond {MAX_MODEL_COORDINATE_M:g} m of the origin")
    extent = float(np.max(p.max(axis=0) - p.min(axis=0)))
    if extent < MIN_MODEL_EXTENT_M:
        raise ValueError(f"{where}: the points span {extent:.3g} m, less than {MIN_MODEL_EXTENT_M:g} m")
    centred = p - p.mean(axis=0)
    thickness = float(np.sqrt(max(np.linalg.eigvalsh(centred.T @ centred / len(p))[0], 0.0)))
    if thickness < MIN_MODEL_THICKNESS_M:
        raise ValueError(f"{where}: the points are coplanar (or fewer than 4 distinct), no closed surface")
    return p


@dataclass(frozen=True, eq=False)
class ObjectModel:
    """One rigid object.

    Attributes:
        id: object id as in the label image (YCB-Video class id for the built-ins).
        name: e.g. "002_master_chef_can".
        mesh: watertight-ish trimesh in the canonical object frame, metres.
        symmetry: one of :data:`spore_core.objects.symmetry.SYMMETRY_CLASSES`.
        symmetries: (S, 4, 4) object-from-object transforms mapping the mesh onto itself, identity first.
        points: (N, 3) surface points (object frame, metres), fixed seed.
        normals: (N, 3) outward unit normals at ``points``.
        diameter: largest distance between two surface points, metres.
        centroid: (3,) volume centroid (centre of mass at uniform density), metres.
        radius: largest distance of a surface point from ``centroid``, metres (the policy's normaliser).
    """

    id: int
    name: str
    mesh: trimesh.Trimesh
    symmetry: str
    symmetries: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    diameter: float
    centroid: np.ndarray
    radius: float

    @property
    def is_symmetric(self) -> bool:
        return len(self.symmetries) > 1


#: a surface area this many times its bounding box's marks a mesh of overlapping or crumpled triangles (real
#: object models: 0.3 to 1.5); even sampling's neighbour search on such a mesh grows with the square of the sample
#: count (a 200 KB PLY of 10k random triangles took 900 MB, a 13 MB one 3 GB), so it is sampled uniformly
MAX_AREA_TO_BOX_AREA = 10.0


def _surface_samples(mesh: trimesh.Trimesh, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """About ``n`` evenly spread surface points (object frame, metres) and their face indices; uniform random
    samples for meshes of overlapping triangles (:data:`MAX_AREA_TO_BOX_AREA`), whose even sampling is
    unbounded in memory."""
    a, b, c = (float(x) for x in mesh.extents)
    box_area = 2.0 * (a * b + b * c + c * a)
    if box_area <= 0 or mesh.area > MAX_AREA_TO_BOX_AREA * box_area:
        return trimesh.sample.sample_surface(mesh, n, seed=seed)
    return trimesh.sample.sample_surface_even(mesh, n, seed=seed)


def make_object_model(
    obj_id: int,
    name: str,
    mesh: trimesh.Trimesh,
    symmetry: str = "none",
    symmetries: np.ndarray | None = None,
    n_points: int = N_SURFACE_POINTS,
    seed: int = 0,
) -> ObjectModel:
    """Build an :class:`ObjectModel` from a mesh in metres.

    ``symmetries`` overrides the transforms derived from ``symmetry`` (e.g. those listed in a BOP
    models_info.json); they are taken as given, identity is prepended if missing.
    """
    if symmetry not in SYMMETRY_CLASSES:
        raise ValueError(f"unknown symmetry class {symmetry!r}; expected one of {sorted(SYMMETRY_CLASSES)}")
    if len(mesh.faces) == 0:
        raise ValueError(f"object {obj_id} ({name}): mesh has no faces")
    rng = np.random.default_rng(seed)
    pts, face_idx = _surface_samples(mesh, n_points, int(rng.integers(1 << 31)))
    if len(pts) < n_points:  # sample_surface_even can return fewer; top up uniformly
        extra, extra_idx = trimesh.sample.sample_surface(mesh, n_points - len(pts), seed=int(rng.integers(1 << 31)))
        pts = np.concatenate([pts, extra])
        face_idx = np.concatenate([face_idx, extra_idx])
    normals = mesh.face_normals[face_idx]
    if mesh.is_volume:
        centroid = np.asarray(mesh.center_mass, dtype=np.float64)
    else:  # open meshes (scanned models): the hull's centroid is the best stand-in for the centre of mass
        centroid = np.asarray(mesh.convex_hull.center_mass, dtype=np.float64)
    hull = mesh.convex_hull.vertices
    diameter = (
        float(np.max(np.linalg.norm(hull[:, None] - hull[None], axis=-1)))
        if len(hull) < 3000
        else float(np.linalg.norm(mesh.extents))
    )
    radius = float(np.max(np.linalg.norm(np.asarray(mesh.vertices) - centroid, axis=-1)))
    if symmetries is None:
        symmetries = symmetry_transforms(symmetry, mesh)
    else:
        symmetries = np.asarray(symmetries, dtype=np.float64).reshape(-1, 4, 4)
        if not np.allclose(symmetries[0], np.eye(4)):
            symmetries = np.concatenate([np.eye(4)[None], symmetries])
    return ObjectModel(
        id=int(obj_id),
        name=name,
        mesh=mesh,
        symmetry=symmetry,
        symmetries=symmetries,
        points=np.asarray(pts, dtype=np.float64),
        normals=np.asarray(normals, dtype=np.float64),
        diameter=diameter,
        centroid=centroid,
        radius=radius,
    )


@dataclass
class ObjectRegistry(Mapping[int, ObjectModel]):
    """Ids -> :class:`ObjectModel`. Behaves as a read-only mapping."""

    models: dict[int, ObjectModel] = field(default_factory=dict)
    #: (class id, instance id) -> the class's model under the instance id, kept so that what is cached per model
    #: (ray casters, k-d trees) is made once per instance, not once per frame
    _instance_models: dict[tuple[int, int], ObjectModel] = field(default_factory=dict, repr=False, compare=False)

    def __getitem__(self, obj_id: int) -> ObjectModel:
        try:
            return self.models[int(obj_id)]
        except KeyError:
            raise KeyError(f"object id {obj_id} is not in the registry (known: {sorted(self.models)})") from None

    def __iter__(self) -> Iterator[int]:
        return iter(sorted(self.models))

    def __len__(self) -> int:
        return len(self.models)

    def add(self, model: ObjectModel) -> None:
        """Add ``model``; its id must be new and below :data:`spore_core.frame.CLUTTER_LABEL_BASE` (larger mask
        values are clutter, never an object's)."""
        from spore_core.frame import CLUTTER_LABEL_BASE

        if model.id in self.models:
            raise ValueError(f"duplicate object id {model.id}")
        if model.id >= CLUTTER_LABEL_BASE:
            raise ValueError(
                f"object id {model.id} is not below {CLUTTER_LABEL_BASE} (mask values from there on are clutter)"
            )
        self.models[model.id] = model

    def by_name(self, name: str) -> ObjectModel:
        for m in self.models.values():
            if m.name == name:
                return m
        raise KeyError(f"no object named {name!r}")

    def resolve_class(self, class_id: str) -> int | None:
        """The registry id a detector's class names: a registry name ("002_master_chef_can"), a BOP name
        ("ycbv-obj_000002", "obj_000002") or a number ("2"); None when it names no object of this registry."""
        text = str(class_id).strip()
        bop = BOP_CLASS_NAME.match(text)
        number = bop.group(1) if bop else text if text.isdigit() and len(text) <= 6 else None
        if number is not None:
            return int(number) if int(number) in self else None
        try:
            return self.by_name(text).id
        except KeyError:
            return None

    def instances(self, instance_ids: Sequence[int], class_ids: Sequence[int]) -> ObjectRegistry:
        """A registry of the instances: instance id -> its class's model under the instance id (``model.id`` is
        what the labels hold), geometry shared; instances of a class this registry does not know are left out."""
        out = ObjectRegistry()
        for inst, cls in zip(instance_ids, class_ids):
            inst, cls = int(inst), int(cls)
            if cls not in self:
                continue
            model = self._instance_models.get((cls, inst))
            if model is None:
                if len(self._instance_models) >= MAX_INSTANCE_MODELS:
                    self._instance_models.pop(next(iter(self._instance_models)))
                base = self[cls]
                model = base if inst == cls else replace(base, id=inst)
                self._instance_models[(cls, inst)] = model
            out.models[inst] = model
        return out
