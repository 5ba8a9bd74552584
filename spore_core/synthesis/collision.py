"""Collision shapes of the objects for the physics of :mod:`spore_core.synthesis.scene_gen`.

The convex hull for (nearly) convex meshes (volume / hull volume >= 0.9; exact where it touches a plane, since the
hull's extreme points are mesh vertices); for concave meshes (bowl, mug, clamps...) a compound of convex hulls of
dense surface samples binned into slightly overlapping cells of about 2.5 cm, a fast deterministic stand-in for
V-HACD (which takes seconds per model and prints to stdout). The hulls are shrunk by Bullet's contact margin so
that the collision surface stays on the mesh.
"""

from __future__ import annotations

import os
import tempfile
import weakref

import numpy as np
import trimesh
from scipy.spatial import ConvexHull, HalfspaceIntersection, QhullError

from spore_core.objects.registry import ObjectModel

CONVEX_RATIO = 0.9  #: volume / hull volume above which the convex hull is the collision shape
CELL_M = 0.02  #: smallest cell size of the concave compound decomposition
MAX_PARTS = 100  #: target number of cells over the bounding box of a concave object
#: Bullet's contact margin around convex shapes (smaller ones make resting contacts jitter); the hulls are shrunk
#: by it so that the collision surface stays on the mesh
COLLISION_MARGIN_M = 0.001


_PARTS: weakref.WeakKeyDictionary[ObjectModel, list[np.ndarray]] = weakref.WeakKeyDictionary()


def collision_parts(model: ObjectModel) -> list[np.ndarray]:
    """Convex pieces of the model's collision shape, each (V, 3) hull vertices in the object frame (metres).

    Cached per model object.
    """
    parts = _PARTS.get(model)
    if parts is not None:
        return parts
    mesh = model.mesh
    hull = mesh.convex_hull
    if mesh.is_volume and mesh.volume >= CONVEX_RATIO * hull.volume:
        parts = [np.asarray(hull.vertices, dtype=np.float64)]
    else:
        parts = _cell_hulls(mesh)
    parts = [shrink_hull(p, COLLISION_MARGIN_M) for p in parts]
    _PARTS[model] = parts
    return parts


def shrink_hull(verts: np.ndarray, offset: float) -> np.ndarray:
    """Vertices (V', 3) of the convex hull of ``verts`` (V, 3) with every face moved inwards by ``offset``.

    Pieces thinner than about twice the offset are returned unchanged (their hull vertices).
    """
    hull = ConvexHull(verts)
    eq = hull.equations.copy()  # rows (n, c) with n . x + c <= 0 inside, |n| = 1
    eq[:, 3] += offset
    inner = verts[hull.vertices].mean(axis=0)
    if np.max(eq[:, :3] @ inner + eq[:, 3]) >= -1e-6:
        return verts[hull.vertices]
    try:
        pts = HalfspaceIntersection(eq, inner).intersections
        if len(pts) < 4 or ConvexHull(pts).volume < 1e-12:
            return verts[hull.vertices]
        return np.asarray(ConvexHull(pts).points[ConvexHull(pts).vertices])
    except QhullError:
        return verts[hull.vertices]


def _cell_hulls(mesh: trimesh.Trimesh) -> list[np.ndarray]:
    """Convex pieces (V, 3) of a concave mesh: hulls of its dense surface samples binned into overlapping cells."""
    pts, _ = trimesh.sample.sample_surface(mesh, 20000, seed=0)
    pts = np.concatenate([pts, mesh.vertices])
    lo, hi = mesh.bounds
    # Large objects get coarser cells so that the compound stays at about MAX_PARTS pieces (simulation cost).
    cell = max(CELL_M, float(np.prod(hi - lo) / MAX_PARTS) ** (1 / 3))
    n = np.maximum(np.ceil((hi - lo) / cell).astype(int), 1)
    size = (hi - lo) / n
    overlap = 0.003  # cells overlap so no crack opens between neighbouring pieces
    parts = []
    for idx in np.ndindex(*n):
        a = lo + np.asarray(idx) * size - overlap
        b = a + size + 2 * overlap
        sel = pts[np.all((pts >= a) & (pts <= b), axis=1)]
        if len(sel) < 4:
            continue
        try:
            h = ConvexHull(sel)
        except QhullError:
            continue
        if h.volume < 1e-9:
            continue
        parts.append(sel[h.vertices])
    return parts


_OBJ_FILES: weakref.WeakKeyDictionary[ObjectModel, str] = weakref.WeakKeyDictionary()
_TMP: tempfile.TemporaryDirectory | None = None


def compound_obj_file(model: ObjectModel, parts: list[np.ndarray]) -> str:
    """Path of a (cached, process-lifetime temporary) OBJ file with one object per convex part."""
    global _TMP
    path = _OBJ_FILES.get(model)
    if path is not None:
        return path
    if _TMP is None:
        _TMP = tempfile.TemporaryDirectory(prefix="spore_collision_")
    lines, base = [], 1
    for k, verts in enumerate(parts):
        hull = ConvexHull(verts)
        lines.append(f"o part_{k}")
        lines.extend(f"v {x:.7f} {y:.7f} {z:.7f}" for x, y, z in verts)
        lines.extend(f"f {a + base} {b + base} {c + base}" for a, b, c in hull.simplices)
        base += len(verts)
    path = os.path.join(_TMP.name, f"obj_{model.id}_{id(model)}.obj")
    with open(path, "w") as fh:
        fh.write("\n".join(lines) + "\n")
    _OBJ_FILES[model] = path
    return path
