"""Reading and writing object-model sets: BOP ``models/`` folders, YCB-Video ``models/<name>/``, YAML lists.

Units are always explicit: BOP models are in millimetres, YCB-Video models in metres, and a YAML entry must say
``units: m`` or ``units: mm``. Everything returned is in metres.
"""

from __future__ import annotations

import hashlib
import json
from collections import OrderedDict
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from spore_core.bounded_io import read_json
from spore_core.geometry import axis_angle_to_matrix, make_pose
from spore_core.objects.registry import (
    N_SURFACE_POINTS,
    ObjectModel,
    ObjectRegistry,
    check_model_points,
    make_object_model,
)
from spore_core.objects.symmetry import CONTINUOUS_STEP_DEG, SYMMETRY_CLASSES, YCBV_SYMMETRY, symmetry_transforms
from spore_core.text import short_repr
from spore_core.yaml_io import read_yaml

#: length unit name -> metres per unit
UNITS = {"m": 1.0, "mm": 1e-3}

#: non-standard models_info.json key written by :func:`write_bop_models` so a round trip keeps the class
SYMMETRY_CLASS_KEY = "spore_symmetry_class"


def _unit_scale(units: Any, where: str) -> float:
    if not isinstance(units, str) or units not in UNITS:
        raise ValueError(f"{where}: units must be one of {sorted(UNITS)}, got {short_repr(units)}")
    return UNITS[units]


#: Largest mesh (or points.xyz) file read, bytes. Real object models are far smaller (YCB-Video textured.obj and
#: BOP models: 1-30 MB); a mesh at the count limits below is ~80 MB as binary PLY, ~160 MB as OBJ text.
MAX_MESH_BYTES = 256 << 20
#: Most vertices a mesh file may declare (PLY header, STL triangle count x 3, OBJ ``v`` lines). The refiner
#: samples a few thousand surface points; 2 M vertices (48 MB as float64) already is a very dense scan.
MAX_MESH_VERTICES = 2_000_000
#: Most triangles (faces) a mesh file may declare; twice the vertices, as in a closed triangle mesh.
MAX_MESH_FACES = 4_000_000
#: Largest PLY header read when looking for ``end_header`` (real headers are a few hundred bytes).
MAX_PLY_HEADER_BYTES = 64 << 10
#: Largest BOP models_info.json read (30 objects with discrete symmetries: ~50 KB).
MAX_MODELS_INFO_BYTES = 16 << 20
#: Largest points.xyz read, bytes, and most points in it: YCB-Video's hold 2620 points (~80 KB); every point
#: is meshed by Poisson reconstruction at start-up (100 000 points take about 8 s on one core).
MAX_POINTS_FILE_BYTES = 16 << 20
MAX_MODEL_POINTS = 100_000


def _ply_counts(path: Path, head: bytes) -> dict[str, int]:
    """``element name count`` lines of a PLY header (``head``: the file's first bytes)."""
    end = head.find(b"end_header")
    if end < 0:
        raise ValueError(f"PLY header of {path} has no end_header within {MAX_PLY_HEADER_BYTES} bytes")
    counts: dict[str, int] = {}
    for line in head[:end].decode("ascii", "replace").splitlines():
        parts = line.split()
        if len(parts) == 3 and parts[0] == "element":
            try:
                counts[parts[1]] = int(parts[2])
            except ValueError:
                raise ValueError(f"PLY header of {path}: bad element line {line[:80]!r}") from None
    return counts


def _obj_counts(path: Path) -> dict[str, int]:
    """``v`` and ``f`` lines of an OBJ file, counted in 1 MiB blocks (the file is at most MAX_MESH_BYTES)."""
    n_v = n_f = 0
    tail = b"\n"
    with open(path, "rb") as fh:
        while block := fh.read(1 << 20):
            text = tail + block
            n_v += text.count(b"\nv ") + text.count(b"\nv\t")
            n_f += text.count(b"\nf ") + text.count(b"\nf\t")
            tail = block[-2:]  # a 3-byte pattern split between blocks is found (once) in the next one
    return {"vertex": n_v, "face": n_f}


