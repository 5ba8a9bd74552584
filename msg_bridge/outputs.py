"""Step 3 of a frame's path: a :class:`spore_core.refine.frame_refine.FrameResult` (or a rejection) -> the
output messages of the contract (:mod:`msg_bridge.contract`), for rclpy or ``rosbags`` alike (:class:`MsgTypes`).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from msg_bridge.contract import (
    OPTIONAL_OUTPUTS,
    TOPIC_DETECTIONS,
    TOPIC_DIAGNOSTICS,
    TOPIC_MARKERS,
    TOPIC_PLANE,
    TOPIC_REFINED_POSES,
    TOPIC_TF,
)
from msg_bridge.detections import available, detections_message
from msg_bridge.diagnostics import ERROR, OK, WARN, ObjectDiagnostic, build_diagnostics
from msg_bridge.headers import copy_header, make_header
from msg_bridge.markers import MAX_TRIANGLES, ObjectMarker, build_markers, decimate_mesh, plane_marker
from msg_bridge.poses import matrices_to_pose_array, object_frame, transforms_message
from msg_bridge.types import MsgTypes
from spore_core.geometry import pose_change as geometry_pose_change
from spore_core.objects.registry import ObjectRegistry
from spore_core.refine.frame_refine import FrameResult

MARKER_MODES = ("mesh", "points", "none")
#: which objects get a transform on /tf (:meth:`OutputBuilder.transforms`)
TF_MODES = ("refined", "plausible", "none")
PLAUSIBLE = "plausible"
#: default share of a model that must project into its own mask under the initial pose (below: a warning). A
#: correct pose of an object occluded by 80 % still puts about 0.2 there; a pose given to the wrong object ~0.
MIN_INIT_IN_MASK = 0.1
INIT_OUTSIDE_MASK = "init_outside_mask"


def pose_change(T_cam_init: np.ndarray, T_cam_new: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(M, 4, 4) camera-from-object poses before and after -> translation change (M,) millimetres and rotation
    change (M,) degrees (:func:`spore_core.geometry.pose_change` in mm)."""
    dt_m, dr_deg = geometry_pose_change(T_cam_init, T_cam_new)
    return dt_m * 1000.0, dr_deg


def output_header_copy(types: MsgTypes, header: Any) -> Any:
    """A copy of the input ``header`` for the outputs; a header whose stamp cannot be copied (a ``bad_stamp``
    rejection still has to be reported) becomes stamp 0 with the same frame id."""
    try:
        return copy_header(types, header)
    except (ValueError, TypeError, AttributeError):
        return make_header(types, 0, str(getattr(header, "frame_id", "")))


