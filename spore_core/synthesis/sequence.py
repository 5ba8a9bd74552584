"""Synthetic tracking sequences: a camera moving around one settled scene, detector inits every N-th frame.

    settle_objects (scene_gen) -> camera orbit at ``rate_hz`` -> render_view per frame (depth, mask, gt, inits)
    -> optionally one object moved or removed at ``event_frame`` (ground truth follows the change)

Every frame is rendered like :func:`spore_core.synthesis.scene_gen.render_view` (the same noise models); the
PoseCNN-like initial poses of a frame are its detector output, used only on detection frames (``detect[i]``,
every ``detect_every``-th frame from 0). ``frame.meta["detection"]`` says whether a frame carries the detector's
mask and poses (``spore make-bag --sequence`` writes masks and initial_poses only for those frames).

Camera: azimuth ``az0 + orbit_deg_s * t``, elevation and distance swinging gently (+-5 degrees, +-5 cm over the
sequence), always looking at the table centre. Event "move": the object slides 8-15 cm over the table and turns
30-90 degrees about the vertical (resting on the table top); "remove": it is taken away (it leaves the depth,
the labels and the ground truth).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from spore_core.frame import YCBV_K, YCBV_SIZE, Frame
from spore_core.objects.registry import ObjectRegistry
from spore_core.synthesis.scene_gen import SettledScene, look_at, render_view, settle_objects

EVENTS = ("none", "move", "remove")


@dataclass(frozen=True)
class SequenceConfig:
    """How a sequence is made.

    Attributes:
        n_frames: frames (>= 2).
        rate_hz: camera frame rate.
        detect_every: detector inits on every N-th frame (frame 0 always).
        orbit_deg_s: camera azimuth speed around the table centre, degrees per second.
        distance_m: camera distance to the table centre at the start, metres.
        elevation_deg: camera elevation at the start, degrees.
        event: "none", "move" or "remove" (one object, at ``event_frame``).
        event_frame: frame of the event; None = the first non-detection frame after the middle.
        n_objects: (min, max) objects dropped on the table.
        scale: image scale (1 = 640 x 480 YCB-Video camera; 0.5 = 320 x 240 with K halved).
        noise: depth and mask noise as :func:`render_view`.
    """

    n_frames: int = 45
    rate_hz: float = 15.0
    detect_every: int = 10
    orbit_deg_s: float = 20.0
    distance_m: float = 0.8
    elevation_deg: float = 40.0
    event: str = "none"
    event_frame: int | None = None
    n_objects: tuple[int, int] = (4, 6)
    scale: float = 1.0
    noise: bool = True

    def __post_init__(self) -> None:
        if self.n_frames < 2 or self.detect_every < 1 or self.rate_hz <= 0:
            raise ValueError(f"need n_frames >= 2, detect_every >= 1, rate_hz > 0; got {self}")
        if self.event not in EVENTS:
            raise ValueError(f"event must be one of {EVENTS}, got {self.event!r}")
        if not 0 < self.scale <= 1:
            raise ValueError(f"scale must be in (0, 1], got {self.scale}")


@dataclass
class Sequence:
    """A generated sequence.

    Attributes:
        frames: (N,) frames in time order: depth, K, labels (the detector's mask), object_ids (the objects
            visible in that frame), init_poses (detector output), gt_poses, stamp_ns; meta["detection"].
        detect: (N,) bool, frames carrying detector masks and poses.
        event: "none", "move" or "remove"; event_frame: its frame (-1 for none); event_id: the object (0 for none).
        rate_hz: frame rate.
    """

    frames: list[Frame]
    detect: np.ndarray
    event: str = "none"
    event_frame: int = -1
    event_id: int = 0
    rate_hz: float = 15.0
    scene: SettledScene | None = field(default=None, repr=False)


def camera_path(cfg: SequenceConfig, az0_rad: float) -> np.ndarray:
    """(N, 4, 4) T_world_cam of the orbit (see the module docstring)."""
    t = np.arange(cfg.n_frames) / cfg.rate_hz
    phase = 2 * np.pi * np.arange(cfg.n_frames) / max(cfg.n_frames, 1)
    az = az0_rad + np.radians(cfg.orbit_deg_s) * t
    el = np.radians(cfg.elevation_deg + 5.0 * np.sin(phase))
    d = cfg.distance_m + 0.05 * np.sin(0.5 * phase)
    eye = np.stack([d * np.cos(el) * np.cos(az), d * np.cos(el) * np.sin(az), d * np.sin(el)], axis=1)
    return np.stack([look_at(e, np.zeros(3)) for e in eye])


def _lowest_z(scene: SettledScene, k: int, T_world_obj: np.ndarray) -> float:
    v = np.asarray(scene.models[k].mesh.vertices)
    return float((v @ T_world_obj[:3, :3].T + T_world_obj[:3, 3])[:, 2].min())


def moved_scene(scene: SettledScene, k: int, rng: np.random.Generator) -> SettledScene:
    """The scene with object ``k`` slid 8-15 cm over the table (clear of the others' bounding spheres when a
    direction allows) and turned 30-90 degrees about the vertical, resting on the table top."""
    T = scene.T_world_obj.copy()
    others = [i for i in range(len(scene.models)) if i != k]
    best, best_gap = None, -np.inf
    for _ in range(24):
        ang, dist = rng.uniform(0, 2 * np.pi), rng.uniform(0.08, 0.15)
        yaw = np.radians(rng.uniform(30, 90)) * rng.choice([-1, 1])
        Rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
        Tk = T[k].copy()
        Tk[:3, :3] = Rz @ Tk[:3, :3]
        Tk[:2, 3] += dist * np.array([np.cos(ang), np.sin(ang)])
        if np.any(np.abs(Tk[:2, 3]) > scene.table_half_extents - scene.models[k].radius):
            continue
        gaps = [
            np.linalg.norm(Tk[:2, 3] - T[i, :2, 3]) - scene.models[k].radius - scene.models[i].radius for i in others
        ]
        gap = min(gaps) if gaps else 1.0
        if gap > best_gap:
            best, best_gap = Tk, gap
        if gap > 0:
            break
    if best is None:
        raise RuntimeError("no place on the table to move the object to")
    best[2, 3] -= _lowest_z(scene, k, best)  # resting on the table top (z = 0)
    T[k] = best
    return SettledScene(list(scene.models), T, scene.table_half_extents)


def removed_scene(scene: SettledScene, k: int) -> SettledScene:
    """The scene without object ``k``."""
    keep = [i for i in range(len(scene.models)) if i != k]
    return SettledScene([scene.models[i] for i in keep], scene.T_world_obj[keep], scene.table_half_extents)


def _top_z(scene: SettledScene, k: int) -> float:
    v = np.asarray(scene.models[k].mesh.vertices)
    T = scene.T_world_obj[k]
    return float((v @ T[:3, :3].T + T[:3, 3])[:, 2].max())


def _event_object(scene: SettledScene, visible_ids: np.ndarray) -> int:
    """Index of the object to move / remove: of the visible ones, the one reaching highest above the table (a
    flat object taken away leaves depth within a centimetre of where it lay: no depth-only signal can tell)."""
    seen = {int(i) for i in visible_ids}
    tops = [(_top_z(scene, i), i) for i, m in enumerate(scene.models) if int(m.id) in seen]
    return max(tops)[1] if tops else 0


def generate_sequence(
    registry: ObjectRegistry, seed: int, cfg: SequenceConfig = SequenceConfig(), base_stamp_ns: int = 0
) -> Sequence:
    """One sequence from ``seed`` (same seed and config -> the same sequence)."""
    rng = np.random.default_rng([int(seed), 1601])
    ids = list(registry)
    for _ in range(8):
        n = int(rng.integers(cfg.n_objects[0], cfg.n_objects[1] + 1))
        chosen = [int(i) for i in rng.choice(ids, size=min(n, len(ids)), replace=False)]
        scene = settle_objects([registry[i] for i in chosen], rng)
        if len(scene.models) >= min(cfg.n_objects[0], len(chosen)):
            break
    else:
        raise RuntimeError("could not settle a scene for the sequence")
    K = np.asarray(YCBV_K, dtype=np.float64).copy()
    K[:2] *= cfg.scale
    K[:2, 2] = (np.asarray(YCBV_K)[:2, 2] + 0.5) * cfg.scale - 0.5
    size = (int(round(YCBV_SIZE[0] * cfg.scale)), int(round(YCBV_SIZE[1] * cfg.scale)))
    cams = camera_path(cfg, float(rng.uniform(0, 2 * np.pi)))
    period_ns = int(round(1e9 / cfg.rate_hz))
    detect = np.arange(cfg.n_frames) % cfg.detect_every == 0
    event_frame = -1
    if cfg.event != "none":
        event_frame = (
            cfg.event_frame
            if cfg.event_frame is not None
            else int(next(i for i in range(cfg.n_frames // 2, cfg.n_frames) if not detect[i]))
        )
    frames, event_id, current = [], 0, scene
    for i, T_world_cam in enumerate(cams):
        if i == event_frame:
            k = _event_object(scene, frames[-1].object_ids)
            event_id = int(scene.models[k].id)
            current = moved_scene(scene, k, rng) if cfg.event == "move" else removed_scene(scene, k)
        f = render_view(current, T_world_cam, rng, noise=cfg.noise, K=K, size=size)
        f.stamp_ns = int(base_stamp_ns) + i * period_ns
        f.meta.update(detection=bool(detect[i]), image_id=i, scene_id=f"sequence-{seed}")
        frames.append(f)
    return Sequence(frames, detect, cfg.event, event_frame, event_id, cfg.rate_hz, scene)


def nearest_pair(frame: Frame, min_distance_m: float = 0.0) -> tuple[int, int] | None:
    """The two object ids of ``frame`` whose ground-truth origins are nearest each other (ascending) of those at
    least ``min_distance_m`` apart, None with no such pair or no ground truth."""
    if frame.gt_poses is None or len(frame.object_ids) < 2:
        return None
    t = frame.gt_poses[:, :3, 3]
    d = np.linalg.norm(t[:, None] - t[None], axis=-1) + np.diag(np.full(len(t), np.inf))
    d[d < min_distance_m] = np.inf
    if not np.isfinite(d).any():
        return None
    i, j = np.unravel_index(int(np.argmin(d)), d.shape)
    a, b = sorted((int(frame.object_ids[i]), int(frame.object_ids[j])))
    return a, b


def swap_identities(frame: Frame, a: int, b: int) -> Frame:
    """A copy of detection frame ``frame`` whose detector output swaps objects ``a`` and ``b``: each one's mask
    pixels and initial pose carry the other's id (an identity swap of the detector); depth and ground truth are
    unchanged."""
    ids = [int(i) for i in frame.object_ids]
    ia, ib = ids.index(int(a)), ids.index(int(b))
    init = frame.init_poses.copy()
    init[[ia, ib]] = init[[ib, ia]]
    labels = np.asarray(frame.labels).copy()
    labels[frame.labels == a], labels[frame.labels == b] = b, a
    return replace(frame, labels=labels, init_poses=init, meta=dict(frame.meta))
