"""The policy's observation: per object a target cloud (observed) and a source cloud (model), 7 channels each.

Both clouds are expressed in the object's *reference frame* (the object frame under the initial pose, see
:mod:`spore_core.agent.actions`), centred on the model centroid and scaled by the model radius, so one network handles
objects of any size. Channels: xyz (3), normal (3), signed surface distance to the rest of the scene (1):

- target: the segmented observed points, outlier-robust (points far from the median are dropped), with normals
  estimated on the depth image; its distance channel is the height above the supporting plane. The target does
  not move between iterations, so its features are computed once per frame.
- source: model surface points under the current pose; its distance channel is the signed distance of each
  point to the plane and to the other objects under *their* current poses, recomputed after every step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from spore_core.agent.scene_distance import FAR_M, plane_distance, scene_surface_distance
from spore_core.frame import Frame, backproject_pixels, mask_window
from spore_core.objects.registry import ObjectModel

#: observed points farther than this many model radii from the observation's median are outliers
OUTLIER_RADII = 1.2
#: the distance channel is clamped to +- this many radii (far objects carry no extra information)
SD_CLAMP = 2.0
#: model points per object used as the *reference* set of the scene distance (queries use all source points)
N_REFERENCE_POINTS = 256


@dataclass
class TargetClouds:
    """Observed points of the M objects of a frame, resampled to a fixed count.

    Attributes:
        points: (M, N, 3) float32 camera-frame points, metres.
        normals: (M, N, 3) float32 camera-frame unit normals (towards the camera).
        n_observed: (M,) int number of distinct inlier points before resampling (0 = no observation).
    """

    points: np.ndarray
    normals: np.ndarray
    n_observed: np.ndarray


def observed_normal_image(
    depth: np.ndarray,
    K: np.ndarray,
    roi: np.ndarray | None = None,
    margin_px: int = 48,
    window: tuple[int, int, int, int] | None = None,
) -> np.ndarray:
    """(H, W, 3) observed camera-frame normals of :mod:`spore_core.scene.observed_normals` (hole fill, blur,
    derivatives).

    Args:
        roi: (H, W) bool pixels that need normals (e.g. ``labels > 0``): only their bounding box grown by
            ``margin_px`` is processed (the blur and derivatives are local, so inside it nothing changes except
            within a blur radius of the crop border), zeros elsewhere. None = the whole image.
        window: (v0, v1, u0, u1) to process instead of ``roi``'s grown box (used as given).
    """
    from spore_core.scene.observed_normals import observed_normals as estimate

    if roi is None and window is None:
        return np.asarray(estimate(depth, K), dtype=np.float32)
    out = np.zeros(depth.shape + (3,), np.float32)
    win = window if window is not None else mask_window(roi, margin_px)
    if win is None or win[1] <= win[0] or win[3] <= win[2]:
        return out
    v0, v1, u0, u1 = win
    Kc = np.array(K, dtype=np.float64, copy=True)
    Kc[0, 2] -= u0
    Kc[1, 2] -= v0
    out[v0:v1, u0:u1] = estimate(np.ascontiguousarray(depth[v0:v1, u0:u1]), Kc)
    return out


def robust_inliers(points: np.ndarray, radius: float) -> np.ndarray:
    """(N, 3) points -> (N,) bool, False for points farther than ``OUTLIER_RADII * radius`` from the median."""
    if len(points) == 0:
        return np.zeros(0, dtype=bool)
    med = np.median(points, axis=0)
    return np.linalg.norm(points - med, axis=-1) <= OUTLIER_RADII * radius


def resample_indices(n_available: int, n: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of ``n`` samples out of ``n_available``: without replacement when possible, else with."""
    if n_available <= 0:
        raise ValueError("cannot resample from an empty set")
    if n_available >= n:
        return rng.choice(n_available, size=n, replace=False)
    return np.concatenate([np.arange(n_available), rng.integers(0, n_available, size=n - n_available)])


