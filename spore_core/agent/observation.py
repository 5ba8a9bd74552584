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

from spore_core.frame import Frame, backproject_pixels, mask_window
from spore_core.objects.registry import ObjectModel

#: observed points farther than this many model radii from the observation's median are outliers
OUTLIER_RADII = 1.2
#: quorum of the inside/outside vote against other objects (seed facts: 80 %)
INSIDE_QUORUM = 0.8
#: the distance channel is clamped to +- this many radii (far objects carry no extra information)
SD_CLAMP = 2.0
#: the distance channel saturates here (contacts and intersections are what it is for), metres
FAR_M = 0.05
#: neighbours voting on inside/outside: reference points within this of the nearest one, metres
VOTE_BAND_M = 0.01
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


def plane_distance(points: torch.Tensor, plane: torch.Tensor | None) -> torch.Tensor | None:
    """Signed height above the plane ``n . p + d = 0`` (n towards the camera side): (..., N, 3) -> (..., N)."""
    if plane is None:
        return None
    return points @ plane[:3].to(points.dtype) + plane[3].to(points.dtype)


def scene_surface_distance(
    query: torch.Tensor,
    ref_points: torch.Tensor,
    ref_normals: torch.Tensor,
    plane: torch.Tensor | None,
    centroids: torch.Tensor | None = None,
    radii: torch.Tensor | None = None,
    far_m: float = FAR_M,
    vote_band_m: float = VOTE_BAND_M,
    scene_index: torch.Tensor | None = None,
) -> torch.Tensor:
    """Signed distance of each object's query points to the plane and the *other* objects of one scene.

    The definition of :mod:`spore_core.scene.surface_distance` (nearest surface sample of every other object; negative
    inside it, decided by an 80 % quorum of neighbours seeing the point behind their outward normal), made cheap
    enough for 10 iterations per frame. Why a second implementation next to the k-d tree one
    (:func:`spore_core.scene.surface_distance.scene_contacts`, float64 on the full model samples, once per frame
    for the plausibility classes): this one runs after every policy step for all objects at once, batched in
    torch on the policy's device and dtype (float32) on its few hundred reference samples per object, where a
    k-d tree per step is not available on the GPU and too slow to rebuild. tests/test_surface_distance.py checks
    that both agree on the same scene and samples. The differences:

    - only object pairs whose bounding spheres come closer than ``far_m`` are compared (the result is clipped
      at ``far_m`` anyway, so the pruning changes nothing);
    - the voting neighbours are the reference points within ``vote_band_m`` of the nearest one instead of exactly
      k = 10, so no top-k is needed (on these CPUs top-k costs ~10x the distance matrix itself).

    How it is cheap (the same numbers, bit for bit, as the plain per-pair definition:
    tests/test_surface_distance.py checks them on generated frames against a plain per-pair loop): the candidate
    query points of all pairs (those inside the obstacle's bounding sphere grown by ``far_m``) are flattened and
    grouped by obstacle, no padding; each obstacle's block is one matmul against its reference matrix and then a
    few in-place float passes small enough to stay in the L2 cache; the inside vote counts as float 0/1 sums
    (bool reductions and ``torch.where`` over the block cost several times more on these CPUs).

    Args:
        query: (M, N, 3) camera-frame points of the M objects under their current poses, metres.
        ref_points: (M, R, 3) camera-frame reference surface points of the same objects; ref_normals: (M, R, 3).
        plane: (4,) camera-frame plane ``n . p + d = 0`` with a unit normal n (not normalised here), or None.
        centroids: (M, 3) camera-frame centres and radii: (M,) metres of the bounding spheres (None = no pruning).
        far_m: clip from above, and the value where neither a plane nor a near object exists.
        scene_index: (M,) long, non-decreasing: the objects of several scenes stacked (a training batch,
            :func:`stack_scenes`); an object then meets only the objects and the plane of its own scene, and
            ``plane`` is (S, 4), one row per scene. Each scene's result is bit-identical to its own call.
    Returns:
        (M, N) metres, at most ``far_m``.
    """
    if query.ndim != 3 or query.shape[-1] != 3:
        raise ValueError(f"query must be (M, N, 3), got {tuple(query.shape)}")
    M, N, _ = query.shape
    if ref_points.ndim != 3 or ref_points.shape[0] != M or ref_points.shape[-1] != 3:
        raise ValueError(f"ref_points must be (M={M}, R, 3), got {tuple(ref_points.shape)}")
    if ref_normals.shape != ref_points.shape:
        raise ValueError(f"ref_normals {tuple(ref_normals.shape)} must match ref_points {tuple(ref_points.shape)}")
    out = torch.full((M, N), float(far_m), dtype=query.dtype, device=query.device)
    bounds = scene_bounds(scene_index) if scene_index is not None else None
    if bounds is None:
        h = plane_distance(query, plane)
    elif plane is None:
        h = None
    else:  # per scene, so that every scene's arithmetic is that of its own call
        h = torch.cat([plane_distance(query[a:b], plane[s]) for s, (a, b) in enumerate(bounds)])
    if h is not None:
        out = torch.minimum(out, h)
    if M < 2:
        return out
    qi, n_idx, counts = _candidates(query, centroids, radii, far_m, bounds)
    if len(qi) == 0:
        return out
    x = query[qi, n_idx]  # (K, 3) candidate points, grouped by obstacle (counts[j] rows for obstacle j)
    xx = (x * x).sum(-1, keepdim=True)
    x1 = torch.cat([x, torch.ones_like(x[:, :1])], dim=-1)  # (K, 4)
    y, ny = ref_points, ref_normals
    R = y.shape[1]
    # One matmul per obstacle gives both |x - y|^2 - |x|^2 = |y|^2 - 2 x.y and n_y . (y - x) of every pair:
    # [x, 1] @ [[-2 y, -n_y], [|y|^2, n_y . y]]
    last_row = torch.cat([(y * y).sum(-1), (y * ny).sum(-1)], dim=1)[..., None]
    rhs = torch.cat([torch.cat([-2.0 * y, -ny], dim=1), last_row], dim=-1).transpose(1, 2)  # (M, 4, 2R)
    parts, s = [], 0
    for j, c in enumerate(counts):
        if c:
            parts.append(_nearest_and_vote(x1[s : s + c], xx[s : s + c], rhs[j], R, vote_band_m))
            s += c
    dmin, n_in, n_vote = (torch.cat(p) if len(p) > 1 else p[0] for p in zip(*parts))
    sd = torch.where(n_in > INSIDE_QUORUM * n_vote, -dmin, dmin).clamp(max=far_m)
    obj = torch.full((M * N,), float(far_m), dtype=query.dtype, device=query.device)
    obj = obj.scatter_reduce(0, qi * N + n_idx, sd, "amin", include_self=True).view(M, N)
    return torch.minimum(out, obj)


