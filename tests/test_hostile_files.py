"""Hostile or damaged files (decompression bombs, frames that never complete, YAML alias bombs, huge meshes) given
to the real entry points in a child process: a clear error naming the file, and the child's peak RSS below 1 GB.

Each crafted file is small on disk (a few KB to a few MB, or sparse); the child is killed as soon as its RSS passes
the limit, so that a regression fails fast instead of exhausting the machine.
"""

from __future__ import annotations

import functools
import os
import struct
import subprocess
import sys
import time
import zlib
from pathlib import Path

import numpy as np
import psutil
import pytest

REPO = Path(__file__).resolve().parents[1]
DEMO_BAG = REPO / "bags" / "demo.mcap"
RSS_LIMIT = 1 << 30  # bytes: what any input file up to 10 MB may cost the process reading it
_MAGIC = b"\x89MCAP0\r\n"


def run_bounded(args: list[str], log: Path, timeout_s: float = 60.0) -> tuple[int, str, int]:
    """Run ``python args`` from the repository root; kill it once its RSS passes :data:`RSS_LIMIT` (or after
    ``timeout_s``). Returns (exit status, stdout + stderr, peak RSS in bytes from the kernel's rusage)."""
    with open(log, "w+") as out:
        proc = subprocess.Popen([sys.executable, *args], cwd=REPO, stdout=out, stderr=subprocess.STDOUT)
        t0, killed = time.monotonic(), ""
        while True:
            pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
            if pid:
                break
            try:
                rss = psutil.Process(proc.pid).memory_info().rss
            except psutil.NoSuchProcess:
                rss = 0
            if not killed and (rss > RSS_LIMIT or time.monotonic() - t0 > timeout_s):
                killed = f"killed at RSS {rss / 2**20:.0f} MiB after {time.monotonic() - t0:.1f} s"
                proc.kill()
            time.sleep(0.01)  # the RSS sampling period of the bound under test, not a synchronisation
        proc.returncode = os.waitstatus_to_exitcode(status)
        out.seek(0)
        text = out.read()
    peak = usage.ru_maxrss * 1024  # Linux: KiB
    return proc.returncode, (f"[{killed}]\n" if killed else "") + text, peak


def _replay(bag: Path, tmp_path: Path, *extra: str) -> tuple[int, str, int]:
    return run_bounded(
        [
            "-m",
            "spore_ros.tools.cli",
            "replay",
            str(bag),
            "--out",
            str(tmp_path / "out.mcap"),
            "--backend",
            "init",
            *extra,
        ],
        tmp_path / "child.log",
    )


def _assert_bounded(rc: int, text: str, peak: int, path: Path, *phrases: str) -> None:
    assert peak < RSS_LIMIT, f"peak RSS {peak / 2**20:.0f} MiB\n{text[-2000:]}"
    assert rc > 0, text[-2000:]  # an error exit, not a crash by signal
    assert str(path) in text and all(p in text for p in phrases), text[-2000:]
    assert max(len(line) for line in text.splitlines()) < 2000, "an unbounded repr in the error"


# ------------------------------------------------------------------------------------------------- MCAP bombs
def _record(opcode: int, body: bytes) -> bytes:
    return struct.pack("<BQ", opcode, len(body)) + body


def _string(s: str) -> bytes:
    return struct.pack("<I", len(s.encode())) + s.encode()


def _bomb_mcap(path: Path, compression: str, data: bytes, declared: int, crc: int = 0) -> Path:
    """An MCAP whose only chunk holds ``data`` (compressed) declaring ``declared`` bytes uncompressed."""
    header = _record(0x01, _string("ros2") + _string("hostile"))
    chunk = _record(
        0x06, struct.pack("<QQQI", 0, 0, declared, crc) + _string(compression) + struct.pack("<Q", len(data)) + data
    )
    body = _MAGIC + header + chunk
    data_end = _record(0x0F, struct.pack("<I", 0))
    footer = _record(0x02, struct.pack("<QQI", 0, 0, 0))
    path.write_bytes(body + data_end + footer + _MAGIC)
    return path


