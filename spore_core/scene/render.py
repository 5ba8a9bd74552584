"""Headless CPU depth / normal / label rendering by ray casting (Open3D tensor ``RaycastingScene``).

Each object mesh is put into its own ``RaycastingScene`` once, in its canonical object frame. Rendering a pose
then only transforms the camera rays into the object frame, so many candidate poses of the same object can be
rendered in one call without rebuilding any acceleration structure (what pose scoring needs).

Pixel convention (the same as :func:`spore_core.frame.backproject`): pixel (v, u) looks along the ray
``((u - cx) / fx, (v - cy) / fy, 1)`` in the camera frame (x right, y down, z forward), and depth is the z
coordinate of the hit in the camera frame (not the ray length). 0 depth means no hit.
"""

from __future__ import annotations

import threading
import weakref
from collections import OrderedDict
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import open3d as o3d

from spore_core.frame import backproject_pixels
from spore_core.objects.registry import ObjectModel

#: Open3D ray-casting threads of new ray casters (0 = all cores); benchmarks set it to pin the core count
DEFAULT_NTHREADS = 0

Window = tuple[int, int, int, int]  # (v0, v1, u0, u1), half-open rows v0..v1-1 and columns u0..u1-1

#: depth casts each ray caster keeps (:meth:`ObjectRaycaster.cast_depth`): a tracked frame's rendered masks and the
#: ICP polish's visible sources cast the same object at the same start pose, and the second cast is then free
RECENT_CASTS = 2


def _check_K(K: np.ndarray) -> np.ndarray:
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must be (3, 3), got {K.shape}")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"K must have positive focal lengths, got fx={K[0, 0]}, fy={K[1, 1]}")
    return K


def _check_size(size: tuple[int, int]) -> tuple[int, int]:
    if len(size) != 2 or int(size[0]) <= 0 or int(size[1]) <= 0:
        raise ValueError(f"size must be (H, W) with positive entries, got {size}")
    return int(size[0]), int(size[1])


def _check_window(window: Window | None, size: tuple[int, int]) -> Window:
    H, W = size
    if window is None:
        return 0, H, 0, W
    if len(window) != 4:
        raise ValueError(f"window must be (v0, v1, u0, u1), got {window}")
    v0, v1, u0, u1 = (int(x) for x in window)
    if not (0 <= v0 <= v1 <= H and 0 <= u0 <= u1 <= W):
        raise ValueError(f"window {window} is not inside the image of size (H, W)={size}")
    return v0, v1, u0, u1


def camera_rays(K: np.ndarray, window: Window, stride: int = 1) -> np.ndarray:
    """Camera-frame ray directions with z = 1 for the pixels of ``window`` -> (h, w, 3) float64 (every
    ``stride``-th row and column from (v0, u0) with ``stride`` > 1: (ceil(h / stride), ceil(w / stride), 3))."""
    v0, v1, u0, u1 = window
    u = np.arange(u0, u1, stride, dtype=np.float64)
    v = np.arange(v0, v1, stride, dtype=np.float64)
    # backproject_pixels of the (v, u) grid at depth 1 m, bit for bit (x * 1.0 is exact), built by broadcasting a
    # row and a column instead of back-projecting a meshgrid (10x faster for a full image)
    x = backproject_pixels(u, np.zeros_like(u), np.ones_like(u), K)[:, 0]
    y = backproject_pixels(np.zeros_like(v), v, np.ones_like(v), K)[:, 1]
    rays = np.empty((len(v), len(u), 3))
    rays[..., 0], rays[..., 1], rays[..., 2] = x, y[:, None], 1.0
    return rays