def extract_targets(
    frame: Frame,
    models: list[ObjectModel],
    n_points: int,
    rng: np.random.Generator,
    normal_image: np.ndarray | None = None,
    keep_fraction: np.ndarray | None = None,
) -> TargetClouds:
    """Segment, clean and resample the observed points of every object of a frame.

    Args:
        frame: depth (H, W) metres, 0 = invalid; K (3, 3); labels (H, W) object id per pixel; object_ids (M,).
        models: the M objects' models (for the outlier radius).
        n_points: points per cloud.
        normal_image: (H, W, 3) observed normals, computed here when None.
        keep_fraction: (M,) fraction of each object's pixels kept (training augmentation), None = all.
    """
    if n_points < 1:
        raise ValueError(f"n_points must be positive, got {n_points}")
    depth, K = frame.depth, frame.K
    if normal_image is None:
        normal_image = observed_normal_image(depth, K)
    M = len(frame.object_ids)
    pts = np.zeros((M, n_points, 3), dtype=np.float32)
    nrm = np.zeros((M, n_points, 3), dtype=np.float32)
    counts = np.zeros(M, dtype=np.int64)
    for i, (model, (v, u)) in enumerate(zip(models, frame.pixels_by_id(frame.object_ids))):
        if keep_fraction is not None and len(v) > 0:
            keep = rng.random(len(v)) < keep_fraction[i]
            v, u = v[keep], u[keep]
        if len(v) == 0:
            continue
        p = backproject_pixels(u, v, depth[v, u], K)
        n = normal_image[v, u]
        inl = robust_inliers(p, model.radius)
        p, n = p[inl], n[inl]
        counts[i] = len(p)
        if len(p) == 0:
            continue
        idx = resample_indices(len(p), n_points, rng)
        pts[i] = p[idx]
        nrm[i] = n[idx]
    return TargetClouds(points=pts, normals=nrm, n_observed=counts)


def surface_distance_channel(
    T_cam: torch.Tensor,
    model_points: torch.Tensor,
    ref_points: torch.Tensor,
    ref_normals: torch.Tensor,
    radius: torch.Tensor,
    plane: torch.Tensor | None,
    centroid: torch.Tensor | None = None,
    scene_index: torch.Tensor | None = None,
) -> torch.Tensor:
    """The source's 7th channel for one scene: (M, N) signed distance in radii, clamped to +-SD_CLAMP.

    Args:
        T_cam: (M, 4, 4) current camera-from-object poses.
        model_points: (M, N, 3) source points (object frame); ref_points / ref_normals: (M, R, 3) object frame.
        radius: (M,) metres; plane: (4,) camera-frame plane or None.
        centroid: (M, 3) object-frame centroids; given, far object pairs are skipped (bounding spheres).
        scene_index: (M,) scene of each object for stacked scenes (``plane`` then (S, 4)); see
            :func:`scene_surface_distance`.
    """
    R, t = T_cam[:, :3, :3], T_cam[:, :3, 3]
    q = model_points @ R.transpose(1, 2) + t[:, None]
    rp = ref_points @ R.transpose(1, 2) + t[:, None]
    rn = ref_normals @ R.transpose(1, 2)
    c = t + (R @ centroid[:, :, None])[:, :, 0] if centroid is not None else None
    sd = scene_surface_distance(q, rp, rn, plane, c, radius if centroid is not None else None, scene_index=scene_index)
    return (sd / radius[:, None]).clamp(-SD_CLAMP, SD_CLAMP)


def target_observation(
    points_cam: torch.Tensor,
    normals_cam: torch.Tensor,
    T0: torch.Tensor,
    centroid: torch.Tensor,
    radius: torch.Tensor,
    plane: torch.Tensor | None,
) -> torch.Tensor:
    """(M, N, 7) normalised target observation in the reference frames ``T0`` (constant over iterations).

    Args:
        points_cam, normals_cam: (M, N, 3) camera frame; T0: (M, 4, 4) camera-from-reference;
        centroid: (M, 3) object frame metres; radius: (M,) metres; plane: (4,) camera frame or None.
    """
    R0, t0 = T0[:, :3, :3], T0[:, :3, 3]
    p_ref = (points_cam - t0[:, None]) @ R0  # R0^T (p - t0), row-vector form
    n_ref = normals_cam @ R0
    xyz = (p_ref - centroid[:, None]) / radius[:, None, None]
    h = plane_distance(points_cam, plane)
    # the same saturation as the source channel, so both clouds speak the same units
    sd = torch.full_like(xyz[..., 0], FAR_M) if h is None else h.clamp(max=FAR_M)
    sd = (sd / radius[:, None]).clamp(-SD_CLAMP, SD_CLAMP)
    return torch.cat([xyz, n_ref, sd[..., None]], dim=-1)