@functools.lru_cache(maxsize=2)
def _padding_compressed(compression: str, n_mib: int) -> bytes:
    """``n_mib`` MiB of well-formed chunk content (records of an unknown kind, 1 MiB of zeros each, which a reader
    skips) as one zstd or lz4 frame, compressed piecewise (never all in memory); compressed once per module."""
    piece = struct.pack("<BQ", 0x80, (1 << 20) - 9) + bytes((1 << 20) - 9)
    if compression == "zstd":
        import zstandard

        c = zstandard.ZstdCompressor(level=1).compressobj()
        return b"".join([c.compress(piece) for _ in range(n_mib)] + [c.flush()])
    import lz4.frame

    c = lz4.frame.LZ4FrameCompressor()
    return b"".join([c.begin()] + [c.compress(piece) for _ in range(n_mib)] + [c.flush()])


@pytest.mark.slow
def test_zstd_chunk_declaring_1_5_gib_is_refused_before_decompression(tmp_path):
    bag = _bomb_mcap(tmp_path / "zstd_bomb.mcap", "zstd", _padding_compressed("zstd", 1536), 1536 << 20)
    assert bag.stat().st_size < 100_000
    rc, text, peak = _replay(bag, tmp_path)
    _assert_bounded(rc, text, peak, bag, "chunk declares 1610612736 bytes uncompressed", "limit")


@pytest.mark.slow
def test_zstd_chunk_declaring_little_but_expanding_to_1_5_gib_stops_at_what_it_declares(tmp_path):
    bag = _bomb_mcap(tmp_path / "zstd_liar.mcap", "zstd", _padding_compressed("zstd", 1536), 4 << 20)
    rc, text, peak = _replay(bag, tmp_path)
    _assert_bounded(rc, text, peak, bag, "corrupt", "decompresses to more bytes than it declares")


@pytest.mark.slow
def test_lz4_chunk_expanding_to_1_5_gib_stops_at_what_it_declares(tmp_path):
    bag = _bomb_mcap(tmp_path / "lz4_bomb.mcap", "lz4", _padding_compressed("lz4", 1536), 4 << 20)
    assert bag.stat().st_size < 10 << 20
    rc, text, peak = _replay(bag, tmp_path)
    _assert_bounded(rc, text, peak, bag, "corrupt", "decompresses to more bytes than it declares")


def test_message_record_longer_than_the_limit_is_refused_before_it_is_read(tmp_path):
    """A record header claiming 3 GB in a small file: named as damage, nothing allocated."""
    bag = tmp_path / "huge_record.mcap"
    header = _record(0x01, _string("ros2") + _string("hostile"))
    bag.write_bytes(_MAGIC + header + struct.pack("<BQ", 0x05, 3 << 30) + bytes(64))
    rc, text, peak = _replay(bag, tmp_path)
    _assert_bounded(rc, text, peak, bag, "truncated or corrupt")


def test_chunk_that_inflates_to_the_bytes_it_declares_but_other_bytes_fails_its_crc(tmp_path):
    from spore_ros.tools.bag_io import BagError, iter_messages

    raw = _record(0x80, bytes(100))  # an unknown record kind: skipped
    bag = _bomb_mcap(tmp_path / "crc.mcap", "", raw, len(raw), crc=zlib.crc32(raw) ^ 1)
    with pytest.raises(BagError, match=r"crc\.mcap: .*CRC"):
        list(iter_messages(bag))


