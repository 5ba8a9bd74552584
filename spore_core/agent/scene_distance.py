"""The policy's scene-distance kernel: batched torch, all objects of a scene (or of stacked scenes) at once.

The source cloud's 7th channel (:func:`spore_core.agent.observation.surface_distance_channel`) is recomputed after
every policy step from :func:`scene_surface_distance`: the signed distance of each object's points to the plane and
to the other objects under their current poses, in the policy's device and dtype. Its definition is that of
:mod:`spore_core.scene.surface_distance` (the float64 k-d tree path of the plausibility classes), with a vote
among the samples within a band of the nearest one instead of exactly k; tests/test_surface_distance.py checks
that both agree.
"""

from __future__ import annotations

import torch

#: quorum of the inside/outside vote against other objects (seed facts: 80 %)
INSIDE_QUORUM = 0.8
#: the distance channel saturates here (contacts and intersections are what it is for), metres
FAR_M = 0.05
#: neighbours voting on inside/outside: reference points within this of the nearest one, metres
VOTE_BAND_M = 0.01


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
    _check_kernel_inputs(query, ref_points, ref_normals)
    M, N, _ = query.shape
    out = torch.full((M, N), float(far_m), dtype=query.dtype, device=query.device)
    bounds = scene_bounds(scene_index) if scene_index is not None else None
    h = _plane_heights(query, plane, bounds)
    if h is not None:
        out = torch.minimum(out, h)
    if M < 2:
        return out
    obj = _object_distance(query, ref_points, ref_normals, centroids, radii, far_m, vote_band_m, bounds)
    return out if obj is None else torch.minimum(out, obj)


def _check_kernel_inputs(query: torch.Tensor, ref_points: torch.Tensor, ref_normals: torch.Tensor) -> None:
    """The shapes :func:`scene_surface_distance` takes: (M, N, 3) queries, (M, R, 3) reference points and normals."""
    if query.ndim != 3 or query.shape[-1] != 3:
        raise ValueError(f"query must be (M, N, 3), got {tuple(query.shape)}")
    M = query.shape[0]
    if ref_points.ndim != 3 or ref_points.shape[0] != M or ref_points.shape[-1] != 3:
        raise ValueError(f"ref_points must be (M={M}, R, 3), got {tuple(ref_points.shape)}")
    if ref_normals.shape != ref_points.shape:
        raise ValueError(f"ref_normals {tuple(ref_normals.shape)} must match ref_points {tuple(ref_points.shape)}")


def _plane_heights(
    query: torch.Tensor, plane: torch.Tensor | None, bounds: list[tuple[int, int]] | None
) -> torch.Tensor | None:
    """(M, N) heights in metres of the (M, N, 3) queries above their scene's plane ((4,), or (S, 4) with the
    ``bounds`` of stacked scenes), or None without a plane."""
    if bounds is None:
        return plane_distance(query, plane)
    if plane is None:
        return None
    # per scene, so that every scene's arithmetic is that of its own call
    return torch.cat([plane_distance(query[a:b], plane[s]) for s, (a, b) in enumerate(bounds)])


def _object_distance(
    query: torch.Tensor,
    ref_points: torch.Tensor,
    ref_normals: torch.Tensor,
    centroids: torch.Tensor | None,
    radii: torch.Tensor | None,
    far_m: float,
    vote_band_m: float,
    bounds: list[tuple[int, int]] | None,
) -> torch.Tensor | None:
    """(M, N) signed distance in metres of the queries to the other objects, at most ``far_m``, or None when no
    query point is near another object (arguments as in :func:`scene_surface_distance`)."""
    M, N, _ = query.shape
    qi, n_idx, counts = _candidates(query, centroids, radii, far_m, bounds)
    if len(qi) == 0:
        return None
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
    return obj.scatter_reduce(0, qi * N + n_idx, sd, "amin", include_self=True).view(M, N)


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
