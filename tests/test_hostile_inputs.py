"""Hostile dataset, model and weights files (spore_core.bounded_io and the readers using it): PNGs whose header
declares 30000 x 30000 pixels, .mat files with large variables, JSON nested 200000 deep, BOP files that disagree,
points.xyz rows of NaN / inf / 1e300 or identical points, a non-finite factor_depth, weights sidecars declaring
huge layers and NaN weights. Each gives one line naming the file and the reason (a skipped frame with
``--skip-bad``), never a crash, a MemoryError or a silent loss; every file is generated here, small on disk.
"""

from __future__ import annotations

import json
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
import scipy.io
from test_hostile_files import RSS_LIMIT, run_bounded

from spore_core.bounded_io import MAX_IMAGE_PIXELS, MAX_JSON_DEPTH, png_header, read_json, read_png
from spore_core.datasets.bop_io import BopFormatError, read_bop_scene, write_bop_scene
from spore_core.datasets.ycbv_io import (
    DEPTH_SUFFIX,
    LABEL_SUFFIX,
    META_SUFFIX,
    YcbvFormatError,
    read_ycbv_frame,
    read_ycbv_meta,
    write_posecnn_result,
    write_ycbv_frame,
)
from spore_core.frame import Frame
from spore_core.geometry import make_pose

REPO = Path(__file__).resolve().parents[1]


def _frame(obj_id: int = 1, size: tuple[int, int] = (64, 48)) -> Frame:
    """A small frame: flat depth at 0.8 m, one object's square in the labels, its pose 0.8 m ahead."""
    w, h = size
    labels = np.zeros((h, w), np.int64)
    labels[10:30, 20:40] = obj_id
    T = make_pose(np.eye(3), np.array([0.0, 0.0, 0.8]))[None]
    K = np.array([[60.0, 0, w / 2], [0, 60.0, h / 2], [0, 0, 1]])
    return Frame(
        depth=np.full((h, w), 0.8, np.float32), K=K, labels=labels, object_ids=np.array([obj_id]),
        init_poses=T.copy(), gt_poses=T,
    )  # fmt: skip


def _chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))