# ---------------------------------------------------------------------------------------- frames never completing
def _frames_going_back_in_time(path: Path, n: int, size: tuple[int, int] = (320, 240)) -> Path:
    """``n`` frames of (w, h) all-zero depth and mask images (they compress to nothing), stamps decreasing."""
    from msg_bridge.camera_info import K_to_camera_info
    from msg_bridge.headers import make_header
    from msg_bridge.images import depth_to_image, labels_to_image
    from msg_bridge.poses import matrices_to_pose_array
    from msg_bridge.types import rosbags_types
    from spore_ros.tools.bag_io import BAG_TOPICS
    from spore_ros.tools.bag_writer import BagWriter

    types = rosbags_types()
    w, h = size
    depth, labels = np.zeros((h, w), np.float32), np.zeros((h, w), np.int64)
    K = np.array([[300.0, 0, w / 2], [0, 300.0, h / 2], [0, 0, 1]])
    with BagWriter(path, types, chunk_size=4 << 20) as bag:
        for i in range(n):
            stamp = (n - i) * 1_000_000
            hdr = make_header(types, stamp, "camera_optical")
            for role, msg in (
                ("depth", depth_to_image(types, depth, hdr, "16UC1")),
                ("camera_info", K_to_camera_info(types, K, (w, h), hdr)),
                ("masks", labels_to_image(types, labels, hdr, "mono16")),
                ("initial_poses", matrices_to_pose_array(types, np.eye(4)[None], hdr)),
            ):
                bag.write(BAG_TOPICS[role], msg, stamp)
    return path


@pytest.mark.slow
def test_frames_with_decreasing_stamps_are_not_held_without_bound(tmp_path):
    bag = _frames_going_back_in_time(tmp_path / "backwards.mcap", 3000)
    assert bag.stat().st_size < 10 << 20
    rc, text, peak = _replay(bag, tmp_path)
    _assert_bounded(rc, text, peak, bag, "frames wait for their messages", "stamps going back")


def test_a_few_frames_out_of_order_are_still_read():
    from spore_ros.tools import bag_io
    from spore_ros.tools.mcap_records import MAX_RECORD_BYTES

    frames = list(bag_io.read_frames(DEMO_BAG))
    assert len(frames) == 4 and all(f.complete for f in frames)
    assert bag_io.MAX_PENDING_FRAMES >= 8 and bag_io.MAX_PENDING_BYTES >= 2 * MAX_RECORD_BYTES


# --------------------------------------------------------------------------------------------------- YAML bombs
def _alias_bomb(path: Path, top: str, mapping: bool = False) -> Path:
    """The classic "billion laughs": nine levels of nine aliases (``a`` .. ``i``), 9^9 leaves when expanded, in
    under 1 KB; as lists, or as mappings (keys k1 .. k9) when ``mapping``."""

    def level(item: str) -> str:
        return "{" + ",".join(f"k{j}: {item}" for j in range(9)) + "}" if mapping else f"[{','.join([item] * 9)}]"

    lines = [f"a: &a {level('lol')}"]
    lines += [f"{cur}: &{cur} {level('*' + prev)}" for prev, cur in zip("abcdefgh", "bcdefghi")]
    path.write_text("\n".join(lines + [top]) + "\n")
    assert path.stat().st_size < 1000
    return path


def test_alias_bomb_as_object_registry_is_refused(tmp_path):
    bomb = _alias_bomb(tmp_path / "objects_bomb.yaml", "objects: *i")
    rc, text, peak = _replay(DEMO_BAG, tmp_path, "--objects", str(bomb))
    _assert_bounded(rc, text, peak, bomb, "alias")


def test_alias_bomb_as_node_parameter_file_is_refused(tmp_path):
    bomb = _alias_bomb(tmp_path / "params_bomb.yaml", "spore_refiner: {ros__parameters: *i}", mapping=True)
    rc, text, peak = _replay(DEMO_BAG, tmp_path, "--params", str(bomb))
    _assert_bounded(rc, text, peak, bomb, "alias")


