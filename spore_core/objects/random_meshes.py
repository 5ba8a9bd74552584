"""The ~1000 random meshes that pybullet ships (``pybullet_data/random_urdfs/<k>/<k>.obj``) as training objects.

They are read in place from the installed ``pybullet_data`` (never copied into the repository).

Split (fixed, independent of any seed): names are sorted numerically by folder number and every 10th one,
i.e. index ``i`` with ``i % 10 == 9`` in that order (folders 009, 019, ..., 999), is held out; the other 90 %
are the training split. Meshes are loaded lazily, one at a time on first access of their id.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial.distance import pdist

from spore_core.objects.registry import ObjectModel, ObjectRegistry, make_object_model

PREFIX = "random_urdfs/"
SPLITS = ("train", "held_out")
HELD_OUT_EVERY = 10
DIAMETER_RANGE_M = (0.06, 0.25)


@functools.lru_cache(maxsize=1)
def random_meshes_dir() -> Path:
    """Folder ``random_urdfs`` of the installed pybullet_data package."""
    import pybullet_data  # only the data path: no physics client is started

    path = Path(pybullet_data.getDataPath()) / "random_urdfs"
    if not path.is_dir():
        raise ValueError(f"pybullet_data has no random_urdfs folder at {path}")
    return path


@functools.lru_cache(maxsize=1)
def random_mesh_names() -> tuple[str, ...]:
    """All names ("random_urdfs/<k>") sorted numerically by folder number ``k``."""
    root = random_meshes_dir()
    numbers = sorted(int(p.parent.name) for p in root.glob("*/*.obj") if p.parent.name.isdigit())
    return tuple(f"{PREFIX}{k:03d}" for k in numbers)


def random_mesh_split(split: str = "train") -> list[str]:
    """Names in ``split`` ("train" or "held_out"); see the module docstring for the rule."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    names = random_mesh_names()
    held = [n for i, n in enumerate(names) if i % HELD_OUT_EVERY == HELD_OUT_EVERY - 1]
    if split == "held_out":
        return held
    held_set = set(held)
    return [n for n in names if n not in held_set]


def _mesh_path(name: str) -> Path:
    if not name.startswith(PREFIX):
        raise ValueError(f"random mesh name must look like '{PREFIX}123', got {name!r}")
    k = name[len(PREFIX) :]
    return random_meshes_dir() / k / f"{k}.obj"


def load_random_mesh(name: str, diameter: float) -> trimesh.Trimesh:
    """One random mesh as a watertight volume (metres), origin at its bounding-box centre.

    The OBJ's parts are merged and small holes filled; a mesh that is still not a volume is replaced by its
    convex hull (the plausibility module needs inside tests). Scaled so that its diameter (largest distance between two
    hull
    vertices) equals ``diameter`` (m).
    """
    if not diameter > 0:
        raise ValueError(f"diameter must be positive, got {diameter}")
    path = _mesh_path(name)
    if not path.is_file():
        raise ValueError(f"random mesh {name!r} not found at {path}")
    mesh = trimesh.load(path, force="mesh", process=True)
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"random mesh {name!r} ({path}) has no triangles")
    mesh.merge_vertices()
    if not mesh.is_volume:
        mesh.fill_holes()  # cheap fix for a few missing triangles
    if not mesh.is_volume:
        mesh = mesh.convex_hull
    mesh.apply_translation(-np.asarray(mesh.bounds).mean(axis=0))
    mesh.apply_scale(diameter / float(pdist(np.asarray(mesh.convex_hull.vertices)).max()))
    return mesh


class LazyObjectRegistry(ObjectRegistry):
    """An :class:`ObjectRegistry` whose models are built on first access of their id.

    Iteration and ``len`` do not build anything; ``values()``/``items()`` build every model.
    """

    def __init__(self, builders: dict[int, tuple[str, Callable[[], ObjectModel]]]):
        super().__init__()
        self._builders = dict(builders)

    def __getitem__(self, obj_id: int) -> ObjectModel:
        obj_id = int(obj_id)
        if obj_id not in self.models:
            if obj_id not in self._builders:
                raise KeyError(f"object id {obj_id} is not in the registry (known: {sorted(self._builders)})")
            self.models[obj_id] = self._builders[obj_id][1]()
        return self.models[obj_id]

    def __iter__(self) -> Iterator[int]:
        return iter(sorted(self._builders))

    def __len__(self) -> int:
        return len(self._builders)

    def __contains__(self, obj_id: object) -> bool:
        return obj_id in self._builders

    def add(self, model: ObjectModel) -> None:
        if model.id in self._builders:
            raise ValueError(f"duplicate object id {model.id}")
        self._builders[model.id] = (model.name, lambda: model)
        self.models[model.id] = model

    def by_name(self, name: str) -> ObjectModel:
        for obj_id, (n, _) in self._builders.items():
            if n == name:
                return self[obj_id]
        raise KeyError(f"no object named {name!r}")

    def name_of(self, obj_id: int) -> str:
        """Name of ``obj_id`` without building its model."""
        return self._builders[int(obj_id)][0]


def random_mesh_registry(
    split: str = "train",
    n: int | None = None,
    seed: int = 0,
    first_id: int = 101,
    n_points: int = 1024,
) -> LazyObjectRegistry:
    """``n`` random meshes of ``split`` (chosen without replacement by ``seed``) with ids ``first_id, ...``.

    Each gets a diameter drawn uniformly in :data:`DIAMETER_RANGE_M` (6-25 cm) from the same seed, symmetry
    "none", name "random_urdfs/<k>". ``n=None`` takes the whole split (in shuffled order).
    """
    names = random_mesh_split(split)
    if n is None:
        n = len(names)
    if not 0 < n <= len(names):
        raise ValueError(f"n must be in 1..{len(names)} for split {split!r}, got {n}")
    if first_id <= 0:
        raise ValueError(f"first_id must be positive (0 is the background label), got {first_id}")
    rng = np.random.default_rng(seed)
    chosen = rng.choice(len(names), size=n, replace=False)
    diameters = rng.uniform(*DIAMETER_RANGE_M, size=n)
    builders: dict[int, tuple[str, Callable[[], ObjectModel]]] = {}
    for k, (idx, diam) in enumerate(zip(chosen, diameters)):
        obj_id, name = first_id + k, names[int(idx)]

        def build(obj_id: int = obj_id, name: str = name, diam: float = float(diam)) -> ObjectModel:
            return make_object_model(obj_id, name, load_random_mesh(name, diam), "none", n_points=n_points)

        builders[obj_id] = (name, build)
    return LazyObjectRegistry(builders)
