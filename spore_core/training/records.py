"""The training data: generated scenes as :class:`SceneRecord` (observed inlier points, ground truth, plane), cached
under ``cache_dir`` as one .npz per (tag, seed, size, views)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from spore_core.agent.observation import observed_normal_image, robust_inliers
from spore_core.frame import Frame, backproject_pixels
from spore_core.objects.registry import ObjectRegistry

#: observed points kept per object in the cache (resampled to ``n_points`` at every use)
CACHE_POINTS = 1500


@dataclass
class SceneRecord:
    """What training needs from one generated frame (compact, cacheable without pickle).

    Attributes:
        object_ids: (M,) ids; gt_poses: (M, 4, 4); plane: (4,) camera-frame plane.
        points / normals: per object (n_i, 3) observed inlier points and normals, camera frame.
    """

    object_ids: np.ndarray
    gt_poses: np.ndarray
    plane: np.ndarray
    points: list[np.ndarray]
    normals: list[np.ndarray]


def scene_registry(dataset: str, seed: int) -> ObjectRegistry:
    """The registry the scenes are drawn from (``scene_gen.registry_for``)."""
    from spore_core.synthesis.scene_gen import registry_for

    return registry_for(dataset, seed)


def frame_plane(frame: Frame) -> np.ndarray:
    """(4,) the frame's plane: the generator's ground truth when present, else a RANSAC fit."""
    if "plane_cam" in frame.meta:
        return np.asarray(frame.meta["plane_cam"], dtype=np.float64)
    from spore_core.scene.plane import fit_plane

    return np.asarray(fit_plane(frame.depth, frame.K, frame.labels).plane, dtype=np.float64)


def frame_to_record(frame: Frame, registry: ObjectRegistry, rng: np.random.Generator) -> SceneRecord | None:
    """Observed inlier points of every object of a generated frame; None when no object is visible."""
    normals_img = observed_normal_image(frame.depth, frame.K)
    keep_ids, keep_gt, pts, nrm = [], [], [], []
    for oid, T, (v, u) in zip(frame.object_ids, frame.gt_poses, frame.pixels_by_id(frame.object_ids)):
        if len(v) < 30:  # too few pixels to learn from
            continue
        p = backproject_pixels(u, v, frame.depth[v, u], frame.K)
        n = normals_img[v, u]
        inl = robust_inliers(p, registry[int(oid)].radius)
        p, n = p[inl], n[inl]
        if len(p) > CACHE_POINTS:
            i = rng.choice(len(p), CACHE_POINTS, replace=False)
            p, n = p[i], n[i]
        keep_ids.append(int(oid)), keep_gt.append(T), pts.append(p.astype(np.float32)), nrm.append(n)
    if not keep_ids:
        return None
    return SceneRecord(np.array(keep_ids), np.stack(keep_gt), frame_plane(frame), pts, nrm)


def save_records(path: Path, records: list[SceneRecord]) -> None:
    """Flatten records into one .npz (arrays only, loadable with ``allow_pickle=False``)."""
    n_obj = np.array([len(r.object_ids) for r in records])
    n_pts = np.array([len(p) for r in records for p in r.points])
    np.savez_compressed(
        path,
        n_obj=n_obj,
        n_pts=n_pts,
        object_ids=np.concatenate([r.object_ids for r in records]),
        gt_poses=np.concatenate([r.gt_poses for r in records]),
        planes=np.stack([r.plane for r in records]),
        points=np.concatenate([p for r in records for p in r.points]),
        normals=np.concatenate([n for r in records for n in r.normals]).astype(np.float32),
    )


def load_records(path: Path) -> list[SceneRecord]:
    """Inverse of :func:`save_records`."""
    with np.load(path, allow_pickle=False) as f:
        z = {k: f[k] for k in f.files}  # an NpzFile decompresses on every access: read each array once
    obj_off = np.concatenate([[0], np.cumsum(z["n_obj"])])
    pt_off = np.concatenate([[0], np.cumsum(z["n_pts"])])
    out = []
    for s in range(len(z["n_obj"])):
        a, b = obj_off[s], obj_off[s + 1]
        out.append(
            SceneRecord(
                object_ids=z["object_ids"][a:b],
                gt_poses=z["gt_poses"][a:b],
                plane=z["planes"][s],
                points=[z["points"][pt_off[i] : pt_off[i + 1]] for i in range(a, b)],
                normals=[z["normals"][pt_off[i] : pt_off[i + 1]] for i in range(a, b)],
            )
        )
    return out


def make_records(
    registry: ObjectRegistry,
    n_frames: int,
    seed: int,
    cache_dir: str | None,
    tag: str,
    progress: bool = False,
    views_per_scene: int = 1,
) -> list[SceneRecord]:
    """Generate (or load from the cache) ``n_frames`` frames as :class:`SceneRecord`.

    Scene s is ``scene_gen.generate_scene_frames`` of the child seed (seed, s), seen from ``views_per_scene``
    cameras (the physics settle dominates the cost, a view is cheap).
    """
    from tqdm import tqdm

    path = None
    if cache_dir:
        Path(cache_dir).mkdir(parents=True, exist_ok=True)
        path = Path(cache_dir) / f"{tag}_seed{seed}_n{n_frames}_v{views_per_scene}.npz"
        if path.exists():
            return load_records(path)
        # scene s only depends on (seed, s): a larger cache of the same seed holds these frames first
        for other in sorted(Path(cache_dir).glob(f"{tag}_seed{seed}_n*_v{views_per_scene}.npz")):
            n_other = int(other.stem.split("_n")[-1].split("_v")[0])
            if n_other >= n_frames:
                return load_records(other)[:n_frames]
    from spore_core.synthesis.scene_gen import generate_scene_frames

    rng = np.random.default_rng([seed, 7])
    records: list[SceneRecord] = []
    bar = tqdm(total=n_frames, desc=f"generate {tag}", disable=not progress)
    done, scene = 0, 0
    while done < n_frames:
        frames = generate_scene_frames(registry, np.random.default_rng([seed, scene]), n_views=views_per_scene)
        scene += 1
        for f in frames[: n_frames - done]:
            r = frame_to_record(f, registry, rng)
            if r is not None:
                records.append(r)
            done += 1
            bar.update(1)
    bar.close()
    if path is not None:
        save_records(path, records)
    return records