def test_yaml_reader_limits(tmp_path):
    from spore_core.yaml_io import MAX_YAML_BYTES, read_yaml

    big = tmp_path / "big.yaml"
    with open(big, "wb") as fh:
        fh.truncate(MAX_YAML_BYTES + 1)
    with pytest.raises(ValueError, match=r"big\.yaml: .*larger than the limit"):
        read_yaml(big)
    deep = tmp_path / "deep.yaml"
    deep.write_text("[" * 5000 + "]" * 5000)
    with pytest.raises(ValueError, match=r"deep\.yaml: .*nested"):
        read_yaml(deep)
    plain = tmp_path / "plain.yaml"
    plain.write_text("a: {b: [1, 2.5, x]}\n")
    assert read_yaml(plain) == {"a": {"b": [1, 2.5, "x"]}}


# --------------------------------------------------------------------------------------------------- huge meshes
def _sparse_ply(path: Path, vertices: int, size: int | None = None) -> Path:
    """A binary PLY of ``vertices`` zero vertices (x y z float) and no faces, sparse on disk; its length is what
    the header declares unless ``size`` is given."""
    header = (
        f"ply\nformat binary_little_endian 1.0\nelement vertex {vertices}\nproperty float x\n"
        "property float y\nproperty float z\nelement face 0\nproperty list uchar int vertex_indices\n"
        "end_header\n"
    ).encode()
    with open(path, "wb") as fh:
        fh.write(header)
        fh.truncate(len(header) + 12 * vertices if size is None else size)
    return path


def _registry_yaml(path: Path, mesh: Path) -> Path:
    path.write_text(f"objects:\n  - {{id: 1, name: big, mesh: {mesh.name}, units: mm}}\n")
    return path


