"""BOP / YCB-Video / YAML model loading and BOP export."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections import OrderedDict
from pathlib import Path

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from spore_core.geometry import axis_angle_to_matrix
from spore_core.objects import model_io
from spore_core.objects.model_io import (
    bop_symmetry_transforms,
    load_bop_models,
    load_registry,
    load_ycbv_models,
    mesh_from_points,
    write_bop_models,
)
from spore_core.objects.registry import ObjectRegistry
from spore_core.objects.ycbv_models import YCBV_NAMES, ycbv_registry

REPO = Path(__file__).resolve().parents[1]


def egg_points(n: int = 2500, seed: int = 1) -> tuple[np.ndarray, trimesh.Trimesh]:
    """(n, 3) points (metres, 6 decimals as a points.xyz holds them) evenly on an egg-like closed surface, and
    the surface."""
    blob = trimesh.creation.icosphere(subdivisions=3)
    blob.apply_scale((0.045, 0.035, 0.03))
    pts, _ = trimesh.sample.sample_surface_even(blob, n, seed=seed)
    return np.round(pts, 6), blob


def write_points_only_models(folder: Path, ids: list[int], stride: int = 4) -> Path:
    """A YCB-Video models folder of ``<name>/points.xyz`` only (metres, 6 decimals): every ``stride``-th surface
    sample of the stand-in of each id (:func:`ycbv_registry`). Returns ``folder``."""
    stand_ins = ycbv_registry()
    for i in ids:
        (folder / YCBV_NAMES[i]).mkdir(parents=True)
        np.savetxt(folder / YCBV_NAMES[i] / "points.xyz", stand_ins[i].points[::stride], fmt="%.6f")
    return folder


def match_transforms(a: np.ndarray, b: np.ndarray, atol: float) -> bool:
    """Same sets of (S, 4, 4) transforms, in any order."""
    if len(a) != len(b):
        return False
    d = np.abs(a[:, None] - b[None]).max(axis=(2, 3))
    return bool(np.all(d.min(axis=1) < atol) and np.all(d.min(axis=0) < atol))


# ------------------------------------------------------------------------------------------------------ BOP
def test_bop_write_load_round_trip(tmp_path):
    src = ycbv_registry()
    subset = ObjectRegistry({i: src[i] for i in (1, 2, 5, 13, 14, 16)})  # one object per symmetry class
    write_bop_models(subset, tmp_path)
    info = json.loads((tmp_path / "models_info.json").read_text())
    assert sorted(info) == ["1", "13", "14", "16", "2", "5"]
    assert "symmetries_continuous" in info["1"] and "symmetries_continuous" in info["13"]
    assert "symmetries_discrete" not in info["14"] and len(info["2"]["symmetries_discrete"]) == 3
    assert info["2"]["diameter"] == pytest.approx(src[2].diameter * 1e3)
    # the PLY really is in millimetres
    raw = trimesh.load(tmp_path / "obj_000002.ply", force="mesh")
    np.testing.assert_allclose(raw.extents, src[2].mesh.extents * 1e3, rtol=1e-6)

    back = load_bop_models(tmp_path, units="mm", n_points=512)
    assert list(back) == list(subset)
    for obj_id in subset:
        a, b = subset[obj_id], back[obj_id]
        assert b.symmetry == a.symmetry
        assert len(b.mesh.vertices) == len(a.mesh.vertices)
        dist, _ = cKDTree(b.mesh.vertices).query(a.mesh.vertices)
        assert dist.max() < 1e-6
        assert b.diameter == pytest.approx(a.diameter, abs=1e-6)
        assert match_transforms(a.symmetries, b.symmetries, 1e-6), a.name
        assert np.allclose(b.symmetries[0], np.eye(4))

    only = load_bop_models(tmp_path, ids=[13], n_points=256, symmetry={13: "none"}, names={13: "bowl"})
    assert list(only) == [13] and only[13].name == "bowl" and only[13].symmetry == "none"
    assert len(only[13].symmetries) == 72  # the transforms still come from models_info.json


def _write_bop_folder(folder: Path, mesh_mm: trimesh.Trimesh, info: dict) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    mesh_mm.export(folder / "obj_000003.ply")
    (folder / "models_info.json").write_text(json.dumps({"3": info}))


def test_bop_discrete_symmetry_translation_is_converted_from_mm(tmp_path):
    centre = np.array([10.0, 20.0, 30.0])  # mm, deliberately off the origin
    box = trimesh.creation.box(extents=(40.0, 30.0, 20.0))
    box.apply_translation(centre)
    R = axis_angle_to_matrix(np.array([0.0, 0.0, 1.0]), np.pi)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, centre - R @ centre
    _write_bop_folder(tmp_path, box, {"diameter": 53.85, "symmetries_discrete": [T.reshape(-1).tolist()]})
    model = load_bop_models(tmp_path, n_points=128)[3]
    assert model.symmetry == "none" and len(model.symmetries) == 2
    v = np.asarray(model.mesh.vertices)
    moved = v @ model.symmetries[1][:3, :3].T + model.symmetries[1][:3, 3]
    assert cKDTree(v).query(moved)[0].max() < 1e-9  # metres: vertices map onto vertices


def test_bop_continuous_symmetry_rotates_about_the_offset(tmp_path):
    from spore_core.objects.ycbv_models import _cylinder

    can = _cylinder(30.0, 50.0, (5.0, -7.0, 2.0))  # mm, 72 sections: 5-degree steps map vertices onto vertices
    info = {"diameter": 78.1, "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [5.0, -7.0, 2.0]}]}
    _write_bop_folder(tmp_path, can, info)
    model = load_bop_models(tmp_path, n_points=128)[3]
    assert len(model.symmetries) == 72
    v = np.asarray(model.mesh.vertices)
    tree = cKDTree(v)
    for S in model.symmetries:
        assert tree.query(v @ S[:3, :3].T + S[:3, 3])[0].max() < 1e-8


@given(
    axis=st.tuples(*[st.floats(-1, 1)] * 3).filter(lambda a: np.linalg.norm(a) > 0.1),
    offset=st.tuples(*[st.floats(-100, 100)] * 3),
    step=st.sampled_from([5.0, 10.0, 45.0, 90.0]),
)
@settings(max_examples=40, deadline=None)
def test_bop_continuous_transforms_are_rigid_and_fix_the_axis(axis, offset, step):
    Ts = bop_symmetry_transforms(
        {"symmetries_continuous": [{"axis": list(axis), "offset": list(offset)}]}, scale=1e-3, step_deg=step
    )
    assert len(Ts) == round(360 / step)
    assert np.allclose(Ts[0], np.eye(4))
    R = Ts[:, :3, :3]
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-9)
    a = np.asarray(axis) / np.linalg.norm(axis)
    on_axis = np.asarray(offset) * 1e-3 + 0.05 * a  # any point on the axis line stays put
    moved = np.einsum("sij,j->si", R, on_axis) + Ts[:, :3, 3]
    np.testing.assert_allclose(moved, np.broadcast_to(on_axis, moved.shape), atol=1e-9)


def test_bop_bad_inputs(tmp_path):
    with pytest.raises(ValueError, match="no models_info.json"):
        load_bop_models(tmp_path)
    _write_bop_folder(tmp_path, trimesh.creation.box(extents=(1.0, 1.0, 1.0)), {"diameter": 1.7})
    with pytest.raises(ValueError, match="units must be one of"):
        load_bop_models(tmp_path, units="cm")
    with pytest.raises(ValueError, match="object id 4 is not listed"):
        load_bop_models(tmp_path, ids=[4])
    (tmp_path / "obj_000003.ply").unlink()
    with pytest.raises(ValueError, match="obj_000003.ply does not exist"):
        load_bop_models(tmp_path)


# -------------------------------------------------------------------------------------------------- YCB-Video
def test_ycbv_loader_textured_obj_and_points_only(tmp_path):
    box = trimesh.creation.box(extents=(0.16, 0.06, 0.21))
    # a textured OBJ whose every triangle corner has its own UV (seams everywhere): must still load as a volume
    lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in box.vertices]
    lines += [f"vt {u:.4f} {u * 0.5:.4f}" for u in np.linspace(0.0, 1.0, 36)]
    lines += [
        "f " + " ".join(f"{v + 1}/{3 * k + c + 1}" for c, v in enumerate(face)) for k, face in enumerate(box.faces)
    ]
    (tmp_path / "003_cracker_box").mkdir()
    (tmp_path / "003_cracker_box" / "textured.obj").write_text("\n".join(lines) + "\n")
    # an egg-like closed surface known only through a point sample (metres), as points.xyz
    pts, blob = egg_points()
    (tmp_path / "011_banana").mkdir()
    np.savetxt(tmp_path / "011_banana" / "points.xyz", pts, fmt="%.6f")
    (tmp_path / "not_an_object").mkdir()

    reg = load_ycbv_models(tmp_path)
    assert list(reg) == [2, 10]
    cracker, banana = reg[2], reg[10]
    assert cracker.name == "003_cracker_box" and cracker.symmetry == "box" and len(cracker.symmetries) == 4
    np.testing.assert_allclose(cracker.mesh.extents, (0.16, 0.06, 0.21), atol=1e-6)
    assert cracker.mesh.is_volume and len(cracker.mesh.vertices) == 8
    assert banana.name == "011_banana" and banana.symmetry == "none"
    np.testing.assert_allclose(banana.mesh.extents, blob.extents, atol=0.003)
    assert (np.abs(blob.nearest.signed_distance(banana.points))).max() < 0.002  # surface close to the truth
    assert banana.mesh.is_volume

    only = load_ycbv_models(tmp_path, names={2: "003_cracker_box"})
    assert list(only) == [2]
    with pytest.raises(ValueError, match="neither textured.obj nor points.xyz"):
        load_ycbv_models(tmp_path, names={1: "not_an_object"})
    with pytest.raises(ValueError, match="no YCB-Video object folders"):
        load_ycbv_models(tmp_path / "not_an_object")


@pytest.mark.parametrize("shape", [(10, 3), (100, 2), (100,)])
def test_mesh_from_points_rejects_bad_shapes(shape):
    with pytest.raises(ValueError, match="points"):
        mesh_from_points(np.zeros(shape))


#: meshes points.npy in a fresh process and saves its vertices and faces (argv: points.npy, out.npz, Open3D threads)
MESH_IN_A_PROCESS = """
import sys
import numpy as np
import open3d as o3d
from spore_core.objects.model_io import mesh_from_points
if int(sys.argv[3]):
    o3d.utility.set_max_threads(int(sys.argv[3]))