def check_mesh_file(path: Path) -> None:
    """Refuse a mesh file too large to load (:data:`MAX_MESH_BYTES`, :data:`MAX_MESH_VERTICES`,
    :data:`MAX_MESH_FACES`), from its size and the counts its header declares, before anything is allocated.

    Raises:
        ValueError: naming ``path``, the count and the limit.
    """
    size = path.stat().st_size
    if size > MAX_MESH_BYTES:
        raise ValueError(f"mesh file {path} is {size} bytes, larger than the limit of {MAX_MESH_BYTES} bytes")
    suffix = path.suffix.lower()
    with open(path, "rb") as fh:
        head = fh.read(MAX_PLY_HEADER_BYTES)
    if suffix == ".ply" or head.startswith(b"ply"):
        counts = _ply_counts(path, head)
    elif suffix == ".obj":
        counts = _obj_counts(path)
    elif suffix == ".stl" and not head.lstrip().startswith(b"solid") and len(head) >= 84:
        n = int.from_bytes(head[80:84], "little")  # binary STL: triangle count after the 80-byte header
        counts = {"face": n, "vertex": 3 * n}
    else:
        counts = {}
    for kind, limit in (("vertex", MAX_MESH_VERTICES), ("face", MAX_MESH_FACES)):
        n = counts.get(kind, 0)
        if n > limit:
            word = "vertices" if kind == "vertex" else "faces"
            raise ValueError(f"mesh file {path} declares {n} {word}, more than the limit {limit}")


def _load_mesh(path: Path, scale: float, where: str) -> trimesh.Trimesh:
    """Any trimesh-loadable mesh file as one Trimesh scaled to metres (scenes are merged), after
    :func:`check_mesh_file`. Materials and textures are not read (geometry only)."""
    if not path.is_file():
        raise ValueError(f"{where}: mesh file {path} does not exist")
    try:
        check_mesh_file(path)
    except OSError as err:
        raise ValueError(f"{where}: cannot read mesh {path}: {err}") from err
    except ValueError as err:
        raise ValueError(f"{where}: {err}") from err
    extra = {"skip_materials": True} if path.suffix.lower() in (".obj", ".ply") else {}
    try:
        mesh = trimesh.load(path, force="mesh", process=True, **extra)
    except Exception as err:  # trimesh raises many types for unreadable files
        raise ValueError(f"{where}: cannot read mesh {path}: {str(err)[:300]}") from err
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"{where}: mesh {path} has no triangles")
    vertices = check_model_points(np.asarray(mesh.vertices, dtype=np.float64) * scale, f"{where}: mesh {path}")
    # geometry only: textured files split vertices along UV seams, which would make a closed mesh look open
    mesh = trimesh.Trimesh(vertices, np.asarray(mesh.faces), process=True)
    return mesh


# ------------------------------------------------------------------------------------------------------ BOP
def bop_symmetry_transforms(
    info: Mapping[str, Any], scale: float = 1e-3, step_deg: float = CONTINUOUS_STEP_DEG
) -> np.ndarray:
    """(S, 4, 4) symmetry transforms (metres) of one models_info.json entry, identity first.

    As the BOP toolkit does: the discrete set (plus identity) is combined with every sample of each continuous
    symmetry (rotation about ``axis`` through ``offset``, every ``step_deg``); translations are scaled by
    ``scale`` (model units -> metres).
    """
    discrete = [np.eye(4)]
    for flat in info.get("symmetries_discrete", []):
        T = np.asarray(flat, dtype=np.float64).reshape(4, 4).copy()
        T[:3, 3] *= scale
        discrete.append(T)
    continuous = [np.eye(4)]
    for sym in info.get("symmetries_continuous", []):
        axis = np.asarray(sym["axis"], dtype=np.float64)
        offset = np.asarray(sym.get("offset", [0.0, 0.0, 0.0]), dtype=np.float64) * scale
        for k in range(1, int(round(360.0 / step_deg))):
            R = axis_angle_to_matrix(axis / np.linalg.norm(axis), np.deg2rad(k * step_deg))
            continuous.append(make_pose(R, offset - R @ offset))
    out = [C @ D for D in discrete for C in continuous]  # identity @ identity comes first
    return np.stack(out)