class ObjectRaycaster:
    """Ray caster for one object mesh, kept in the object frame.

    Args:
        model: the object; its mesh (metres, object frame) is loaded once.
        nthreads: Open3D ray-casting threads (0 = all cores), default :data:`DEFAULT_NTHREADS`.
    """

    def __init__(self, model: ObjectModel, nthreads: int | None = None) -> None:
        mesh = model.mesh
        if len(mesh.faces) == 0:
            raise ValueError(f"object {model.id}: mesh has no faces")
        self.obj_id = int(model.id)
        self.nthreads = int(DEFAULT_NTHREADS if nthreads is None else nthreads)
        self._recent: OrderedDict[tuple, np.ndarray] = OrderedDict()  # the last RECENT_CASTS depth casts
        self._lock = threading.Lock()
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(
            o3d.core.Tensor(np.ascontiguousarray(mesh.vertices, dtype=np.float32)),
            o3d.core.Tensor(np.ascontiguousarray(mesh.faces, dtype=np.uint32)),
        )

    def cast(
        self,
        T_cam_obj: np.ndarray,
        K: np.ndarray,
        window: Window | None,
        size: tuple[int, int],
    ) -> tuple[np.ndarray, np.ndarray]:
        """Render depth and normals of the object under P poses inside one image window.

        Args:
            T_cam_obj: (P, 4, 4) (or (4, 4), treated as P = 1) camera-from-object poses, metres.
            K: (3, 3) intrinsics.
            window: (v0, v1, u0, u1) crop of the (H, W) image to render, or None for the full image.
            size: (H, W) of the full image (only used to check / default the window).

        Returns:
            depth: (P, h, w) float32 camera-frame z of the first hit in metres, 0 where the ray misses.
            normals: (P, h, w, 3) float32 unit surface normals in the camera frame, oriented towards the camera
                (dot with the viewing ray <= 0); 0 where the ray misses.
        """
        T = np.asarray(T_cam_obj, dtype=np.float64)
        if T.shape == (4, 4):
            T = T[None]
        if T.ndim != 3 or T.shape[1:] != (4, 4):
            raise ValueError(f"T_cam_obj must be (P, 4, 4) or (4, 4), got {np.shape(T_cam_obj)}")
        K = _check_K(K)
        size = _check_size(size)
        v0, v1, u0, u1 = _check_window(window, size)
        h, w = v1 - v0, u1 - u0
        P = T.shape[0]
        if h == 0 or w == 0 or P == 0:
            return np.zeros((P, h, w), np.float32), np.zeros((P, h, w, 3), np.float32)
        d_cam = camera_rays(K, (v0, v1, u0, u1)).reshape(-1, 3)  # (n, 3), z = 1
        R = T[:, :3, :3]
        t = T[:, :3, 3]
        # Ray o + s d in camera -> R^T (o - t) + s R^T d in the object frame; s is unchanged, and since d has
        # z = 1 in the camera frame, s at the hit is the camera-frame depth.
        origin_obj = -np.einsum("pji,pj->pi", R, t)  # (P, 3)
        rays = np.empty((P, d_cam.shape[0], 6), dtype=np.float32)
        rays[..., :3] = origin_obj[:, None, :]
        rays[..., 3:] = d_cam @ R  # (P, n, 3) = R^T d per pose; matmul is several times faster than einsum here
        out = self._scene.cast_rays(o3d.core.Tensor(rays), nthreads=self.nthreads)
        s = out["t_hit"].numpy()  # (P, n), inf on a miss
        hit = np.isfinite(s)
        depth = np.where(hit, s, 0.0).astype(np.float32)
        n_obj = out["primitive_normals"].numpy().astype(np.float64)  # (P, n, 3)
        n_cam = n_obj @ R.transpose(0, 2, 1)  # (P, n, 3) = R n per pose
        # Face the camera: open meshes and inconsistent winding would otherwise give back-facing normals.
        flip = np.einsum("pni,ni->pn", n_cam, d_cam) > 0
        sign = np.where(flip, np.float32(-1.0), np.float32(1.0)) * hit  # 0 on a miss
        n_cam32 = n_cam.astype(np.float32)
        n_cam32 *= sign[..., None]
        return depth.reshape(P, h, w), n_cam32.reshape(P, h, w, 3)

    def cast_depth(
        self, T_cam_obj: np.ndarray, K: np.ndarray, window: Window | None, size: tuple[int, int], stride: int = 1
    ) -> np.ndarray:
        """Depth only of ONE pose (4, 4) in ``window``, every ``stride``-th row and column from its corner ->
        (ceil(h / stride), ceil(w / stride)) float32, 0 on a miss; with ``stride`` 1 exactly :meth:`cast`'s depth
        (the same rays), without its normals (what the ICP's visible source needs).

        The result is read-only: the last :data:`RECENT_CASTS` casts are kept and a repeated call (the same pose,
        K, window and stride, bit for bit) returns the kept array without casting again."""
        return self.cast_depth_normals(T_cam_obj, K, window, size, stride)[0]

    def cast_depth_normals(
        self, T_cam_obj: np.ndarray, K: np.ndarray, window: Window | None, size: tuple[int, int], stride: int = 1
    ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`cast_depth` and the (h', w', 3) float32 OBJECT-frame unit normals of the hit triangles (0 on a
        miss; the winding's sign), from the same rays and the same kept casts."""
        T = np.asarray(T_cam_obj, dtype=np.float64)
        if T.shape != (4, 4):
            raise ValueError(f"T_cam_obj must be (4, 4), got {T.shape}")
        if int(stride) < 1:
            raise ValueError(f"stride must be >= 1, got {stride}")
        K = _check_K(K)
        v0, v1, u0, u1 = _check_window(window, _check_size(size))
        key = (T.tobytes(), K.tobytes(), (v0, v1, u0, u1), int(stride))
        with self._lock:
            if key in self._recent:
                self._recent.move_to_end(key)
                return self._recent[key]
        rays_cam = camera_rays(K, (v0, v1, u0, u1), int(stride))
        shape = rays_cam.shape[:2]
        if rays_cam.size == 0:
            depth, normals = np.zeros(shape, np.float32), np.zeros(shape + (3,), np.float32)
        else:
            R, t = T[None, :3, :3], T[None, :3, 3]  # the same operations as cast (bit-identical rays)
            rays = np.empty((1, shape[0] * shape[1], 6), dtype=np.float32)
            rays[..., :3] = -np.einsum("pji,pj->pi", R, t)[:, None, :]  # the camera centre in the object frame
            rays[..., 3:] = rays_cam.reshape(-1, 3) @ R
            out = self._scene.cast_rays(o3d.core.Tensor(rays), nthreads=self.nthreads)
            s = out["t_hit"].numpy()[0]
            hit = np.isfinite(s)
            depth = np.where(hit, s, 0.0).astype(np.float32).reshape(shape)
            normals = (out["primitive_normals"].numpy()[0] * hit[:, None]).astype(np.float32).reshape(shape + (3,))
        depth.flags.writeable = False
        normals.flags.writeable = False
        with self._lock:
            self._recent[key] = (depth, normals)
            while len(self._recent) > RECENT_CASTS:
                self._recent.popitem(last=False)
        return depth, normals


_CACHE: weakref.WeakKeyDictionary[ObjectModel, ObjectRaycaster] = weakref.WeakKeyDictionary()


def raycaster_for(model: ObjectModel) -> ObjectRaycaster:
    """The cached :class:`ObjectRaycaster` of ``model`` (one per model object, freed with it)."""
    rc = _CACHE.get(model)
    if rc is None:
        rc = ObjectRaycaster(model)
        _CACHE[model] = rc
    return rc


#: (8, 3) which corners of a box take the upper bound per axis (x, y, z)
_BOX_CORNERS = np.array([[(i >> 2) & 1, (i >> 1) & 1, i & 1] for i in range(8)], dtype=bool)


def project_bbox(model: ObjectModel, T: np.ndarray, K: np.ndarray, size: tuple[int, int], margin_px: int = 2) -> Window:
    """Image window (v0, v1, u0, u1) covering the projection of the model's bounding box under pose ``T``.

    Args:
        model: the object (its axis-aligned object-frame bounding box corners are projected: conservative).
        T: (4, 4) camera-from-object pose, metres.
        K: (3, 3) intrinsics.
        size: (H, W) image size; the window is clipped to it (may be empty, e.g. (0, 0, 0, 0) off-screen).
        margin_px: pixels added on every side.

    A box reaching behind the camera (z <= 1 mm) gets the whole image, which is always safe.
    """
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"T must be (4, 4), got {T.shape}")
    K = _check_K(K)
    H, W = _check_size(size)
    lo, hi = np.asarray(model.mesh.bounds, dtype=np.float64)
    pc = np.where(_BOX_CORNERS, hi, lo) @ T[:3, :3].T + T[:3, 3]  # (8, 3) box corners in the camera frame
    if np.any(pc[:, 2] <= 1e-3):
        return 0, H, 0, W
    u = K[0, 0] * pc[:, 0] / pc[:, 2] + K[0, 2]
    v = K[1, 1] * pc[:, 1] / pc[:, 2] + K[1, 2]
    clip = lambda x, n: int(min(max(x, 0.0), n))  # noqa: E731 - np.clip of one number costs more than the rest
    u0, u1 = clip(np.floor(u.min()) - margin_px, W), clip(np.ceil(u.max()) + 1 + margin_px, W)
    v0, v1 = clip(np.floor(v.min()) - margin_px, H), clip(np.ceil(v.max()) + 1 + margin_px, H)
    if u1 <= u0 or v1 <= v0:
        return 0, 0, 0, 0
    return v0, v1, u0, u1


def union_window(windows: Iterable[Window | None]) -> Window | None:
    """The smallest window holding every non-empty one of ``windows`` (None entries and empty windows are
    skipped); None when none is left."""
    boxes = np.array([w for w in windows if w is not None and w[1] > w[0] and w[3] > w[2]]).reshape(-1, 4)
    if len(boxes) == 0:
        return None
    return int(boxes[:, 0].min()), int(boxes[:, 1].max()), int(boxes[:, 2].min()), int(boxes[:, 3].max())


@dataclass
class SceneRender:
    """A rendered scene.

    Attributes:
        depth: (H, W) float32 metres, 0 = nothing hit.
        labels: (H, W) int32 object id of the visible surface, 0 = background or table.
        normals: (H, W, 3) float32 camera-frame unit normals facing the camera, 0 where nothing was hit.
        visible_px: (M,) int64 visible pixels per object (order of the ``models`` argument).
        full_px: (M,) int64 pixels each object would cover alone (unoccluded by other objects).
    """

    depth: np.ndarray
    labels: np.ndarray
    normals: np.ndarray
    visible_px: np.ndarray
    full_px: np.ndarray

    @property
    def visib_fract(self) -> np.ndarray:
        """(M,) visible_px / full_px, 0 for objects outside the image."""
        return np.where(self.full_px > 0, self.visible_px / np.maximum(self.full_px, 1), 0.0)


def plane_frame(plane: np.ndarray, center: np.ndarray | None = None) -> np.ndarray:
    """A (4, 4) camera-from-plane frame: z = plane normal, origin on the plane.

    Args:
        plane: (4,) ``n . x + d = 0`` in the camera frame (n is normalised here).
        center: (3,) point projected onto the plane as the origin; default the optical axis' intersection with
            the plane (or the foot of the camera's perpendicular when the axis is parallel to it).
    """
    plane = np.asarray(plane, dtype=np.float64)
    if plane.shape != (4,):
        raise ValueError(f"plane must be (4,) [nx, ny, nz, d], got {plane.shape}")
    norm = np.linalg.norm(plane[:3])
    if norm < 1e-12:
        raise ValueError("plane normal must be non-zero")
    n, d = plane[:3] / norm, plane[3] / norm
    if center is None:
        center = np.array([0.0, 0.0, -d / n[2]]) if abs(n[2]) > 1e-6 else -d * n
    c = np.asarray(center, dtype=np.float64)
    c = c - (n @ c + d) * n
    x = np.cross(n, [0.0, 1.0, 0.0]) if abs(n[1]) < 0.9 else np.cross(n, [1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, np.cross(n, x), n, c
    return T


def render_plane(
    T_cam_plane: np.ndarray, extent: tuple[float, float], K: np.ndarray, size: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """Analytic render of a finite rectangle (the table) -> depth (H, W) float32 metres, normals (H, W, 3).

    Args:
        T_cam_plane: (4, 4) rectangle frame: centre at its origin, the rectangle spans its x/y axes.
        extent: (half_x, half_y) half side lengths in metres.
    """
    K = _check_K(K)
    size = _check_size(size)
    d = camera_rays(K, (0, size[0], 0, size[1]))
    n = T_cam_plane[:3, 2]
    c = T_cam_plane[:3, 3]
    denom = d @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (c @ n) / denom  # ray parameter = depth, since d has z = 1
    p = d * s[..., None] - c
    px, py = p @ T_cam_plane[:3, 0], p @ T_cam_plane[:3, 1]
    hit = np.isfinite(s) & (s > 0) & (np.abs(px) <= extent[0]) & (np.abs(py) <= extent[1])
    depth = np.where(hit, s, 0.0).astype(np.float32)
    n_face = n if c @ n < 0 else -n  # towards the camera (the origin)
    normals = np.zeros(size + (3,), np.float32)
    normals[hit] = n_face
    return depth, normals


def _object_depth(
    model: ObjectModel, T: np.ndarray, K: np.ndarray, size: tuple[int, int], with_normals: bool, stride: int
) -> tuple[Window, np.ndarray, np.ndarray | None] | None:
    """One object of :func:`render_scene` cast in its window (:func:`project_bbox`) under the (4, 4) camera-from-object
    pose ``T``: the window, its (h, w) depth in metres (0 = no hit) and (h, w, 3) normals (None without normals;
    with ``stride`` s > 1 each ray's depth fills its s x s block). None when the window is empty."""
    v0, v1, u0, u1 = project_bbox(model, T, K, size)
    if v1 <= v0 or u1 <= u0:
        return None
    if with_normals:
        dep, nor = raycaster_for(model).cast(T, K, (v0, v1, u0, u1), size)
        return (v0, v1, u0, u1), dep[0], nor[0]
    s = stride
    dep = raycaster_for(model).cast_depth(T, K, (v0, v1, u0, u1), size, s)
    if s > 1:  # each ray's depth fills its s x s block
        h, w = dep.shape
        dep = np.broadcast_to(dep[:, None, :, None], (h, s, w, s)).reshape(h * s, w * s)[: v1 - v0, : u1 - u0]
    return (v0, v1, u0, u1), dep, None


def render_scene(
    models: list[ObjectModel],
    poses: np.ndarray,
    K: np.ndarray,
    size: tuple[int, int],
    plane: np.ndarray | None = None,
    plane_extent: float | tuple[float, float] = 1.0,
    T_cam_plane: np.ndarray | None = None,
    with_normals: bool = True,
    stride: int = 1,
) -> SceneRender:
    """Z-buffer render of several objects (and optionally a finite table plane, label 0).

    Args:
        models: M objects.
        poses: (M, 4, 4) camera-from-object poses, metres.
        K: (3, 3) intrinsics; size: (H, W).
        plane: (4,) table plane ``n . x + d = 0`` in the camera frame, or None for no table.
        plane_extent: half side length(s) of the table rectangle in metres (one value = a square).
        T_cam_plane: (4, 4) table frame (centre and in-plane axes); default :func:`plane_frame` of ``plane``.
        with_normals: False leaves ``normals`` zero for the objects and casts depth only (the same depth and
            labels, bit for bit, at less cost: what a rendered mask needs).
        stride: objects cast at every ``stride``-th pixel row and column of their window (:func:`project_bbox`,
            from its top-left corner: the rays the ICP's visible source casts), depth only (``with_normals``
            False), each ray standing for the s x s block below and right of it; z-buffered per pixel. The table
            plane stays analytic at every pixel.
    """
    poses = np.asarray(poses, dtype=np.float64)
    if poses.shape != (len(models), 4, 4):
        raise ValueError(f"poses must be (M={len(models)}, 4, 4), got {poses.shape}")
    K = _check_K(K)
    H, W = _check_size(size)
    s = int(stride)
    if s < 1 or (s > 1 and with_normals):
        raise ValueError(f"stride must be >= 1, and 1 with normals; got {stride} (with_normals={with_normals})")
    zbuf = np.full((H, W), np.inf, np.float32)
    labels = np.zeros((H, W), np.int32)
    normals = np.zeros((H, W, 3), np.float32)
    full_px = np.zeros(len(models), np.int64)
    windows: list[Window | None] = []
    table = plane is not None or T_cam_plane is not None
    if table:
        Tp = plane_frame(plane) if T_cam_plane is None else np.asarray(T_cam_plane, dtype=np.float64)
        ext = (plane_extent, plane_extent) if np.isscalar(plane_extent) else tuple(plane_extent)
        pd, pn = render_plane(Tp, (float(ext[0]), float(ext[1])), K, (H, W))
        hit = pd > 0
        zbuf[hit] = pd[hit]
        normals[hit] = pn[hit]
    for i, (model, T) in enumerate(zip(models, poses)):
        cast = _object_depth(model, T, K, (H, W), with_normals, s)
        if cast is None:
            windows.append(None)
            continue
        (v0, v1, u0, u1), dep, nor = cast
        hit = dep > 0
        full_px[i] = int(np.count_nonzero(hit))
        zb = zbuf[v0:v1, u0:u1]
        closer = hit & (dep < zb)
        zb[closer] = dep[closer]
        labels[v0:v1, u0:u1][closer] = model.id
        if nor is not None:
            normals[v0:v1, u0:u1][closer] = nor[closer]
        elif table:  # the object hides the table's normals
            normals[v0:v1, u0:u1][closer] = 0.0
        windows.append((v0, v1, u0, u1))
    # an object's label is only ever written inside its own window
    visible_px = np.array(
        [
            0 if w is None else int(np.count_nonzero(labels[w[0] : w[1], w[2] : w[3]] == m.id))
            for m, w in zip(models, windows)
        ],
        np.int64,
    )
    zbuf[np.isinf(zbuf)] = 0.0
    return SceneRender(depth=zbuf, labels=labels, normals=normals, visible_px=visible_px, full_px=full_px)