class OutputBuilder:
    """Builds the output messages; caches each object's marker geometry.

    Args:
        registry: id -> object model (names, meshes).
        node_name: name of the node's own diagnostic status.
        marker_mode: "mesh" (TRIANGLE_LIST), "points" (POINTS of the surface samples) or "none".
        max_marker_triangles: mesh markers are decimated to at most this many triangles per object.
        marker_points: surface points per object in "points" mode.
        publish_plane: build the supporting-plane marker when a plausible plane is known.
        min_init_in_mask: an object whose initial pose puts less of its model inside its mask than this share
            is reported with the warning ``init_outside_mask`` (poses sent in the wrong order, or far off).
        tf_mode: which objects get a transform on /tf: "refined", "plausible" (refined and judged plausible) or
            "none".
    """

    def __init__(
        self,
        registry: ObjectRegistry,
        *,
        node_name: str,
        marker_mode: str = "mesh",
        max_marker_triangles: int = MAX_TRIANGLES,
        marker_points: int = 512,
        publish_plane: bool = True,
        min_init_in_mask: float = MIN_INIT_IN_MASK,
        tf_mode: str = "refined",
    ) -> None:
        if marker_mode not in MARKER_MODES:
            raise ValueError(f"marker_mode must be one of {MARKER_MODES}, got {marker_mode!r}")
        if tf_mode not in TF_MODES:
            raise ValueError(f"tf_mode must be one of {TF_MODES}, got {tf_mode!r}")
        self.tf_mode = tf_mode
        self.registry = registry
        self.node_name = node_name
        self.marker_mode = marker_mode
        self.max_marker_triangles = int(max_marker_triangles)
        self.marker_points = int(marker_points)
        self.publish_plane = bool(publish_plane)
        self.min_init_in_mask = float(min_init_in_mask)
        self._geometry: dict[int, tuple[np.ndarray | None, np.ndarray | None]] = {}
        self._boxes: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._can_build: dict[tuple[int, str], tuple[MsgTypes, bool]] = {}

    def _marker_geometry(self, obj_id: int) -> tuple[np.ndarray | None, np.ndarray | None]:
        """(triangles or None, points or None) of the object's marker, object frame, metres."""
        if obj_id not in self._geometry:
            model = self.registry[obj_id]
            if self.marker_mode == "mesh":
                tri = decimate_mesh(model.mesh.vertices, model.mesh.faces, self.max_marker_triangles)
                self._geometry[obj_id] = (tri, None)
            else:
                step = max(1, len(model.points) // self.marker_points)
                self._geometry[obj_id] = (None, model.points[::step][: self.marker_points])
        return self._geometry[obj_id]

    def _box(self, obj_id: int) -> tuple[np.ndarray, np.ndarray]:
        """(centre (3,), extents (3,)) of the object's mesh axis-aligned bounding box, object frame, metres;
        zeros (a box of no size at the pose) for an id the registry does not know."""
        if obj_id not in self._boxes:
            model = self.registry.get(obj_id)
            if model is None:
                self._boxes[obj_id] = (np.zeros(3), np.zeros(3))
            else:
                v = np.asarray(model.mesh.vertices, dtype=np.float64)
                lo, hi = v.min(axis=0), v.max(axis=0)
                self._boxes[obj_id] = ((lo + hi) / 2.0, hi - lo)
        return self._boxes[obj_id]

    def can_build(self, types: MsgTypes, topic: str) -> bool:
        """Whether ``types`` can build the optional output ``topic`` (:data:`msg_bridge.contract.OPTIONAL_OUTPUTS`:
        always for rosbags stores from :func:`msg_bridge.types.rosbags_types`; for rclpy only when its message
        package imports), asked once per types."""
        known = self._can_build.get((id(types), topic))
        if known is None or known[0] is not types:
            known = (types, available(types, OPTIONAL_OUTPUTS[topic]))
            self._can_build[(id(types), topic)] = known
        return known[1]

    def transforms(self, types: MsgTypes, header: Any, fr: FrameResult, objs: list[ObjectDiagnostic]) -> Any:
        """/tf of a refined frame: camera frame -> :func:`msg_bridge.poses.object_frame` of each refined object
        (``tf_mode`` "plausible": refined and plausible), stamped with ``header``; None when there is none."""
        pick = [
            i for i, o in enumerate(objs) if o.refined and (self.tf_mode == "refined" or o.plausibility == PLAUSIBLE)
        ]
        if not pick:
            return None
        children = [object_frame(self.class_name(fr, i), objs[i].obj_id) for i in pick]
        return transforms_message(types, header, children, fr.result.poses[pick])

    def detections(self, types: MsgTypes, header: Any, fr: FrameResult) -> Any:
        """``refined_detections`` (vision_msgs/Detection3DArray) of a refined frame: id the object's id (the
        instance id of a detections input), class_id as the detections input named it, else the registry name
        (``str(id)`` when unknown), score the rendering score (0.0 when not scored: passed through; with tracking
        on every object is scored and 0.0 marks a lost object), the refined pose, the mesh bounding box."""
        ids = [int(i) for i in fr.frame.object_ids]
        names = [self.class_name(fr, i) for i in range(len(ids))]
        boxes = [self._box(int(c)) for c in fr.frame.model_ids]
        return detections_message(
            types,
            header,
            ids,
            names,
            fr.result.poses,
            fr.result.scores,
            np.array([b[0] for b in boxes]).reshape(-1, 3),
            np.array([b[1] for b in boxes]).reshape(-1, 3),
        )

    def class_name(self, fr: FrameResult, i: int) -> str:
        """The class of object ``i`` of ``fr``: as a detections input named it, else the registry name of its
        class, else its class id as a number."""
        sent = fr.frame.meta.get("class_names", {}).get(int(fr.frame.object_ids[i]))
        if sent is not None:
            return str(sent)
        model = self.registry.get(int(fr.frame.model_ids[i]))
        return model.name if model is not None else str(int(fr.frame.model_ids[i]))

    def object_diagnostics(self, fr: FrameResult, track_states: list[str] | None = None) -> list[ObjectDiagnostic]:
        """Per-object diagnostics, in ``fr.frame.object_ids`` order (``track_states``: (M,) with tracking on)."""
        r = fr.result
        dt, dr = pose_change(fr.frame.init_poses, r.poses)
        in_mask = fr.init_in_mask if fr.init_in_mask is not None else np.full(len(fr.frame.object_ids), np.nan)
        out = []
        for i, obj_id in enumerate(fr.frame.object_ids):
            status = r.plausibility[i].status if r.plausibility is not None else "unknown"
            score = None if r.scores is None or np.isnan(r.scores[i]) else float(r.scores[i])
            frac = None if np.isnan(in_mask[i]) else float(in_mask[i])
            model = self.registry.get(int(fr.frame.model_ids[i]))
            out.append(
                ObjectDiagnostic(
                    obj_id=int(obj_id),
                    name=model.name if model is not None else "",
                    plausibility=str(status),
                    score=score,
                    chosen_iteration=int(r.chosen_iteration[i]),
                    translation_change_mm=float(dt[i]),
                    rotation_change_deg=float(dr[i]),
                    refined=fr.flags[i] == "",
                    note=r.notes[i] if i < len(r.notes) else "",
                    init_in_mask=frac,
                    warnings=(INIT_OUTSIDE_MASK,) if frac is not None and frac < self.min_init_in_mask else (),
                    track_state=track_states[i] if track_states is not None else "",
                )
            )
        return out

    def rejection(
        self, types: MsgTypes, header: Any, reason: str, detail: str, node_values: Mapping[str, Any]
    ) -> dict[str, Any]:
        """A rejected frame's outputs: /diagnostics with an ERROR node status naming the reason."""
        values = {**node_values, "reason": reason}
        diag = build_diagnostics(
            types, output_header_copy(types, header), [], self.node_name, ERROR, f"{reason}: {detail}", values
        )
        return {TOPIC_DIAGNOSTICS: diag}

    def refined(
        self,
        types: MsgTypes,
        header: Any,
        fr: FrameResult,
        node_values: Mapping[str, Any],
        track_states: list[str] | None = None,
    ) -> dict[str, Any]:
        """A refined frame's outputs: refined_poses (the input header and order), /diagnostics, refined_markers
        (unless marker_mode is "none"), plane (when known and enabled), refined_detections and /tf (when ``types``
        can build them: :meth:`can_build`; /tf as ``tf_mode`` says, left out with no object to give a frame);
        ``track_states`` (tracking on) go to the per-object diagnostics."""
        header = output_header_copy(types, header)
        objs = self.object_diagnostics(fr, track_states)
        passed = sum(not o.refined for o in objs)
        message = f"{len(objs)} objects refined by {fr.backend}" + (f", {passed} passed through" if passed else "")
        values = {**node_values, "objects": len(objs)}
        poses = fr.result.poses
        out = {
            TOPIC_REFINED_POSES: matrices_to_pose_array(types, poses, header),
            TOPIC_DIAGNOSTICS: build_diagnostics(
                types, header, objs, self.node_name, WARN if passed else OK, message, values
            ),
        }
        if self.marker_mode != "none":
            markers = []
            for o, T, cls in zip(objs, poses, fr.frame.model_ids):
                if int(cls) not in self.registry:  # an unknown class has no model to draw
                    continue
                tri, pts = self._marker_geometry(int(cls))
                markers.append(ObjectMarker(o.obj_id, T, o.plausibility, triangles=tri, points=pts))
            out[TOPIC_MARKERS] = build_markers(types, header, markers)
        if self.publish_plane and fr.result.plane is not None:
            out[TOPIC_PLANE] = plane_marker(types, header, fr.result.plane, poses[:, :3, 3].mean(axis=0))
        if self.can_build(types, TOPIC_DETECTIONS):
            out[TOPIC_DETECTIONS] = self.detections(types, header, fr)
        if self.tf_mode != "none" and self.can_build(types, TOPIC_TF):
            tf = self.transforms(types, header, fr, objs)
            if tf is not None:
                out[TOPIC_TF] = tf
        return out
