"""The two surface-distance implementations agree: the k-d tree path of the plausibility classes
(:func:`spore_core.scene.surface_distance.scene_contacts`, float64, exact k = 10 nearest samples) and the batched
torch kernel of the policy's channel (:func:`spore_core.agent.observation.scene_surface_distance`, run here in the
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

from spore_core.agent.observation import FAR_M, scene_surface_distance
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
    "stacked": np.stack([_on_table(0, 0, 0.02, 0.3), _on_table(0, 0, 0.04 + 0.025 + 0.003),
                         _on_table(0.03, 0.075, 0.05)]),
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
