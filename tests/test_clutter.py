"""Clutter: objects without an initial pose stay in the frame. A generated scene with one object turned into
clutter keeps it out of the table-plane fit and out of the refined objects, and its observed depth is an obstacle
of the others' plausibility; the ROS contract takes clutter labels without poses; eval counts it unscored."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from spore_core.frame import CLUTTER_LABEL_BASE, Frame, clutter_labels, is_clutter, label_ids
from spore_core.scene.plane import fit_plane, plane_basis, plane_from_param

SUNK, CLUTTER, OTHER = 6, 16, 3  # tuna can, wood block, sugar box (YCB-V stand-ins)


@pytest.fixture(scope="module")
def frame(registry) -> Frame:
    """A settled scene of three objects (every one plausible at its ground truth), its initial poses perturbed."""
    from spore_core.synthesis.scene_gen import generate_frames

    (f,) = generate_frames(registry, 1, 3, n_objects=(3, 3), object_ids=[SUNK, CLUTTER, OTHER])
    return f


def as_background(frame: Frame, obj_id: int) -> Frame:
    """``frame`` without object ``obj_id``, its pixels made background (what a dropped detection did)."""
    out = frame.subset(frame.object_ids != obj_id)
    out.labels = np.where(frame.labels == obj_id, 0, frame.labels)
    return out


def true_plane(frame: Frame):
    p = frame.meta["plane_cam"]
    return plane_from_param(p[:3], p[3])


def test_clutter_labels_are_neither_object_ids_nor_background(frame: Frame, registry) -> None:
    from spore_core.objects.registry import ObjectRegistry, make_object_model

    cl = frame.with_clutter([CLUTTER])
    assert cl.object_ids.tolist() == [i for i in frame.object_ids.tolist() if i != CLUTTER]
    assert len(cl.init_poses) == len(cl.gt_poses) == len(cl.visib_fract) == len(frame.object_ids) - 1
    assert cl.clutter_ids.tolist() == [CLUTTER] and frame.clutter_ids.tolist() == []
    assert label_ids(cl.labels).tolist() == cl.object_ids.tolist()
    np.testing.assert_array_equal(cl.labels != 0, frame.labels != 0)  # not one pixel became background
    np.testing.assert_array_equal(is_clutter(cl.labels), frame.labels == CLUTTER)
    np.testing.assert_array_equal(
        cl.valid_pixel_counts(), frame.subset(frame.object_ids != CLUTTER).valid_pixel_counts()
    )
    # a narrow label image widens to hold the clutter range; ids in that range are no object's
    assert clutter_labels(np.array([[1, 2]], np.uint8), [2]).tolist() == [[1, CLUTTER_LABEL_BASE + 2]]
    with pytest.raises(ValueError, match="clutter object ids"):
        clutter_labels(frame.labels, [CLUTTER_LABEL_BASE])
    with pytest.raises(ValueError, match="is not below 32768"):
        ObjectRegistry().add(make_object_model(CLUTTER_LABEL_BASE + 1, "x", registry[SUNK].mesh, "none"))


def test_plane_fit_leaves_clutter_out_where_background_takes_it_in(frame: Frame) -> None:
    cl, bg = frame.with_clutter([CLUTTER]), as_background(frame, CLUTTER)
    labelled = fit_plane(frame.depth, frame.K, frame.labels, seed=0)
    clutter = fit_plane(cl.depth, cl.K, cl.labels, seed=0)
    background = fit_plane(bg.depth, bg.K, bg.labels, seed=0)
    # the clutter's pixels are not table candidates: the same fit as with the object labelled, bit for bit
    np.testing.assert_array_equal(clutter.plane, labelled.plane)
    assert (clutter.inliers, clutter.residual_m) == (labelled.inliers, labelled.residual_m) and clutter.ok
    true = true_plane(frame)
    assert np.degrees(np.arccos(min(1.0, clutter.normal @ true.normal))) < 1.0
    # as background the same pixels enter the RANSAC sample: another fit, from points of which a share stands
    # well off the table (the block's faces)
    assert not np.array_equal(background.plane, clutter.plane)
    block = frame.points_of(CLUTTER)
    assert np.mean(np.abs(true.height(block)) > 0.01) > 0.5


def test_refine_frame_refines_every_object_but_the_clutter(frame: Frame, registry) -> None:
    from spore_core.refine.backends import make_backend
    from spore_core.refine.frame_refine import refine_frame

    cl = frame.with_clutter([CLUTTER])
    icp = make_backend("icp", registry)
    res = refine_frame(cl, icp, registry)
    assert res.frame.object_ids.tolist() == cl.object_ids.tolist() and len(cl.object_ids) == 2
    assert res.result.poses.shape == (2, 4, 4) and res.flags == ["", ""] and res.result.refined_mask.all()
    assert [p.obj_id for p in res.result.plausibility] == cl.object_ids.tolist()
    assert res.result.plane is not None
    full = refine_frame(frame, make_backend("init", registry), registry)
    np.testing.assert_array_equal(res.result.plane, full.result.plane)  # the table found without its pixels


def _placed_on(frame: Frame, registry, obj_id: int, clutter_id: int, clearance_m: float) -> np.ndarray:
    """(M, 4, 4) ground-truth poses of ``frame`` with ``obj_id`` moved over the top of ``clutter_id`` (centred on
    it along the table), its lowest point ``clearance_m`` above that top (negative: sunk into it)."""
    plane, basis = true_plane(frame), plane_basis(true_plane(frame).plane)
    top = frame.points_of(clutter_id)
    h = plane.height(top)
    centre = top[h > h.max() - 0.005].mean(axis=0)
    i = frame.object_ids.tolist().index(obj_id)
    m, T = registry[obj_id], frame.gt_poses[i].copy()
    pts = m.points @ T[:3, :3].T + T[:3, 3]
    com = T[:3, :3] @ m.centroid + T[:3, 3]
    T[:3, 3] += basis.T @ (basis @ (centre - com)) + plane.normal * (h.max() + clearance_m - plane.height(pts).min())
    poses = frame.gt_poses.copy()
    poses[i] = T
    return poses


@pytest.mark.parametrize(
    "clearance_m, with_clutter, alone", [(-0.015, "intersecting", "floating"), (0.003, "plausible", "floating")]
)
def test_clutter_is_an_obstacle_that_can_be_pierced_or_rest_on(
    frame: Frame, registry, clearance_m: float, with_clutter: str, alone: str
) -> None:
    """The tuna can pushed 1.5 cm into the wood block's top intersects the block's observed points, and 3 mm
    above it rests on them; with the block's pixels as background both float (nothing is there)."""
    from spore_core.assessment.plausibility import evaluate_frame
    from spore_core.refine.backends import make_backend
    from spore_core.refine.frame_refine import refine_frame

    poses = _placed_on(frame, registry, SUNK, CLUTTER, clearance_m)
    keep = frame.object_ids != CLUTTER
    cl = frame.with_clutter([CLUTTER]).with_poses(poses[keep])
    bg = as_background(frame, CLUTTER).with_poses(poses[keep])
    i = cl.object_ids.tolist().index(SUNK)
    judged = evaluate_frame(cl, registry, cl.init_poses, plane=true_plane(frame))[i]
    assert judged.status == with_clutter
    assert evaluate_frame(bg, registry, bg.init_poses, plane=true_plane(frame))[i].status == alone
    if with_clutter == "plausible":
        assert judged.n_supported > 50 and judged.support_margin_m > 0.01  # carried by the block's top
    else:
        assert judged.n_intersecting > 10 and 0.01 < judged.penetration_m <= 0.015
    # the node's path: the moved pose as the initial one, passed through and judged with the block as clutter
    res = refine_frame(cl, make_backend("init", registry), registry)
    assert res.result.plausibility[i].status == with_clutter


