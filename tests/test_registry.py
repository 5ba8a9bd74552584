"""The YCB-Video stand-ins and the pybullet random-mesh registry."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import ConvexHull
from scipy.spatial.distance import pdist

from spore_core.geometry import axis_angle_to_matrix, make_pose
from spore_core.objects.random_meshes import (
    DIAMETER_RANGE_M,
    load_random_mesh,
    random_mesh_names,
    random_mesh_registry,
    random_mesh_split,
)
from spore_core.objects.registry import make_object_model
from spore_core.objects.symmetry import YCBV_SYMMETRY, symmetry_rotations
from spore_core.objects.ycbv_models import YCBV_NAMES, ycbv_mesh, ycbv_registry

SEED_NAMES = (
    "1 002_master_chef_can, 2 003_cracker_box, 3 004_sugar_box, 4 005_tomato_soup_can, 5 006_mustard_bottle, "
    "6 007_tuna_fish_can, 7 008_pudding_box, 8 009_gelatin_box, 9 010_potted_meat_can, 10 011_banana, "
    "11 019_pitcher_base, 12 021_bleach_cleanser, 13 024_bowl, 14 025_mug, 15 035_power_drill, "
    "16 036_wood_block, 17 037_scissors, 18 040_large_marker, 19 051_large_clamp, 20 052_extra_large_clamp, "
    "21 061_foam_brick"
)


@pytest.fixture(scope="module")
def reg():
    return ycbv_registry()


def surface_distance(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """(N,) unsigned distance (m) of points to the mesh surface (exact, via open3d's BVH)."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)), o3d.core.Tensor(np.asarray(mesh.faces, np.uint32))
    )
    return scene.compute_distance(o3d.core.Tensor(np.asarray(points, np.float32))).numpy()