def load_bop_models(
    models_dir: str | Path,
    units: str = "mm",
    ids: Iterable[int] | None = None,
    n_points: int = N_SURFACE_POINTS,
    symmetry: Mapping[int, str] | None = None,
    names: Mapping[int, str] | None = None,
) -> ObjectRegistry:
    """Load a BOP ``models/`` folder (``obj_000001.ply`` ... and ``models_info.json``).

    Args:
        models_dir: the folder.
        units: unit of the PLY coordinates and of the symmetry translations ("mm" for BOP).
        ids: object ids to load; None loads every id listed in models_info.json.
        n_points: surface samples per model.
        symmetry: id -> symmetry class; default the class stored by :func:`write_bop_models`, else "none".
            The transforms always come from models_info.json.
        names: id -> name; default "obj_000001" style.
    """
    models_dir = Path(models_dir)
    scale = _unit_scale(units, str(models_dir))
    info_path = models_dir / "models_info.json"
    if not info_path.is_file():
        raise ValueError(f"{models_dir}: no models_info.json")
    doc = read_json(info_path, max_bytes=MAX_MODELS_INFO_BYTES)
    try:
        infos = {int(k): v for k, v in doc.items()}
    except (ValueError, AttributeError) as err:
        raise ValueError(f"{info_path}: not a BOP models_info.json: {str(err)[:300]}") from err
    wanted = sorted(infos) if ids is None else [int(i) for i in ids]
    reg = ObjectRegistry()
    for obj_id in wanted:
        if obj_id not in infos:
            raise ValueError(f"{info_path}: object id {obj_id} is not listed (known: {sorted(infos)})")
        info = infos[obj_id]
        where = f"{info_path} object {obj_id}"
        mesh = _load_mesh(models_dir / f"obj_{obj_id:06d}.ply", scale, where)
        sym_class = (symmetry or {}).get(obj_id, info.get(SYMMETRY_CLASS_KEY, "none"))
        if not isinstance(sym_class, str) or sym_class not in SYMMETRY_CLASSES:
            raise ValueError(f"{where}: unknown symmetry class {short_repr(sym_class)}")
        name = (names or {}).get(obj_id, f"obj_{obj_id:06d}")
        reg.add(
            make_object_model(
                obj_id, name, mesh, sym_class, symmetries=bop_symmetry_transforms(info, scale), n_points=n_points
            )
        )
    return reg


