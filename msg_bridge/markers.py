"""``visualization_msgs/MarkerArray`` of the refined objects, coloured by plausibility, and a plane marker.

Each object is a TRIANGLE_LIST of its mesh (object frame, decimated to at most ``max_triangles`` so that a
frame's markers stay a few hundred kB) or a POINTS marker of its surface samples, posed by the refined pose.
The array starts with a DELETEALL marker so that objects that left the scene disappear in RViz / Foxglove.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from msg_bridge.poses import matrix_to_pose, vector3
from msg_bridge.types import MsgTypes
from spore_core.geometry import axis_angle_to_matrix, make_pose

#: plausibility status -> RGBA in [0, 1]
PLAUSIBILITY_COLORS: dict[str, tuple[float, float, float, float]] = {
    "plausible": (0.1, 0.8, 0.1, 0.9),
    "unstable": (0.95, 0.85, 0.1, 0.9),
    "floating": (1.0, 0.5, 0.0, 0.9),
    "intersecting": (0.9, 0.1, 0.1, 0.9),
    "unknown": (0.6, 0.6, 0.6, 0.9),
}
MAX_TRIANGLES = 2000
OBJECTS_NS = "spore/objects"
PLANE_NS = "spore/plane"
MARKER_ADD, MARKER_DELETEALL = 0, 3
MARKER_CUBE, MARKER_POINTS, MARKER_TRIANGLE_LIST = 1, 8, 11


class MarkerError(ValueError):
    """Inputs that cannot become markers."""


def color_of(status: str) -> tuple[float, float, float, float]:
    """RGBA of a plausibility status; unknown statuses are grey."""
    return PLAUSIBILITY_COLORS.get(status, PLAUSIBILITY_COLORS["unknown"])


def decimate_mesh(vertices: np.ndarray, faces: np.ndarray, max_triangles: int = MAX_TRIANGLES) -> np.ndarray:
    """(V, 3) vertices and (F, 3) faces -> (T, 3, 3) triangle corners with T <= ``max_triangles``.

    Vertex clustering on a grid whose cell grows until few enough non-degenerate triangles remain: crude but
    deterministic, dependency-free and good enough for a display marker. Face orientation is kept.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
        raise MarkerError(f"need (V, 3) vertices and non-empty (F, 3) faces, got {vertices.shape} and {faces.shape}")
    if max_triangles < 1:
        raise MarkerError(f"max_triangles must be >= 1, got {max_triangles}")
    if len(faces) <= max_triangles:
        return vertices[faces]
    extent = float(np.max(np.ptp(vertices, axis=0))) or 1.0
    cell = extent / 200.0
    for _ in range(60):
        cells = np.floor((vertices - vertices.min(axis=0)) / cell).astype(np.int64)
        _, cluster = np.unique(cells, axis=0, return_inverse=True)
        cluster = cluster.ravel()
        centres = np.zeros((cluster.max() + 1, 3))
        np.add.at(centres, cluster, vertices)
        centres /= np.bincount(cluster)[:, None]
        f = cluster[faces]
        f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
        _, first = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
        f = f[np.sort(first)]
        if 0 < len(f) <= max_triangles:
            return centres[f]
        cell *= 1.3
    # a mesh that clustering cannot reduce (should not happen): keep an evenly spaced subset of faces
    keep = np.linspace(0, len(faces) - 1, max_triangles).astype(np.int64)
    return vertices[faces[keep]]


@dataclass(frozen=True)
class ObjectMarker:
    """One object to draw.

    Attributes:
        obj_id: marker id (the object id).
        T_cam_obj: (4, 4) pose, metres.
        status: plausibility status (colour).
        triangles: (T, 3, 3) mesh triangles in the object frame (TRIANGLE_LIST), or None.
        points: (N, 3) surface points in the object frame (POINTS marker), used when ``triangles`` is None.
    """

    obj_id: int
    T_cam_obj: np.ndarray
    status: str
    triangles: np.ndarray | None = None
    points: np.ndarray | None = None


def _points(types: MsgTypes, xyz: np.ndarray) -> list[Any]:
    P = "geometry_msgs/msg/Point"
    return [types.new(P, x=float(x), y=float(y), z=float(z)) for x, y, z in np.asarray(xyz, dtype=np.float64)]


def _color(types: MsgTypes, rgba: tuple[float, float, float, float]) -> Any:
    r, g, b, a = rgba
    return types.new("std_msgs/msg/ColorRGBA", r=float(r), g=float(g), b=float(b), a=float(a))


def object_marker(types: MsgTypes, header: Any, obj: ObjectMarker, point_size_m: float = 0.004) -> Any:
    """One Marker: TRIANGLE_LIST when ``obj.triangles`` is given, else POINTS."""
    if obj.triangles is not None:
        kind, xyz, scale = MARKER_TRIANGLE_LIST, np.asarray(obj.triangles).reshape(-1, 3), (1.0, 1.0, 1.0)
    elif obj.points is not None:
        kind, xyz, scale = MARKER_POINTS, np.asarray(obj.points).reshape(-1, 3), (point_size_m, point_size_m, 0.0)
    else:
        raise MarkerError(f"object {obj.obj_id}: give triangles or points")
    return types.new(
        "visualization_msgs/msg/Marker",
        header=header,
        ns=OBJECTS_NS,
        id=int(obj.obj_id),
        type=kind,
        action=MARKER_ADD,
        pose=matrix_to_pose(types, obj.T_cam_obj),
        scale=vector3(types, scale),
        color=_color(types, color_of(obj.status)),
        points=_points(types, xyz),
    )


def build_markers(types: MsgTypes, header: Any, objects: list[ObjectMarker]) -> Any:
    """MarkerArray: DELETEALL, then one marker per object in the given order."""
    delete_all = types.new("visualization_msgs/msg/Marker", header=header, ns=OBJECTS_NS, action=MARKER_DELETEALL)
    return types.new(
        "visualization_msgs/msg/MarkerArray", markers=[delete_all] + [object_marker(types, header, o) for o in objects]
    )


def plane_marker(
    types: MsgTypes, header: Any, plane: np.ndarray, anchor: np.ndarray, size_m: float = 0.6, thickness_m: float = 0.002
) -> Any:
    """A thin translucent CUBE on ``plane`` (4,) ``[n, d]`` (``n . x + d = 0``), centred at ``anchor``'s projection."""
    plane = np.asarray(plane, dtype=np.float64)
    if plane.shape != (4,) or not np.all(np.isfinite(plane)) or np.linalg.norm(plane[:3]) < 1e-9:
        raise MarkerError(f"plane must be a finite (4,) [n, d] with non-zero n, got {plane.tolist()}")
    n = plane[:3] / np.linalg.norm(plane[:3])
    d = plane[3] / np.linalg.norm(plane[:3])
    anchor = np.asarray(anchor, dtype=np.float64)
    centre = anchor - (anchor @ n + d) * n
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(z, n)
    angle = float(np.arctan2(np.linalg.norm(axis), z @ n))
    R = axis_angle_to_matrix(axis if np.linalg.norm(axis) > 1e-12 else np.array([1.0, 0.0, 0.0]), angle)
    return types.new(
        "visualization_msgs/msg/Marker",
        header=header,
        ns=PLANE_NS,
        id=0,
        type=MARKER_CUBE,
        action=MARKER_ADD,
        pose=matrix_to_pose(types, make_pose(R, centre)),
        scale=vector3(types, (size_m, size_m, thickness_m)),
        color=_color(types, (0.3, 0.4, 0.9, 0.35)),
    )