def _png_bomb(path: Path, width: int, height: int, bits: int = 16) -> Path:
    """A grey PNG of zeros declaring ``width`` x ``height``, small on disk: one block of rows compressed once with a
    full flush (so that its deflate output repeats exactly), repeated for every block."""
    rows = 100
    block = (b"\0" * (1 + width * bits // 8)) * rows
    c = zlib.compressobj(9)
    first = c.compress(block) + c.flush(zlib.Z_FULL_FLUSH)
    again = c.compress(block) + c.flush(zlib.Z_FULL_FLUSH)
    data = first + again * (height // rows - 1) + c.flush()
    ihdr = struct.pack(">IIBBBBB", width, height, bits, 0, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", data) + _chunk(b"IEND", b""))
    return path


def _ycbv_data(root: Path, n: int = 2) -> tuple[Path, Path, list]:
    """data/0001/00000{1..n} and their PoseCNN results (the ground truth)."""
    refs = []
    for k in range(1, n + 1):
        f = _frame()
        refs.append(write_ycbv_frame(root / "data" / "0001", f"{k:06d}", f))
        write_posecnn_result(root / "posecnn" / "0001" / f"{k:06d}.mat", f.object_ids, f.gt_poses)
    return root / "data", root / "posecnn", refs


def _spore(args: list[str], tmp_path: Path) -> tuple[int, str, int]:
    return run_bounded(["-m", "spore_ros.tools.cli", *args], tmp_path / "child.log", timeout_s=60.0)


# ---------------------------------------------------------------------------------------------------- images
def test_png_size_is_read_from_its_header_and_checked_before_decoding(tmp_path):
    bomb = _png_bomb(tmp_path / "bomb.png", 30000, 30000)
    assert bomb.stat().st_size < 3 << 20 and png_header(bomb, ValueError) == (30000, 30000, 16, 0)
    with pytest.raises(YcbvFormatError, match=rf"bomb\.png: depth image of 30000 x 30000 pixels, .*{MAX_IMAGE_PIXELS}"):
        read_png(bomb, "depth", YcbvFormatError)
    rgb = tmp_path / "rgb.png"
    cv2.imwrite(str(rgb), np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(BopFormatError, match=r"rgb\.png: label PNG must be one-channel grey .* RGB of 8 bits"):
        read_png(rgb, "label", BopFormatError)
    not_png = tmp_path / "x.png"
    cv2.imwrite(str(tmp_path / "x.tiff"), np.zeros((4, 4), np.uint16))
    not_png.write_bytes((tmp_path / "x.tiff").read_bytes())
    with pytest.raises(ValueError, match=r"x\.png: not a PNG file"):
        read_png(not_png, "depth", ValueError)
    label = tmp_path / "label.png"
    cv2.imwrite(str(label), np.full((3, 5), 7, np.uint8))
    assert read_png(label, "label", ValueError).dtype == np.uint8  # decoded in its own dtype


def test_ycbv_frame_with_a_png_bomb_pair_is_skipped_by_convert_within_the_memory_bound(tmp_path, capsys):
    data, posecnn, refs = _ycbv_data(tmp_path)
    for suffix, bits in ((DEPTH_SUFFIX, 16), (LABEL_SUFFIX, 8)):
        _png_bomb(refs[0].path(suffix), 30000, 30000, bits)
    before = {p: p.read_bytes() for p in data.rglob("*") if p.is_file()}
    out = tmp_path / "out"
    args = ["convert", "ycbv", str(data), "--out", str(out), "--posecnn", str(posecnn), "--no-progress"]
    rc, text, peak = _spore([*args, "--skip-bad"], tmp_path)
    assert rc == 0 and peak < RSS_LIMIT, text[-2000:]
    assert "1 frames in 1 bag(s) (0 already done), 1 skipped" in text, text[-2000:]
    assert f"skipped: {refs[0].path(DEPTH_SUFFIX)}: depth image of 30000 x 30000 pixels" in text
    from spore_ros.tools.cli import main

    assert main([*args[:4], str(tmp_path / "out2"), *args[5:]]) == 1  # the bound is the child's above
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith(f"spore convert: {refs[0].path(DEPTH_SUFFIX)}: depth image of 30000 x 30000"), err
    assert {p: p.read_bytes() for p in data.rglob("*") if p.is_file()} == before  # the input unchanged
    assert sorted(p.name for p in out.iterdir()) == ["0001.mcap", "manifest.json"]


# ------------------------------------------------------------------------------------------------------ .mat
def test_meta_mat_reads_only_its_variables_and_refuses_large_ones(tmp_path):
    (ref,) = _ycbv_data(tmp_path, 1)[2]
    meta = ref.path(META_SUFFIX)
    m = {k: v for k, v in scipy.io.loadmat(str(meta)).items() if not k.startswith("__")}
    scipy.io.savemat(str(meta), {**m, "vertmap": np.zeros((2000, 1000, 50), np.uint8)}, do_compression=True)
    assert meta.stat().st_size < 1 << 20
    code = (
        "import resource, sys; from spore_core.datasets.ycbv_io import read_ycbv_meta; "
        "r = lambda: resource.getrusage(resource.RUSAGE_SELF).ru_maxrss; a = r(); "
        f"m = read_ycbv_meta({str(meta)!r}); print(m.ids.tolist(), (r() - a) // 1024)"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60)
    ids, grown_mib = out.stdout.split("]")
    assert ids == "[1" and int(grown_mib) < 40, out.stdout + out.stderr  # the 100 MB vertmap is never inflated
    m["poses"] = np.zeros((3, 4, 200_000))
    scipy.io.savemat(str(meta), m, do_compression=True)
    with pytest.raises(YcbvFormatError, match=r"meta\.mat: 'poses' holds 2400000 values \(3, 4, 200000\), more"):
        read_ycbv_meta(meta)
    m["poses"] = np.array([["a"]], dtype=object)
    scipy.io.savemat(str(meta), m)
    with pytest.raises(YcbvFormatError, match=r"meta\.mat: 'poses' is a MATLAB cell, not a numeric array"):
        read_ycbv_meta(meta)


@pytest.mark.parametrize("factor", [np.inf, np.nan, 0.0, -1.0, 1e-300])
def test_factor_depth_must_be_finite_and_positive(tmp_path, factor):
    (ref,) = _ycbv_data(tmp_path, 1)[2]
    m = {k: v for k, v in scipy.io.loadmat(str(ref.path(META_SUFFIX))).items() if not k.startswith("__")}
    m["factor_depth"] = np.array([[factor]])
    scipy.io.savemat(str(ref.path(META_SUFFIX)), m)
    with pytest.raises(YcbvFormatError, match=r"-meta\.mat: factor_depth must be one finite positive number"):
        read_ycbv_frame(ref)


# ------------------------------------------------------------------------------------------------------ JSON
def test_json_reader_limits(tmp_path):
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 200_000 + "]" * 200_000)
    with pytest.raises(ValueError, match=rf"deep\.json: JSON nested 200000 levels deep, .*limit of {MAX_JSON_DEPTH}"):
        read_json(deep)
    tricky = tmp_path / "strings.json"  # brackets inside strings are no nesting
    tricky.write_text(json.dumps({"a": "[" * 1000, "b": ['x\\"[[', {"c": []}]}))
    assert read_json(tricky)["b"][1] == {"c": []}
    big = tmp_path / "big.json"
    big.write_text("[" + "0," * 600 + "0]")
    with pytest.raises(BopFormatError, match=r"big\.json: JSON file larger than the limit of 1000 bytes"):
        read_json(big, BopFormatError, max_bytes=1000)
    bad = tmp_path / "bad.json"
    bad.write_text('{"a": ')
    with pytest.raises(ValueError, match=r"bad\.json is not valid JSON"):
        read_json(bad)


def _bop_scene(root: Path, n: int = 2) -> Path:
    scene = root / "000001"
    write_bop_scene(scene, [_frame(), _frame()][:n])
    return scene


def test_bop_scene_files_must_agree(tmp_path):
    scene = _bop_scene(tmp_path)
    info_path, gt_path = scene / "scene_gt_info.json", scene / "scene_gt.json"
    info = json.loads(info_path.read_text())
    info["1"] = []
    info_path.write_text(json.dumps(info))
    assert len(read_bop_scene(scene, im_ids=[0])) == 1
    with pytest.raises(BopFormatError, match=r"scene_gt_info\.json image 1: 0 entries, scene_gt\.json has 1 inst"):
        read_bop_scene(scene)
    del info["1"]
    info_path.write_text(json.dumps(info))
    with pytest.raises(BopFormatError, match=r"scene_gt_info\.json image 1: no entry"):
        read_bop_scene(scene)
    gt = json.loads(gt_path.read_text())
    del gt["1"]
    gt_path.write_text(json.dumps(gt))
    with pytest.raises(BopFormatError, match=r"scene_gt\.json has no image 1 \(scene_camera\.json lists it\)"):
        read_bop_scene(scene)
    gt_path.write_text(json.dumps({"0": [{"obj_id": "one"}], "1": []}))
    with pytest.raises(BopFormatError, match=r"scene_gt\.json image 0 instance 0: needs a positive integer obj_id"):
        read_bop_scene(scene, im_ids=[0])
    gt_path.write_text(json.dumps([1, 2]))
    with pytest.raises(BopFormatError, match=r"scene_gt\.json: expected a JSON object keyed by image id, got a list"):
        read_bop_scene(scene)


@pytest.mark.parametrize("scale", [float("inf"), float("nan"), 0.0, -0.1, "x", [1.0, 2.0]])
def test_bop_depth_scale_must_be_finite_and_positive(tmp_path, scale):
    scene = _bop_scene(tmp_path, 1)
    cam_path = scene / "scene_camera.json"
    cams = json.loads(cam_path.read_text())
    cams["0"]["depth_scale"] = scale
    cam_path.write_text(json.dumps(cams))  # NaN and Infinity as Python's json writes them
    with pytest.raises(BopFormatError, match=r"scene_camera\.json image 0: depth_scale must be one finite positive"):
        read_bop_scene(scene)


def test_convert_of_a_bop_scene_nested_200000_deep_is_one_line(tmp_path, capsys):
    from spore_ros.tools.cli import main

    scene = _bop_scene(tmp_path, 1)
    for name in ("scene_gt.json", "scene_camera.json"):
        (scene / name).write_text("[" * 200_000 + "]" * 200_000)
        assert main(["convert", "bop", str(scene), "--out", str(tmp_path / "o"), "--no-progress"]) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert f"{scene / name}: JSON nested 200000 levels deep" in err[-1] and len(err) == 1, err


# ---------------------------------------------------------------------------------------------------- models
def _points_folder(root: Path, points: np.ndarray) -> Path:
    from spore_core.objects.ycbv_models import YCBV_NAMES

    folder = root / "models" / YCBV_NAMES[1]
    folder.mkdir(parents=True)
    np.savetxt(folder / "points.xyz", points)
    return root / "models"


def _sphere(n: int = 500) -> np.ndarray:
    p = np.random.default_rng(0).normal(size=(n, 3))
    return 0.05 * p / np.linalg.norm(p, axis=1, keepdims=True)


@pytest.mark.parametrize(
    ("row", "reason"),
    [
        ([np.nan, 0.0, 0.0], r"point 7 has a non-finite coordinate"),
        ([np.inf, 0.0, 0.0], r"point 7 has a non-finite coordinate"),
        ([1e300, 0.0, 0.0], r"point 7 \[1e\+300, 0\.0, 0\.0\] lies beyond 10 m of the origin"),
        (None, r"the points span 0 m, less than 0\.001 m"),
        ("flat", r"the points are coplanar"),
    ],
)
def test_points_xyz_is_checked_before_meshing(tmp_path, row, reason):
    from spore_core.objects.model_io import load_registry

    pts = _sphere()
    if row is None:
        pts = np.full((2000, 3), 0.01)
    elif isinstance(row, str):
        pts[:, 2] = 0.0
    else:
        pts[7] = row
    models = _points_folder(tmp_path, pts)
    with pytest.raises(ValueError, match=rf"002_master_chef_can.*points\.xyz: {reason}"):
        load_registry(models)


def test_points_xyz_with_too_many_points_is_refused_before_meshing(tmp_path, monkeypatch):
    from spore_core.objects import model_io

    monkeypatch.setattr(model_io, "MAX_MODEL_POINTS", 1000)
    models = _points_folder(tmp_path, _sphere(1001))
    with pytest.raises(ValueError, match=r"points\.xyz must hold 20 to 1000 points of x y z, got shape \(1001, 3\)"):
        model_io.load_registry(models)


def test_replay_with_a_nan_points_xyz_exits_2_instead_of_crashing(tmp_path):
    pts = _sphere()
    pts[3] = np.nan
    models = _points_folder(tmp_path, pts)
    bag = REPO / "bags" / "demo.mcap"
    rc, text, _ = _spore(["replay", str(bag), "--out", str(tmp_path / "o.mcap"), "--objects", str(models)], tmp_path)
    assert rc == 2, text[-2000:]  # not -11 (SIGSEGV inside Open3D)
    assert text.strip().splitlines()[-1].startswith(f"spore replay: --objects {models}: ")
    assert "point 3 has a non-finite coordinate" in text and not (tmp_path / "o.mcap").exists()


@pytest.mark.parametrize(
    ("vertex", "reason"), [("1e300 0 0", "lies beyond 10 m"), ("0.0001 0 0", "span 0.0001 m, less than")]
)
def test_mesh_vertices_are_checked(tmp_path, vertex, reason):
    from spore_core.objects.model_io import load_registry

    big = "0.1" if "1e300" in vertex else "0.0001"
    obj = tmp_path / "m.obj"
    obj.write_text(f"v 0 0 0\nv {vertex}\nv 0 {big} 0\nv 0 0 {big}\nf 1 2 3\nf 1 2 4\nf 1 3 4\nf 2 3 4\n")
    reg = tmp_path / "objects.yaml"
    reg.write_text("objects:\n  - {id: 1, name: m, mesh: m.obj, units: m}\n")
    with pytest.raises(ValueError, match=rf"objects\.yaml: objects\[0\] \(id 1\): mesh .*m\.obj: .*{reason}"):
        load_registry(reg)


# --------------------------------------------------------------------------------------------------- weights
def _weights(tmp_path: Path):
    from spore_core.agent.policy import PolicyConfig, SporePolicy, save_weights

    policy = SporePolicy(PolicyConfig(widths=(8, 16), head_hidden=(8,), value_hidden=8))
    path = tmp_path / "w.safetensors"
    save_weights(policy, path)
    return policy, path


def test_weights_sidecar_sizes_are_bounded_before_allocation(tmp_path):
    from spore_core.agent.policy import MAX_POLICY_PARAMETERS, load_policy, parameter_count

    policy, path = _weights(tmp_path)
    assert parameter_count(policy.config) == sum(p.numel() for p in policy.parameters())
    side = Path(str(path) + ".json")
    meta = json.loads(side.read_text())
    for value, reason in (
        ({"widths": [200_000]}, r"policy\.widths must be an integer in \[0, 4096\], got 200000"),
        ({"widths": [4096] * 16}, rf"the network has \d+ parameters, more than the limit {MAX_POLICY_PARAMETERS}"),
        ({"head_hidden": "64"}, r"policy\.head_hidden must be a list"),
        ({"value_hidden": True}, r"policy\.value_hidden must be an integer"),
    ):
        side.write_text(json.dumps({**meta, "policy": {**meta["policy"], **value}}))
        with pytest.raises(ValueError, match=rf"w\.safetensors\.json: {reason}"):
            load_policy(path)
    side.write_text("[" * 100_000)
    with pytest.raises(ValueError, match=r"w\.safetensors\.json: JSON nested 100000 levels"):
        load_policy(path)


def test_weights_must_be_finite_and_of_their_network(tmp_path):
    import torch
    from safetensors.torch import save_file

    from spore_core.agent.policy import load_policy

    policy, path = _weights(tmp_path)
    state = {k: torch.full_like(v, float("nan")) for k, v in policy.state_dict().items()}
    save_file(state, str(path))
    with pytest.raises(ValueError, match=r"w\.safetensors: non-finite weights in \d+ tensor\(s\), first "):
        load_policy(path)
    path.write_bytes(b"\xff" * 64)
    with pytest.raises(ValueError, match=r"w\.safetensors: not the weights of the network of w\.safetensors\.json"):
        load_policy(path)
    save_file({"x": torch.zeros(3)}, str(path))
    with pytest.raises(ValueError, match=r"w\.safetensors: not the weights of the network"):
        load_policy(path)