mesh = mesh_from_points(np.load(sys.argv[1]))
np.savez(sys.argv[2], vertices=mesh.vertices, faces=mesh.faces)
"""


@pytest.mark.slow
def test_mesh_from_points_is_byte_identical_in_other_processes_and_thread_settings(tmp_path):
    pts, blob = egg_points(1500, seed=4)
    np.save(tmp_path / "points.npy", pts)
    meshes = []
    for k, (omp, hash_seed, o3d_threads) in enumerate([("1", "1", 1), ("2", "987", 0)]):
        env = dict(os.environ, OMP_NUM_THREADS=omp, MKL_NUM_THREADS=omp, PYTHONHASHSEED=hash_seed)
        out = tmp_path / f"mesh{k}.npz"
        done = subprocess.run(
            [sys.executable, "-c", MESH_IN_A_PROCESS, str(tmp_path / "points.npy"), str(out), str(o3d_threads)],
            cwd=REPO,
            env=env,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert done.returncode == 0, done.stderr[-2000:]
        meshes.append(np.load(out))
    a, b = meshes
    assert len(a["faces"]) > 1000 and np.abs(blob.nearest.signed_distance(a["vertices"])).max() < 0.003
    for key in ("vertices", "faces"):
        assert a[key].dtype == b[key].dtype and a[key].shape == b[key].shape, key
        assert a[key].tobytes() == b[key].tobytes(), f"{key} differ between two processes"


@pytest.mark.slow
def test_meshes_from_points_are_cached_by_content(tmp_path, monkeypatch):
    calls = []
    poisson = model_io._poisson_mesh

    def counted(points, depth):
        calls.append(len(points))
        return poisson(points, depth)

    monkeypatch.setattr(model_io, "_POINT_MESHES", OrderedDict())
    monkeypatch.setattr(model_io, "_poisson_mesh", counted)
    pts, _ = egg_points(800, seed=2)
    first = mesh_from_points(pts)
    assert mesh_from_points(pts.copy()) is first and len(calls) == 1  # equal points, another array: no meshing
    other = mesh_from_points(pts[:-1])
    assert other is not first and len(calls) == 2
    assert mesh_from_points(pts, poisson_depth=6) is not first and len(calls) == 3

    write_points_only_models(tmp_path, [1, 21])
    reg = load_ycbv_models(tmp_path)
    assert len(calls) == 5
    again = load_ycbv_models(tmp_path)
    assert len(calls) == 5 and all(again[i].mesh is reg[i].mesh for i in (1, 21))

    monkeypatch.setattr(model_io, "MAX_CACHED_POINT_MESHES", 1)  # the oldest is dropped, then made again
    mesh_from_points(pts[:-2])
    assert len(model_io._POINT_MESHES) == 1 and len(calls) == 6
    remade = mesh_from_points(pts)
    assert remade is not first and len(calls) == 7
    assert remade.vertices.tobytes() == first.vertices.tobytes() and remade.faces.tobytes() == first.faces.tobytes()


# ------------------------------------------------------------------------------------------------------ YAML
def test_example_yaml_loads():
    reg = load_registry(str(REPO / "config" / "objects_example.yaml"))
    assert list(reg) == [1, 2]
    box, can = reg[1], reg[2]
    assert box.symmetry == "box" and can.symmetry == "cylinder"
    np.testing.assert_allclose(box.mesh.extents, (0.06, 0.04, 0.025), atol=1e-9)  # given in mm
    np.testing.assert_allclose(can.mesh.extents, (0.06, 0.06, 0.08), atol=1e-6)  # given in m


def test_load_registry_specs(tmp_path):
    assert load_registry("ycbv") is ycbv_registry()
    write_bop_models(ObjectRegistry({21: ycbv_registry()[21]}), tmp_path / "bop")
    bop = load_registry(str(tmp_path / "bop"), n_points=128)
    assert list(bop) == [21] and bop[21].symmetry == "cuboid"
    with pytest.raises(ValueError, match="expected 'ycbv'"):
        load_registry("linemod")
    with pytest.raises(ValueError, match="does not exist"):
        load_registry(str(tmp_path / "missing.yaml"))


def _yaml_case(tmp_path: Path, entries: str) -> Path:
    (tmp_path / "meshes").mkdir(exist_ok=True)
    trimesh.creation.box(extents=(30.0, 20.0, 10.0)).export(tmp_path / "meshes" / "box.stl")
    path = tmp_path / "objects.yaml"
    path.write_text(entries)
    return path


GOOD = "  - {id: 1, name: a, mesh: meshes/box.stl, units: mm}\n"


@pytest.mark.parametrize(
    "entries,message",
    [
        (
            GOOD + "  - {id: 2, name: b, mesh: meshes/nope.ply, units: mm}\n",
            r"objects\[1\] \(id 2\): mesh file .*nope.ply does not exist",
        ),
        (GOOD + "  - {id: 1, name: b, mesh: meshes/box.stl, units: mm}\n", r"objects\[1\] \(id 1\): duplicate id 1"),
        (
            GOOD + "  - {id: 2, name: b, mesh: meshes/box.stl, units: mm, symmetry: sphere}\n",
            r"objects\[1\] \(id 2\): unknown symmetry 'sphere'",
        ),
        (GOOD + "  - {id: 2, name: b, mesh: meshes/box.stl}\n", r"objects\[1\]: missing required key\(s\) \['units'\]"),
        (
            GOOD + "  - {id: 2, name: b, mesh: meshes/box.stl, units: cm}\n",
            r"objects\[1\] \(id 2\): units must be one of",
        ),
        (
            GOOD + "  - {id: 0, name: b, mesh: meshes/box.stl, units: m}\n",
            r"objects\[1\]: id must be a positive integer",
        ),
        (GOOD + "  - {id: 2, name: b, mesh: meshes/box.stl, units: m, colour: red}\n", r"objects\[1\]: unknown key"),
        (GOOD + "  - just a string\n", r"objects\[1\]: expected a mapping"),
    ],
)
def test_yaml_bad_entries_name_file_and_entry(tmp_path, entries, message):
    path = _yaml_case(tmp_path, "objects:\n" + entries)
    with pytest.raises(ValueError, match=message) as err:
        load_registry(str(path))
    assert str(path) in str(err.value)


@pytest.mark.parametrize("text", ["objects: []\n", "things:\n  - 1\n", "objects: [unclosed\n"])
def test_yaml_bad_documents(tmp_path, text):
    path = _yaml_case(tmp_path, text)
    with pytest.raises(ValueError, match="objects|invalid YAML") as err:
        load_registry(str(path))
    assert str(path) in str(err.value)


def test_yaml_mesh_paths_are_relative_to_the_file(tmp_path):
    path = _yaml_case(tmp_path, "objects:\n" + GOOD.replace("}", ", symmetry: box}"))
    model = load_registry(str(path), n_points=128)[1]
    np.testing.assert_allclose(model.mesh.extents, (0.03, 0.02, 0.01), atol=1e-9)
    assert model.symmetry == "box" and len(model.symmetries) == 4
    unreadable = tmp_path / "meshes" / "junk.ply"
    unreadable.write_text("not a mesh")
    path.write_text("objects:\n  - {id: 1, name: a, mesh: meshes/junk.ply, units: m}\n")
    with pytest.raises(ValueError, match=r"objects\[0\] \(id 1\)"):
        load_registry(str(path))