def test_ground_truth_next_to_clutter_is_not_judged_intersecting(registry) -> None:
    """Settled scenes, each object in turn made clutter: the others' true poses touch its observed surface from
    every side (beside, behind, under, on it) and none of them is judged intersecting."""
    from spore_core.assessment.plausibility import evaluate_frame
    from spore_core.synthesis.scene_gen import generate_frames

    n = 0
    for f in generate_frames(registry, 3, 21, n_objects=(4, 5)):
        plane = true_plane(f)
        full = {o.obj_id: o.status for o in evaluate_frame(f, registry, f.gt_poses, plane=plane)}
        for c in f.object_ids.tolist():
            cl = f.with_clutter([c])
            for o in evaluate_frame(cl, registry, cl.gt_poses, plane=plane):
                assert o.status != "intersecting" or full[o.obj_id] == "intersecting", (c, o)
                n += 1
    assert n >= 30


def test_ros_masks_carry_clutter_without_poses(frame: Frame) -> None:
    from msg_bridge.frame import detection_from_messages, frame_from_messages
    from msg_bridge.poses import matrices_to_pose_array
    from msg_bridge.types import rosbags_types
    from spore_core.refiner_api import FrameError
    from spore_ros.tools.bag_writer import frame_messages

    types = rosbags_types()
    cl = frame.with_clutter([CLUTTER])
    bf = frame_messages(types, cl)
    decoded = frame_from_messages(bf.depth, bf.camera_info, bf.masks, bf.initial_poses)
    assert decoded.object_ids.tolist() == cl.object_ids.tolist() and decoded.clutter_ids.tolist() == [CLUTTER]
    np.testing.assert_array_equal(decoded.labels, cl.labels)
    assert detection_from_messages(bf.masks, bf.initial_poses)[2].tolist() == cl.object_ids.tolist()
    # a pose for the clutter too is one pose too many
    too_many = matrices_to_pose_array(types, frame.init_poses, bf.initial_poses.header)
    with pytest.raises(FrameError) as err:
        frame_from_messages(bf.depth, bf.camera_info, bf.masks, too_many)
    assert err.value.reason == "pose_count_mismatch"


def test_eval_scores_the_refined_objects_and_counts_the_clutter(frame: Frame, registry, tmp_path: Path) -> None:
    from spore_ros.tools.bag_writer import write_frames
    from spore_ros.tools.eval_report import format_table, report
    from spore_ros.tools.evaluation import evaluate_bags

    cl = frame.with_clutter([CLUTTER])
    write_frames(tmp_path / "clutter.mcap", [cl], dataset="test", scene="s", init_source="test")
    rep = report(evaluate_bags([tmp_path / "clutter.mcap"], registry, "init"), registry)
    init = rep["methods"]["init"]
    assert rep["frames"] == 1 and not init["rejected"] and rep["objects_without_init"] == 1
    assert init["objects_with_gt"] == len(cl.object_ids)  # the clutter is no refinement failure: not scored
    assert "1 objects without initial pose (not scored)" in format_table(rep)
