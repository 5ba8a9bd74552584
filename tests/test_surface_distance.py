"""The two surface-distance implementations agree: the k-d tree path of the plausibility classes
(:func:`spore_core.scene.surface_distance.scene_contacts`, float64, exact k = 10 nearest samples) and the batched
torch kernel of the policy's channel (:func:`spore_core.agent.scene_distance.scene_surface_distance`, run here in the
policy's float32, voting with the samples within 1 cm of the nearest one).

Tolerances, on the same scene and the same reference samples (each object's full model samples):

- magnitude (distance to the nearest sample of another object): both take the same nearest sample, so they differ
  only by rounding. The torch kernel expands ``|x - y|^2 = |x|^2 - 2 x.y + |y|^2`` in float32 with ``|x| ~ 0.8 m``:
  each term rounds by ~6e-8 x 0.64 m^2, four of them ~2.4e-7 m^2 of d^2, which is at most sqrt(2.4e-7) ~ 0.5 mm
  of d at contact (and far less away from it). Tolerance 0.5 mm; in float64 1e-9 m.
- sign (inside / outside): the two votes take different neighbours, which only matters where both sides of a
  thin region or an edge lie within the band, i.e. within a few millimetres of a surface. Beyond 5 mm from the
  nearest surface they must agree everywhere; over all points in 90 % of the cases (as the policy test).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from spore_core.agent.scene_distance import FAR_M, INSIDE_QUORUM, VOTE_BAND_M, scene_surface_distance
from spore_core.geometry import axis_angle_to_matrix, make_pose
from spore_core.objects.registry import make_object_model
from spore_core.scene.surface_distance import scene_contacts

BOX = make_object_model(1, "box", trimesh.creation.box((0.10, 0.06, 0.04)), "box", n_points=2048)
CUBE = make_object_model(2, "cube", trimesh.creation.box((0.08, 0.08, 0.05)), "box", n_points=2048)
CAN = make_object_model(3, "can", trimesh.creation.cylinder(0.035, 0.10, sections=72), "cylinder", n_points=2048)
# a camera 0.8 m from a table it looks down on at 45 degrees: table frame z = up
T_CAM_TABLE = make_pose(axis_angle_to_matrix(np.array([1.0, 0.0, 0.0]), np.deg2rad(-135.0)), np.array([0.0, 0.1, 0.8]))


def _on_table(x: float, y: float, z: float, yaw: float = 0.0) -> np.ndarray:
    """T_cam_obj of an object whose origin is at table coordinates (x, y, z) metres, turned by ``yaw`` rad."""
    return T_CAM_TABLE @ make_pose(axis_angle_to_matrix(np.array([0.0, 0.0, 1.0]), yaw), np.array([x, y, z]))


SCENES = {
    # a cube 3 mm above a box, a can beside them: nothing penetrates
    "stacked": np.stack(
        [_on_table(0, 0, 0.02, 0.3), _on_table(0, 0, 0.04 + 0.025 + 0.003), _on_table(0.03, 0.075, 0.05)]
    ),
    # the cube sunk 1 cm into the table and 4 cm into the box, the can overlapping the box's end
    "penetrating": np.stack([_on_table(0, 0, 0.02, 0.3), _on_table(0.05, 0, 0.015), _on_table(-0.07, 0.03, 0.05)]),
}
MODELS = [BOX, CUBE, CAN]


def _both(T_cam_obj: np.ndarray, dtype: torch.dtype) -> tuple[np.ndarray, np.ndarray]:
    """(M, N) object-only signed distances in metres of every 4th model sample (query) to the other objects'
    full model samples (reference): k-d tree path, torch kernel."""
    p_cam = np.stack([m.points @ T[:3, :3].T + T[:3, 3] for m, T in zip(MODELS, T_cam_obj)])
    n_cam = np.stack([m.normals @ T[:3, :3].T for m, T in zip(MODELS, T_cam_obj)])
    c_cam = np.stack([T[:3, :3] @ m.centroid + T[:3, 3] for m, T in zip(MODELS, T_cam_obj)])
    f = lambda a: torch.as_tensor(np.asarray(a), dtype=dtype)  # noqa: E731
    q_cam = p_cam[:, ::4]
    ours = scene_surface_distance(f(q_cam), f(p_cam), f(n_cam), None, f(c_cam), f([m.radius for m in MODELS]))
    ref = scene_contacts(q_cam, MODELS, T_cam_obj, None).distance
    return np.minimum(ref, FAR_M), ours.double().numpy()


@pytest.mark.parametrize("scene", sorted(SCENES))
@pytest.mark.parametrize("dtype, atol", [(torch.float32, 5e-4), (torch.float64, 1e-9)])
def test_kd_tree_and_policy_kernel_agree(scene: str, dtype: torch.dtype, atol: float) -> None:
    ref, ours = _both(SCENES[scene], dtype)
    near = np.abs(ref) < FAR_M  # both saturate at FAR_M beyond it
    assert near.sum() > 1000
    np.testing.assert_allclose(np.abs(ours[near]), np.abs(ref[near]), atol=atol)
    assert np.all(ours <= FAR_M + atol) and np.all(ours[~near] >= FAR_M - atol)
    deep = near & (np.abs(ref) > 0.005)
    assert np.array_equal(np.sign(ours[deep]), np.sign(ref[deep]))
    assert np.mean(np.sign(ours[near]) == np.sign(ref[near])) > 0.9
    if scene == "penetrating":
        assert (ref[deep] < 0).sum() > 150  # the test sees many points well inside another object


# --------------------------------------------------------------- the policy kernel against its plain definition
def _reference_kernel(
    query, ref_points, ref_normals, plane, centroids=None, radii=None, far_m=FAR_M, vote_band_m=VOTE_BAND_M
):
    """The policy channel as one plain loop over object pairs, in the plain per-pair arithmetic
    (camera frame, float32, ``|x - y|^2 = |x|^2 + |y|^2 - 2 x.y`` from one matmul; voters within ``vote_band_m``
    of the nearest sample, inside by more than INSIDE_QUORUM of them). Kept here, not next to the kernel: it is
    the reference the faster kernel must reproduce, not a second code path to maintain."""
    M, N, _ = query.shape
    out = torch.full((M, N), float(far_m), dtype=query.dtype)
    if plane is not None:
        out = torch.minimum(out, query @ plane[:3] + plane[3])
    for i in range(M):
        for j in range(M):
            if i == j:
                continue
            if centroids is not None:
                gap = torch.linalg.norm(centroids[i] - centroids[j]) - radii[i] - radii[j]
                if not gap < far_m:
                    continue
                cand = torch.nonzero((query[i] - centroids[j]).norm(dim=-1) < radii[j] + far_m)[:, 0]
            else:
                cand = torch.arange(N)
            if len(cand) == 0:
                continue
            x, y, ny = query[i, cand], ref_points[j], ref_normals[j]
            R = len(y)
            x1 = torch.cat([x, torch.ones_like(x[:, :1])], dim=-1)
            rhs = torch.cat(
                [torch.cat([-2.0 * y, ny], dim=0), torch.cat([(y * y).sum(-1), -(y * ny).sum(-1)])[:, None]], dim=-1
            ).t()  # (4, 2R)
            both = x1 @ rhs
            d2 = both[:, :R] + (x * x).sum(-1, keepdim=True)
            dmin = d2.min(dim=-1).values.clamp(min=0.0).sqrt()
            voter = d2 < ((dmin + vote_band_m) ** 2)[:, None]
            behind = both[:, R:] < 0
            n_vote, n_in = voter.sum(-1).to(query.dtype), (voter & behind).sum(-1).to(query.dtype)
            sd = torch.where(n_in > INSIDE_QUORUM * n_vote, -dmin, dmin).clamp(max=far_m)
            out[i, cand] = torch.minimum(out[i, cand], sd)
    return out


@pytest.fixture(scope="module")
def kernel_calls():
    """Every call of the policy kernel while the shipped policy refines two generated 6-object frames (the frames
    of bench/latency.py): its arguments and its result."""
    import spore_core.agent.observation as observation
    from spore_core.agent.refiner import refine
    from spore_core.synthesis.scene_gen import generate_frames, registry_for

    reg = registry_for("ycbv", 0)
    frames = [f for f in generate_frames(reg, 4, 77, n_objects=(6, 6)) if len(f.object_ids) == 6][:2]
    calls = []
    kernel = observation.scene_surface_distance

    def recording(*args, **kwargs):
        out = kernel(*args, **kwargs)
        calls.append((tuple(a.clone() if torch.is_tensor(a) else a for a in args), out.clone()))
        return out

    observation.scene_surface_distance = recording
    try:
        for f in frames:
            refine(f, reg)
    finally:
        observation.scene_surface_distance = kernel
    assert len(calls) == 10 * len(frames) and len(frames) == 2
    return calls


@pytest.mark.slow
def test_policy_kernel_reproduces_its_plain_definition_on_generated_frames(kernel_calls) -> None:
    """Within 1e-6 m (it is the same arithmetic, so in practice bit for bit) on every step of real rollouts,
    pruned as the refiner calls it and unpruned, with and without the plane, on a subset of the points."""
    n_close = 0
    for args, out in kernel_calls:
        q, rp, rn, plane, c, r = args
        ref = _reference_kernel(q, rp, rn, plane, c, r)
        np.testing.assert_allclose(out.numpy(), ref.numpy(), rtol=0, atol=1e-6)
        n_close += int((ref.abs() < FAR_M).sum())
    assert n_close > 1000  # the frames have many points near the plane and the neighbours
    for args, _ in kernel_calls[::7]:
        q, rp, rn, plane, c, r = args
        for a in [(q, rp, rn, None), (q[:, ::3], rp, rn, plane, c, r), (q[:1], rp[:1], rn[:1], plane, c[:1], r[:1])]:
            np.testing.assert_allclose(
                scene_surface_distance(*a).numpy(), _reference_kernel(*a).numpy(), rtol=0, atol=1e-6
            )
    inside = sum(int((out < -0.002).sum()) for _, out in kernel_calls)
    assert inside > 0  # the vote is exercised (points inside another object or below the plane)