def scene_bounds(scene_index: torch.Tensor) -> list[tuple[int, int]]:
    """(M,) non-decreasing scene index of stacked objects -> per scene its object rows ``[a, b)``."""
    counts = torch.bincount(scene_index).tolist()
    if len(scene_index) > 1 and bool((scene_index[1:] < scene_index[:-1]).any()):
        raise ValueError("scene_index must be non-decreasing (the scenes' objects stacked one after the other)")
    ends = [int(e) for e in torch.tensor(counts).cumsum(0).tolist()]
    return [(e - c, e) for c, e in zip(counts, ends)]


def _candidates(
    query: torch.Tensor,
    centroids: torch.Tensor | None,
    radii: torch.Tensor | None,
    far_m: float,
    bounds: list[tuple[int, int]] | None = None,
) -> tuple[torch.Tensor, torch.Tensor, list[int]]:
    """The (query object i, point n) rows of :func:`scene_surface_distance` that need point pairs, by obstacle j.

    Pairs i != j whose bounding spheres come closer than ``far_m``; of those, the points of i inside j's sphere
    grown by ``far_m`` (every other point saturates at ``far_m``). None centroids / radii = all pairs, all points.
    With ``bounds`` (stacked scenes, :func:`scene_bounds`) only pairs within one scene.
    Returns (K,) object and (K,) point indices ordered by obstacle, and per obstacle its row count (M ints).
    """
    M, N, _ = query.shape
    dev = query.device
    ar = torch.arange(M, device=dev)
    jj, ii = torch.meshgrid(ar, ar, indexing="ij")  # pairs ordered by the obstacle j, then i
    near = ii != jj
    if bounds is not None:
        scene = torch.repeat_interleave(
            torch.arange(len(bounds), device=dev), torch.tensor([b - a for a, b in bounds], device=dev)
        )
        near &= scene[ii] == scene[jj]
    pruned = centroids is not None and radii is not None
    if pruned:
        if bounds is None:
            gap = torch.cdist(centroids[None], centroids[None])[0] - radii[:, None] - radii[None, :]
        else:  # per scene block (cdist switches kernels with the size; a scene must not see its batch)
            gap = torch.full((M, M), float("inf"), dtype=centroids.dtype, device=dev)
            for a, b in bounds:
                c, r = centroids[a:b], radii[a:b]
                gap[a:b, a:b] = torch.cdist(c[None], c[None])[0] - r[:, None] - r[None, :]
        near &= gap.t() < far_m
    pi, pj = ii[near], jj[near]
    if len(pi) == 0:
        empty = torch.zeros(0, dtype=torch.long, device=dev)
        return empty, empty, [0] * M
    if pruned:
        cand = (query[pi] - centroids[pj][:, None]).norm(dim=-1) < (radii[pj] + far_m)[:, None]  # (P, N)
    else:
        cand = torch.ones((len(pi), N), dtype=torch.bool, device=dev)
    p_idx, n_idx = torch.nonzero(cand, as_tuple=True)  # ordered by pair, so by obstacle
    return pi[p_idx], n_idx, torch.bincount(pj[p_idx], minlength=M).tolist()


def _nearest_and_vote(
    x1: torch.Tensor, xx: torch.Tensor, rhs: torch.Tensor, R: int, vote_band_m: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One obstacle's block: (c, 4) ``[x, 1]`` rows, (c, 1) ``|x|^2``, its (4, 2R) reference matrix ->
    (c,) nearest distance, (c,) voters behind the surface, (c,) voters (float counts)."""
    both = x1 @ rhs  # (c, 2R)
    d2 = both[:, :R].add_(xx)
    dmin = d2.amin(dim=-1).clamp_(min=0.0).sqrt_()
    # Votes as 0/1 floats written in place (one pass each): d2 < (dmin + band)^2 (within the band of the nearest)
    # and n_y . (y - x) > 0 (x lies behind the surface at y); reducing bools or torch.where would cost several
    # times more here.
    voter = d2.lt_(((dmin + vote_band_m) ** 2)[:, None])
    behind = both[:, R:].gt_(0.0)
    return dmin, behind.mul_(voter).sum(-1), voter.sum(-1)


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