def source_observation(
    T_rel: torch.Tensor,
    model_points: torch.Tensor,
    model_normals: torch.Tensor,
    centroid: torch.Tensor,
    radius: torch.Tensor,
    surface_distance: torch.Tensor,
) -> torch.Tensor:
    """(M, N, 7) normalised source observation: model points under ``T_rel`` in the reference frame.

    Args:
        T_rel: (M, 4, 4) reference-from-object; model_points / model_normals: (M, N, 3) object frame;
        centroid: (M, 3); radius: (M,); surface_distance: (M, N) in radii (see :func:`surface_distance_channel`).
    """
    R, t = T_rel[:, :3, :3], T_rel[:, :3, 3]
    p = model_points @ R.transpose(1, 2) + t[:, None]
    n = model_normals @ R.transpose(1, 2)
    xyz = (p - centroid[:, None]) / radius[:, None, None]
    return torch.cat([xyz, n, surface_distance[..., None]], dim=-1)


@dataclass
class SceneTensors:
    """Everything the policy needs about one scene (or a stack of scenes) that does not change between iterations.

    A stack of S scenes (:func:`stack_scenes`, training's batched rollout) is one SceneTensors whose M objects are
    those of all scenes one after the other, with ``scene_index`` set: the surface distance then stays within each
    scene, ``plane`` holds one row per scene and ``channel_on`` the ablation per object.

    Attributes:
        T0: (M, 4, 4) camera-from-reference (initial) poses, float64.
        model_points / model_normals: (M, N, 3) source samples in the object frame, float32.
        ref_points / ref_normals: (M, R, 3) object-frame samples used as the scene-distance reference set.
        centroid: (M, 3) float32 metres; radius: (M,) float32 metres.
        plane: (4,) float32 camera-frame plane or None.
        target: (M, N, 7) normalised target observation (constant).
        use_plausibility_channel: False zeroes the 7th channel of both clouds (the ablation); for a stack, True
            when any of its scenes uses the channel.
        scene_index: (M,) long scene of each object, non-decreasing (None = one scene); plane is then (S, 4).
        channel_on: (M,) bool per object: the channel is on in its scene (None = ``use_plausibility_channel``).
    """

    T0: torch.Tensor
    model_points: torch.Tensor
    model_normals: torch.Tensor
    ref_points: torch.Tensor
    ref_normals: torch.Tensor
    centroid: torch.Tensor
    radius: torch.Tensor
    plane: torch.Tensor | None
    target: torch.Tensor
    use_plausibility_channel: bool = True
    scene_index: torch.Tensor | None = None
    channel_on: torch.Tensor | None = None

    def poses(self, T_rel: torch.Tensor) -> torch.Tensor:
        """(M, 4, 4) camera-from-object poses for reference-from-object ``T_rel``."""
        return self.T0 @ T_rel.to(self.T0.dtype)

    def surface_distance(self, T_rel: torch.Tensor) -> torch.Tensor:
        """(M, N) source distance channel in radii under the current poses of all objects."""
        return surface_distance_channel(
            self.poses(T_rel).float(),
            self.model_points,
            self.ref_points,
            self.ref_normals,
            self.radius,
            self.plane,
            self.centroid,
            self.scene_index,
        )

    def source(self, T_rel: torch.Tensor, sd: torch.Tensor | None = None) -> torch.Tensor:
        """(M, N, 7) normalised source observation under ``T_rel`` (distance channel recomputed if not given)."""
        if sd is None:
            sd = self.surface_distance(T_rel) if self.use_plausibility_channel else None
        if sd is None or not self.use_plausibility_channel:
            sd = torch.zeros(self.model_points.shape[:2], dtype=torch.float32, device=self.model_points.device)
        elif self.channel_on is not None:
            sd = torch.where(self.channel_on[:, None], sd, torch.zeros_like(sd))
        return source_observation(T_rel.float(), self.model_points, self.model_normals, self.centroid, self.radius, sd)

    def target_input(self) -> torch.Tensor:
        """(M, N, 7) target observation, 7th channel zeroed for the ablation."""
        if self.use_plausibility_channel and self.channel_on is None:
            return self.target
        t = self.target.clone()
        if self.channel_on is None:
            t[..., 6] = 0.0
        else:
            t[~self.channel_on, :, 6] = 0.0
        return t