def apply(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ T[:3, :3].T + T[:3, 3]


def test_ids_names_classes_match_seed_facts(reg):
    expected = {int(i): n for i, n in (item.split() for item in SEED_NAMES.split(", "))}
    assert expected == YCBV_NAMES
    assert list(reg) == list(range(1, 22))
    for obj_id, model in reg.items():
        assert model.id == obj_id
        assert model.name == expected[obj_id]
        assert model.symmetry == YCBV_SYMMETRY[obj_id]
        assert reg.by_name(model.name) is model


def test_registry_is_cached(reg):
    assert ycbv_registry() is reg
    assert ycbv_registry(4096) is reg
    with pytest.raises(ValueError, match="n_points must be positive"):
        ycbv_registry(0)


def test_every_mesh_is_a_volume_centred_on_its_bounding_box(reg):
    for model in reg.values():
        assert model.mesh.is_volume, model.name
        assert model.mesh.volume > 0, model.name
        merged = model.mesh.copy()
        merged.merge_vertices()  # what loading an exported file does: must not expose touching sheets
        assert merged.is_volume and len(merged.vertices) == len(model.mesh.vertices), model.name
        np.testing.assert_allclose(np.asarray(model.mesh.bounds).mean(axis=0), 0.0, atol=1e-9, err_msg=model.name)
        if model.symmetry in ("box", "cuboid", "cylinder"):  # solid primitives: centre of mass inside
            assert model.mesh.contains(model.centroid[None])[0], model.name


def test_every_symmetry_maps_the_mesh_onto_itself_within_1mm(reg):
    for model in reg.values():
        assert np.allclose(model.symmetries[0], np.eye(4))
        moved = np.concatenate([apply(S, model.points) for S in model.symmetries])
        err = surface_distance(model.mesh, moved).max()
        assert err < 1e-3, f"{model.name}: symmetric copy off the surface by {err * 1e3:.2f} mm"


def test_rotations_outside_the_class_do_not_map_the_mesh_onto_itself(reg):
    """Each shape obeys its class and not a larger one (e.g. boxes have three distinct sides, the mug's handle
    breaks every rotation), so the symmetry test above could fail."""
    candidates = [axis_angle_to_matrix(np.eye(3)[a], np.deg2rad(deg)) for a in range(3) for deg in (90, 180)]
    for model in reg.values():
        group = symmetry_rotations(model.symmetry)
        c = np.asarray(model.mesh.bounds).mean(axis=0)
        for R in candidates:
            if np.any(np.abs(group - R).max(axis=(1, 2)) < 1e-6):
                continue
            T = make_pose(R, c - R @ c)
            err = surface_distance(model.mesh, apply(T, model.points)).max()
            assert err > 3e-3, f"{model.name} ({model.symmetry}) is also symmetric under {np.round(R, 3).tolist()}"


def test_dimensions_are_plausible(reg):
    for model in reg.values():
        ext = np.sort(model.mesh.extents)
        assert 0.05 < ext[-1] < 0.3, (model.name, ext)
        assert ext[0] > 0.01, (model.name, ext)
        hull = model.points[ConvexHull(model.points).vertices]
        assert model.diameter == pytest.approx(pdist(hull).max(), abs=0.01), model.name
        assert model.radius <= model.diameter
    can = reg[1].mesh.extents  # master chef can: about 10 cm wide, 14 cm tall
    assert can[0] == pytest.approx(0.102, abs=0.005) and can[2] == pytest.approx(0.14, abs=0.01)
    for model in reg.values():
        x, y, z = model.mesh.extents
        if model.symmetry in ("cylinder", "rotational", "cuboid"):
            assert x == pytest.approx(y, abs=1e-9), model.name
        if model.symmetry == "box":
            assert min(abs(x - y), abs(y - z), abs(x - z)) > 0.005, model.name


def test_bowl_and_mug_are_open_shells(reg):
    for obj_id in (13, 14):
        mesh = reg[obj_id].mesh
        lo, hi = np.asarray(mesh.bounds)
        inside_cavity = np.array([[0.0, 0.0, lo[2] + 0.75 * (hi[2] - lo[2])]])
        if obj_id == 14:  # the mug's axis is off the bounding-box centre because of its handle
            inside_cavity[0, 0] = lo[0] + 0.04
        assert not mesh.contains(inside_cavity)[0]
        assert mesh.contains(np.array([[inside_cavity[0, 0], 0.0, lo[2] + 0.002]]))[0]  # the floor is solid


def test_diameter_of_a_known_box():
    a, b, c = 0.03, 0.05, 0.12
    model = make_object_model(99, "box", trimesh.creation.box(extents=(a, b, c)), "box")
    assert model.diameter == pytest.approx(np.sqrt(a * a + b * b + c * c), rel=1e-9)


@given(st.integers().filter(lambda i: i not in YCBV_NAMES))
@settings(max_examples=25, deadline=None)
def test_unknown_ycbv_id_is_rejected(obj_id):
    with pytest.raises(ValueError, match="no YCB-Video object"):
        ycbv_mesh(obj_id)


# ----------------------------------------------------------------------------------------- random meshes
def test_random_split_is_disjoint_fixed_and_complete():
    names = random_mesh_names()
    assert len(names) == 1000 and list(names) == sorted(names, key=lambda n: int(n.split("/")[1]))
    train, held = random_mesh_split("train"), random_mesh_split("held_out")
    assert not set(train) & set(held)
    assert set(train) | set(held) == set(names)
    assert len(held) == 100
    assert held[:3] == ["random_urdfs/009", "random_urdfs/019", "random_urdfs/029"]  # every 10th, documented
    assert random_mesh_split("train") == train


def test_random_registry_is_lazy_seeded_and_in_split():
    r = random_mesh_registry("held_out", n=3, seed=7, first_id=200)
    assert r.models == {}  # nothing built yet
    assert list(r) == [200, 201, 202] and len(r) == 3
    names = [r.name_of(i) for i in r]
    assert set(names) <= set(random_mesh_split("held_out"))
    again = random_mesh_registry("held_out", n=3, seed=7, first_id=200)
    assert [again.name_of(i) for i in again] == names
    other = random_mesh_registry("held_out", n=3, seed=8, first_id=200)
    assert [other.name_of(i) for i in other] != names
    model = r[201]
    assert set(r.models) == {201}
    assert model.name == names[1] and model.symmetry == "none" and model.id == 201
    assert model.mesh.is_volume
    assert DIAMETER_RANGE_M[0] - 1e-9 <= model.diameter <= DIAMETER_RANGE_M[1] + 1e-9
    assert len(model.points) == 1024
    np.testing.assert_allclose(np.asarray(model.mesh.bounds).mean(axis=0), 0.0, atol=1e-9)
    assert r.by_name(names[2]).id == 202
    with pytest.raises(KeyError):
        r[203]


def test_random_mesh_scaled_to_requested_diameter():
    mesh = load_random_mesh("random_urdfs/123", 0.1)
    model = make_object_model(1, "random_urdfs/123", mesh, n_points=256)
    assert model.diameter == pytest.approx(0.1, rel=1e-6)


@given(st.sampled_from(["train", "held_out"]), st.integers(min_value=-5, max_value=2000))
@settings(max_examples=30, deadline=None)
def test_random_registry_rejects_bad_n(split, n):
    size = len(random_mesh_split(split))
    if 0 < n <= size:
        assert len(random_mesh_registry(split, n=n)) == n
    else:
        with pytest.raises(ValueError, match="n must be in"):
            random_mesh_registry(split, n=n)


@pytest.mark.parametrize("bad", [dict(split="test"), dict(first_id=0)])
def test_random_registry_rejects_bad_arguments(bad):
    with pytest.raises(ValueError):
        random_mesh_registry(**{"n": 2, **bad})


@pytest.mark.parametrize("name,diameter", [("urdf/1", 0.1), ("random_urdfs/5000", 0.1), ("random_urdfs/001", 0.0)])
def test_load_random_mesh_rejects_bad_input(name, diameter):
    with pytest.raises(ValueError):
        load_random_mesh(name, diameter)