def test_sparse_2_gb_ply_is_refused_before_loading(tmp_path):
    ply = _sparse_ply(tmp_path / "huge.ply", 2 * 10**9 // 12)  # 2 GB, as long as its header says
    reg = _registry_yaml(tmp_path / "objects.yaml", ply)
    rc, text, peak = _replay(DEMO_BAG, tmp_path, "--objects", str(reg))
    _assert_bounded(rc, text, peak, ply, "larger than the limit")


def test_mesh_header_declaring_more_vertices_or_faces_than_the_limit_is_refused(tmp_path, monkeypatch):
    from spore_core.objects import model_io

    monkeypatch.setattr(model_io, "MAX_MESH_VERTICES", 100)
    monkeypatch.setattr(model_io, "MAX_MESH_FACES", 100)
    ply = _sparse_ply(tmp_path / "liar.ply", 10**9, 4096)  # a small file whose header declares 10^9 vertices
    with pytest.raises(ValueError, match=r"liar\.ply declares 1000000000 vertices, more than the limit 100"):
        model_io.load_registry(_registry_yaml(tmp_path / "objects.yaml", ply))
    obj = tmp_path / "liar.obj"  # OBJ declares nothing: its v / f lines are counted before loading
    obj.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n" + "f 1 2 3\n" * 101)
    with pytest.raises(ValueError, match=r"liar\.obj declares 101 faces, more than the limit 100"):
        model_io.load_registry(_registry_yaml(tmp_path / "objects.yaml", obj))


@pytest.mark.slow
def test_a_10_mb_mesh_of_random_overlapping_triangles_loads_within_the_bound(tmp_path):
    """Even surface sampling's neighbour search grows with the square of the samples on a mesh whose surface is
    far larger than its box (random overlapping triangles): 3 GB for a 13 MB PLY. Such meshes are sampled
    uniformly, so a valid 10 MB file loads, replays and stays under the bound."""
    import trimesh

    rng = np.random.default_rng(0)
    n = 200_000  # binary PLY: 3 n vertices x 12 B + n faces x 13 B = 9.8 MB
    mesh = trimesh.Trimesh(rng.random((3 * n, 3)) * 100.0, np.arange(3 * n).reshape(n, 3), process=False)
    ply = tmp_path / "crumpled.ply"
    ply.write_bytes(mesh.export(file_type="ply"))
    assert ply.stat().st_size <= 10 << 20
    reg = _registry_yaml(tmp_path / "objects.yaml", ply)
    rc, text, peak = run_bounded(
        [
            "-c",
            "import sys; from spore_core.objects.model_io import load_registry; "
            f"r = load_registry({str(reg)!r}); print(len(r[1].points))",
        ],
        tmp_path / "log",
    )
    assert peak < RSS_LIMIT, f"peak RSS {peak / 2**20:.0f} MiB\n{text[-2000:]}"
    assert rc == 0 and text.strip().splitlines()[-1] == "4096", text[-2000:]


# ------------------------------------------------------------------------------- MCAP: topics nobody reads
def _flood_mcap(path: Path, n_flood: int) -> Path:
    """An MCAP with two std_msgs/String topics: ``/wanted`` (three good messages, one before and two after the
    flood) and ``/flood``: one zstd chunk of ``n_flood`` one-byte messages, none of which deserialises."""
    import zstandard
    from rosbags.typesys.stores.ros2_jazzy import std_msgs__msg__String as String

    from msg_bridge.types import rosbags_types

    store = rosbags_types().typestore
    good = bytes(store.serialize_cdr(String(data="kept"), "std_msgs/msg/String"))
    schema = _record(
        0x03, struct.pack("<H", 1) + _string("std_msgs/msg/String") + _string("ros2msg") + _string("string data")
    )

    def channel(cid: int, topic: str) -> bytes:
        return _record(0x04, struct.pack("<HH", cid, 1) + _string(topic) + _string("cdr") + struct.pack("<I", 0))

    def message(cid: int, seq: int, data: bytes) -> bytes:
        return _record(0x05, struct.pack("<HIQQ", cid, seq, seq, seq) + data)

    flood = b"".join(message(2, i, b"\x01") for i in range(n_flood))
    packed = zstandard.ZstdCompressor().compress(flood)
    chunk = _record(
        0x06, struct.pack("<QQQI", 0, 0, len(flood), 0) + _string("zstd") + struct.pack("<Q", len(packed)) + packed
    )
    header = _record(0x01, _string("ros2") + _string("hostile"))
    body = schema + channel(1, "/wanted") + channel(2, "/flood") + message(1, 0, good) + chunk
    body += message(1, 1, good) + message(1, 2, good)
    data_end = _record(0x0F, struct.pack("<I", 0))
    footer = _record(0x02, struct.pack("<QQI", 0, 0, 0))
    path.write_bytes(_MAGIC + header + body + data_end + footer + _MAGIC)
    return path


@pytest.mark.slow
def test_a_chunk_of_tiny_records_on_an_unread_topic_is_streamed_not_held(tmp_path):
    """The records of a chunk are handed over one at a time and a message of a topic not asked for is skipped
    unread: 100 000 records (over 20 MiB as message objects held at once) cost under 8 MiB."""
    import tracemalloc

    from spore_ros.tools.bag_io import iter_messages

    bag = _flood_mcap(tmp_path / "flood.mcap", 100_000)
    assert bag.stat().st_size < 10 << 20
    tracemalloc.start()
    try:
        got = [bm.msg.data for bm in iter_messages(bag, topics={"/wanted"})]
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert got == ["kept"] * 3
    assert peak < 8 << 20, f"peak {peak / 2**20:.0f} MiB"


def test_a_bad_message_on_a_topic_not_required_is_skipped_not_the_bag(tmp_path, caplog):
    from spore_ros.tools.bag_io import BagError, iter_messages

    bag = _flood_mcap(tmp_path / "flood.mcap", 3)
    got = [(bm.topic, bm.msg.data) for bm in iter_messages(bag, required={"/wanted"})]
    assert got == [("/wanted", "kept")] * 3
    assert sum("/flood" in r.getMessage() for r in caplog.records) == 1  # one warning for the topic
    with pytest.raises(BagError, match="flood.mcap"):  # where it is required, it is damage
        list(iter_messages(bag))