def _bop_symmetry_entries(model: ObjectModel) -> dict[str, list]:
    """models_info.json symmetry keys (mm) for a model: continuous form for the classes that have one."""
    c_mm = (np.asarray(model.mesh.bounds).mean(axis=0) * 1e3).tolist()
    if (
        model.symmetry in ("cylinder", "rotational")
        and len(model.symmetries) == len(symmetry_transforms(model.symmetry, model.mesh))
        and np.allclose(model.symmetries, symmetry_transforms(model.symmetry, model.mesh))
    ):
        discrete = model.symmetries[len(model.symmetries) // 2 :][:1] if model.symmetry == "cylinder" else []
        entries: dict[str, list] = {"symmetries_continuous": [{"axis": [0.0, 0.0, 1.0], "offset": c_mm}]}
    else:
        discrete = model.symmetries[1:]
        entries = {}
    flat = []
    for T in discrete:
        T_mm = np.array(T, dtype=np.float64)
        T_mm[:3, 3] *= 1e3
        flat.append(T_mm.reshape(-1).tolist())
    if flat:
        entries["symmetries_discrete"] = flat
    return entries


def write_bop_models(registry: Mapping[int, ObjectModel], models_dir: str | Path) -> Path:
    """Write ``registry`` as a BOP models folder: ``obj_%06d.ply`` in mm and ``models_info.json``.

    Returns the folder. Symmetries are written in BOP form (mm); the class goes under
    :data:`SYMMETRY_CLASS_KEY` so that :func:`load_bop_models` restores it.
    """
    models_dir = Path(models_dir)
    models_dir.mkdir(parents=True, exist_ok=True)
    infos: dict[str, dict] = {}
    for obj_id in registry:
        model = registry[obj_id]
        mesh_mm = model.mesh.copy()
        mesh_mm.apply_scale(1e3)
        mesh_mm.export(models_dir / f"obj_{obj_id:06d}.ply", file_type="ply", encoding="binary")
        lo, hi = np.asarray(mesh_mm.bounds)
        infos[str(obj_id)] = {
            "diameter": model.diameter * 1e3,
            "min_x": lo[0],
            "min_y": lo[1],
            "min_z": lo[2],
            "size_x": hi[0] - lo[0],
            "size_y": hi[1] - lo[1],
            "size_z": hi[2] - lo[2],
            **_bop_symmetry_entries(model),
            SYMMETRY_CLASS_KEY: model.symmetry,
        }
    (models_dir / "models_info.json").write_text(json.dumps(infos, indent=1))
    return models_dir


# -------------------------------------------------------------------------------------------------- YCB-Video
#: meshes made from point samples by :func:`mesh_from_points`, (points' content key, Poisson depth) -> mesh
_POINT_MESHES: OrderedDict[tuple[str, int], trimesh.Trimesh] = OrderedDict()
#: most such meshes kept (YCB-Video has 21 objects; a mesh of a few thousand triangles is ~0.3 MB)
MAX_CACHED_POINT_MESHES = 64


def _points_key(points: np.ndarray) -> str:
    """Content key of an (N, 3) C-ordered float64 array: its shape and the SHA-256 of its bytes."""
    return f"{points.shape}:{hashlib.sha256(points.tobytes()).hexdigest()}"


def _poisson_mesh(points: np.ndarray, poisson_depth: int) -> trimesh.Trimesh:
    """Poisson surface of (N, 3) points (metres), reproducible bit for bit: see :func:`mesh_from_points`."""
    import open3d as o3d  # heavy: only needed for this path

    extent = float(np.max(points.max(0) - points.min(0)))
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    # each point's normal comes from its own neighbourhood alone: the same on any thread count
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.05 * extent, max_nn=30))
    normals = np.asarray(pcd.normals)
    if not np.all(np.isfinite(normals)) or len(normals) != len(points):
        raise ValueError("normal estimation failed (points too sparse or repeated)")
    flip = np.einsum("ij,ij->i", normals, points - points.mean(0)) < 0
    normals[flip] *= -1
    pcd.normals = o3d.utility.Vector3dVector(normals)
    # one thread: Open3D's multi-threaded Poisson gives a different surface (vertex order, even a triangle more
    # or less) from run to run; on one thread it is byte-identical, and no slower for a few thousand points
    mesh, _ = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pcd, depth=poisson_depth, n_threads=1)
    pad = 0.02 * extent
    box = o3d.geometry.AxisAlignedBoundingBox(points.min(0) - pad, points.max(0) + pad)
    mesh = mesh.crop(box)
    return trimesh.Trimesh(np.asarray(mesh.vertices), np.asarray(mesh.triangles), process=True)