def stack_scenes(scenes: list[SceneTensors]) -> SceneTensors:
    """S one-scene :class:`SceneTensors` (the same point counts) -> one stack of all their objects, scene by scene.

    A rollout of the stack computes for every scene what a rollout of that scene alone computes (the surface
    distance stays within each scene; tests/test_batched_env.py checks it bit for bit). A scene without a plane
    gets the row (0, 0, 0, FAR_M): its height is then FAR_M everywhere, which the channel's saturation at FAR_M
    makes the same as no plane.
    """
    if not scenes:
        raise ValueError("stack_scenes needs at least one scene")
    if any(s.scene_index is not None for s in scenes):
        raise ValueError("stack_scenes takes one-scene SceneTensors, not stacks")
    dev = scenes[0].T0.device

    def cat(name: str) -> torch.Tensor:
        return torch.cat([getattr(s, name) for s in scenes])

    counts = torch.tensor([len(s.T0) for s in scenes], device=dev)
    no_plane = torch.tensor([0.0, 0.0, 0.0, FAR_M], dtype=torch.float32, device=dev)
    planes = None
    if any(s.plane is not None for s in scenes):
        planes = torch.stack([no_plane if s.plane is None else s.plane.float() for s in scenes])
    channel = torch.repeat_interleave(torch.tensor([s.use_plausibility_channel for s in scenes], device=dev), counts)
    return SceneTensors(
        T0=cat("T0"),
        model_points=cat("model_points"),
        model_normals=cat("model_normals"),
        ref_points=cat("ref_points"),
        ref_normals=cat("ref_normals"),
        centroid=cat("centroid"),
        radius=cat("radius"),
        plane=planes,
        target=cat("target"),
        use_plausibility_channel=bool(channel.any()),
        scene_index=torch.repeat_interleave(torch.arange(len(scenes), device=dev), counts),
        channel_on=channel,
    )


def build_scene_tensors(
    targets: TargetClouds,
    models: list[ObjectModel],
    T0: np.ndarray,
    plane: np.ndarray | None,
    n_points: int,
    rng: np.random.Generator,
    device: torch.device | str = "cpu",
    use_plausibility_channel: bool = True,
    n_reference: int = N_REFERENCE_POINTS,
) -> SceneTensors:
    """Assemble :class:`SceneTensors` for M objects.

    Args:
        targets: the observed clouds (``targets.points`` (M, n_points, 3)).
        models: the M object models; T0: (M, 4, 4) initial camera-from-object poses.
        plane: (4,) camera-frame plane or None; n_points: source points per object.
        rng: picks the model surface samples.
    """
    M = len(models)
    if T0.shape != (M, 4, 4) or targets.points.shape[:2] != (M, n_points):
        raise ValueError(
            f"expected T0 (M={M}, 4, 4) and targets (M, {n_points}, 3), got {T0.shape} and {targets.points.shape}"
        )
    dev = torch.device(device)
    mp, mn, rp, rn = [], [], [], []
    for m in models:
        i = rng.choice(len(m.points), size=n_points, replace=len(m.points) < n_points)
        j = rng.choice(len(m.points), size=n_reference, replace=len(m.points) < n_reference)
        mp.append(m.points[i]), mn.append(m.normals[i]), rp.append(m.points[j]), rn.append(m.normals[j])

    def f32(a) -> torch.Tensor:
        return torch.as_tensor(np.asarray(a), dtype=torch.float32, device=dev)

    centroid = f32([m.centroid for m in models])
    radius = f32([m.radius for m in models])
    T0_t = torch.as_tensor(T0, dtype=torch.float64, device=dev)
    plane_t = None if plane is None else f32(plane)
    target = target_observation(f32(targets.points), f32(targets.normals), T0_t.float(), centroid, radius, plane_t)
    return SceneTensors(
        T0=T0_t,
        model_points=f32(np.stack(mp)),
        model_normals=f32(np.stack(mn)),
        ref_points=f32(np.stack(rp)),
        ref_normals=f32(np.stack(rn)),
        centroid=centroid,
        radius=radius,
        plane=plane_t,
        target=target,
        use_plausibility_channel=use_plausibility_channel,
    )