def mesh_from_points(points: np.ndarray, poisson_depth: int = 7) -> trimesh.Trimesh:
    """Surface from an (N, 3) point sample of a closed object (metres): Poisson reconstruction.

    Normals are estimated from neighbourhoods (radius 5 % of the extent, at most 30 points) and turned to point
    away from the centroid, which is right for the convex-ish YCB objects; the result is cropped to the points'
    bounding box (padded by 2 %) so Poisson's far-away spurious surface is dropped.

    Deterministic: the same points give a byte-identical mesh (vertices, faces) in every process of one install,
    whatever its thread settings. Meshes are cached for the process by the points' content (at most
    :data:`MAX_CACHED_POINT_MESHES`): the same points again return the same mesh object, shared, not to be
    modified in place (copy it first).
    """
    points = np.array(points, dtype=np.float64, order="C")  # a copy: Open3D takes writable arrays only
    if points.ndim != 2 or points.shape[1] != 3 or not 20 <= len(points) <= MAX_MODEL_POINTS:
        raise ValueError(f"need (N, 3) points, 20 <= N <= {MAX_MODEL_POINTS}, got shape {points.shape}")
    check_model_points(points, "model points")
    key = (_points_key(points), int(poisson_depth))
    mesh = _POINT_MESHES.get(key)
    if mesh is None:
        mesh = _poisson_mesh(points, int(poisson_depth))
        if len(mesh.faces) == 0:
            raise ValueError("surface reconstruction produced no triangles")
        _POINT_MESHES[key] = mesh
        while len(_POINT_MESHES) > MAX_CACHED_POINT_MESHES:
            _POINT_MESHES.popitem(last=False)
    else:
        _POINT_MESHES.move_to_end(key)
    return mesh


def _mesh_of_points_file(path: Path, scale: float, where: str) -> trimesh.Trimesh:
    """The Poisson surface (:func:`mesh_from_points`) of a points.xyz (one point per line, x y z first), its size,
    point count and values checked before it is meshed."""
    size = path.stat().st_size
    if size > MAX_POINTS_FILE_BYTES:
        raise ValueError(f"{where}: {path} is {size} bytes, larger than the limit of {MAX_POINTS_FILE_BYTES} bytes")
    try:
        pts = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as err:
        raise ValueError(f"{where}: cannot read {path}: {str(err)[:300]}") from None
    if pts.shape[1] < 3 or not 20 <= len(pts) <= MAX_MODEL_POINTS:
        raise ValueError(f"{where}: {path} must hold 20 to {MAX_MODEL_POINTS} points of x y z, got shape {pts.shape}")
    pts = check_model_points(pts[:, :3] * scale, f"{where}: {path}")
    try:
        return mesh_from_points(pts)
    except ValueError as err:
        raise ValueError(f"{where}: {path}: {err}") from None


def load_ycbv_models(
    models_dir: str | Path,
    names: Mapping[int, str] | None = None,
    units: str = "m",
    n_points: int = N_SURFACE_POINTS,
) -> ObjectRegistry:
    """Load YCB-Video ``models/<name>/textured.obj`` (or ``points.xyz`` when that is all there is).

    Args:
        models_dir: folder holding one sub-folder per object name.
        names: id -> folder name to load; None loads every YCB-Video object whose folder exists.
        units: unit of the files ("m" for YCB-Video).
        n_points: surface samples per model.
    Symmetry classes come from :data:`spore_core.objects.symmetry.YCBV_SYMMETRY` ("none" for other ids).
    """
    from spore_core.objects.ycbv_models import (
        YCBV_NAMES,
    )  # local: the stand-in module is not needed to read real models

    models_dir = Path(models_dir)
    scale = _unit_scale(units, str(models_dir))
    if not models_dir.is_dir():
        raise ValueError(f"{models_dir} is not a folder")
    explicit = names is not None
    wanted = dict(names) if explicit else {i: n for i, n in YCBV_NAMES.items() if (models_dir / n).is_dir()}
    if not wanted:
        raise ValueError(f"{models_dir}: no YCB-Video object folders found (expected e.g. {YCBV_NAMES[1]}/)")
    reg = ObjectRegistry()
    for obj_id, name in sorted(wanted.items()):
        folder = models_dir / name
        where = f"{models_dir} object {obj_id} ({name})"
        if (folder / "textured.obj").is_file():
            mesh = _load_mesh(folder / "textured.obj", scale, where)
        elif (folder / "points.xyz").is_file():
            mesh = _mesh_of_points_file(folder / "points.xyz", scale, where)
        else:
            raise ValueError(f"{where}: neither textured.obj nor points.xyz in {folder}")
        reg.add(make_object_model(obj_id, name, mesh, YCBV_SYMMETRY.get(obj_id, "none"), n_points=n_points))
    return reg


# ------------------------------------------------------------------------------------------------------ YAML
def _load_yaml_registry(path: Path, n_points: int) -> ObjectRegistry:
    doc = read_yaml(path)
    if not isinstance(doc, dict) or not isinstance(doc.get("objects"), list) or not doc["objects"]:
        raise ValueError(f"{path}: expected a top-level 'objects:' list with at least one entry")
    reg = ObjectRegistry()
    for k, entry in enumerate(doc["objects"]):
        where = f"{path}: objects[{k}]"
        if not isinstance(entry, dict):
            raise ValueError(f"{where}: expected a mapping with id, name, mesh, units, got {short_repr(entry)}")
        missing = [key for key in ("id", "name", "mesh", "units") if key not in entry]
        if missing:
            raise ValueError(f"{where}: missing required key(s) {missing}")
        unknown = set(entry) - {"id", "name", "mesh", "units", "symmetry"}
        if unknown:
            raise ValueError(f"{where}: unknown key(s) {short_repr(sorted(map(str, unknown)))}")
        obj_id = entry["id"]
        if isinstance(obj_id, bool) or not isinstance(obj_id, int) or obj_id <= 0:
            raise ValueError(
                f"{where}: id must be a positive integer (0 is the background label), got {short_repr(obj_id)}"
            )
        where = f"{where} (id {obj_id})"
        if obj_id in reg.models:
            raise ValueError(f"{where}: duplicate id {obj_id}")
        sym = entry.get("symmetry", "none")
        if not isinstance(sym, str) or sym not in SYMMETRY_CLASSES:
            raise ValueError(f"{where}: unknown symmetry {short_repr(sym)}; expected one of {sorted(SYMMETRY_CLASSES)}")
        for key in ("name", "mesh"):
            if not isinstance(entry[key], (str, int)) or isinstance(entry[key], bool):
                raise ValueError(f"{where}: {key} must be a string, got {short_repr(entry[key])}")
        scale = _unit_scale(entry["units"], where)
        mesh = _load_mesh(path.parent / str(entry["mesh"]), scale, where)
        reg.add(make_object_model(obj_id, str(entry["name"]), mesh, sym, n_points=n_points))
    return reg


def load_registry(spec: str | Path, n_points: int = N_SURFACE_POINTS) -> ObjectRegistry:
    """Object registry from a spec string.

    - ``"ycbv"``: the built-in YCB-Video stand-ins (:func:`spore_core.objects.ycbv_models.ycbv_registry`).
    - a ``.yaml``/``.yml`` file: ``objects: [{id, name, mesh, units: m|mm, symmetry}]``, mesh paths relative
      to the file, ids unique, symmetry optional (default "none").
    - a folder with ``models_info.json``: BOP models (mm); any other folder: YCB-Video models (m).
    """
    if str(spec) == "ycbv":
        from spore_core.objects.ycbv_models import ycbv_registry

        return ycbv_registry(n_points)
    path = Path(spec)
    if path.is_dir():
        if (path / "models_info.json").is_file():
            return load_bop_models(path, units="mm", n_points=n_points)
        return load_ycbv_models(path, n_points=n_points)
    if path.suffix.lower() in (".yaml", ".yml"):
        if not path.is_file():
            raise ValueError(f"object registry file {path} does not exist")
        return _load_yaml_registry(path, n_points)
    raise ValueError(f"object registry spec {str(spec)!r}: expected 'ycbv', a .yaml file or a models folder")
