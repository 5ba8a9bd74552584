"""MCAP bags of refiner inputs (and outputs): one ``.mcap`` file, ``ros2msg`` schemas, CDR messages.

Container: the ``mcap`` library (single file, zstd-compressed chunks, indexed summary, metadata records), so
that Foxglove, ``ros2 bag play`` (storage mcap) and ``mcap`` CLI read it. Serialisation: the ``rosbags``
typestore (``Stores.ROS2_JAZZY``), so messages read back are rosbags dataclasses that :mod:`msg_bridge`
decodes like rclpy ones.

Topics (:data:`BAG_TOPICS`) are the node's default input names in the root namespace, so a recorded bag
replays into a running node without remapping. Per frame: ``/depth`` (16UC1 mm), ``/camera_info``, ``/masks``
(mono16), ``/initial_poses``, ``/ground_truth_poses`` (when known), all with the same header stamp; once:
``/tf_static`` (camera_link -> optical frame). Metadata records: ``spore.bag`` (dataset, scene, frame count,
init source, generator) and one ``spore.frame`` per frame (stamp_ns, scene_id, image_id, object_ids,
visib_fract).

Reading is a stream pass in file order (our writers write in time order), so a truncated bag yields every
complete frame before :class:`BagError` reports the damage, naming the file. It is bounded, so that a hostile or
damaged file cannot exhaust memory: record and chunk sizes are checked before anything is read
(:data:`MAX_RECORD_BYTES`, :data:`MAX_SMALL_RECORD_BYTES`, :data:`MAX_CHUNK_BYTES`), chunks are decompressed
piecewise up to the size they declare, and frames waiting for their messages are capped
(:data:`MAX_PENDING_FRAMES`, :data:`MAX_PENDING_BYTES`).
"""

from __future__ import annotations

import io
import itertools
import json
import logging
import os
import struct
import zlib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from msg_bridge import contract
from msg_bridge.camera_info import K_to_camera_info, camera_info_to_K
from msg_bridge.headers import make_header, stamp_to_ns
from msg_bridge.images import MAX_PIXELS, depth_to_image, image_to_depth, image_to_labels, labels_to_image
from msg_bridge.poses import make_static_transform, matrices_to_pose_array, pose_array_to_matrices
from msg_bridge.types import MsgTypes, rosbags_types
from spore_core.frame import Frame, label_ids
from spore_core.geometry import make_pose
from spore_core.text import bounded

#: the four roles a refiner frame needs (a bag without any of them cannot be replayed): the node's inputs
REQUIRED_ROLES: tuple[str, ...] = tuple(contract.INPUTS)
#: per-frame roles: the inputs plus ground truth (when known)
FRAME_ROLES: tuple[str, ...] = REQUIRED_ROLES + (contract.GROUND_TRUTH,)
#: role -> the message type its topic must carry
ROLE_TYPES: dict[str, str] = {**contract.INPUTS, contract.GROUND_TRUTH: contract.BAG_EXTRAS[contract.GROUND_TRUTH]}
#: role -> topic in bags (the node's relative input names, root namespace); /tf_static's role is "tf_static"
BAG_TOPICS: dict[str, str] = {
    name.lstrip("/"): contract.bag_topic(name) for name in (*contract.INPUTS, *contract.BAG_EXTRAS)
}
#: node output topic (``pipeline.build_outputs`` key) -> topic in replay output bags
OUTPUT_TOPICS: dict[str, str] = {t: contract.bag_topic(t) for t in (*contract.OUTPUTS, *contract.OPTIONAL_OUTPUTS)}
CAMERA_BODY_FRAME = "camera_link"
# REP 103: optical z forward, x right, y down, expressed in the body frame (x forward, y left, z up)
R_BODY_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
_MCAP_MAGIC = b"\x89MCAP0\r\n"
log = logging.getLogger("spore_ros.tools.bag_io")


class BagError(RuntimeError):
    """A bag that cannot be read or written (missing, not MCAP, truncated, corrupt); the message names the file."""


@dataclass
class BagMessage:
    """One deserialised message: topic, ROS type name, log time (ns), the rosbags message and the size of its
    serialised form (bytes)."""

    topic: str
    typename: str
    log_time_ns: int
    msg: Any
    nbytes: int = 0


@dataclass
class BagFrame:
    """The input messages of one stamp (any may be None when the bag lacks it).

    Attributes:
        stamp_ns: the shared header stamp, nanoseconds.
        depth, camera_info, masks, initial_poses, ground_truth_poses: rosbags messages or None.
        meta: this frame's ``spore.frame`` metadata record (str -> str), {} when absent.
    """

    stamp_ns: int
    depth: Any = None
    camera_info: Any = None
    masks: Any = None
    initial_poses: Any = None
    ground_truth_poses: Any = None
    meta: dict[str, str] = field(default_factory=dict)

    @property
    def complete(self) -> bool:
        """All four refiner inputs present."""
        return all(getattr(self, r) is not None for r in REQUIRED_ROLES)

    def messages(self) -> list[tuple[str, Any]]:
        """(role, message) pairs present, in :data:`FRAME_ROLES` order."""
        return [(r, getattr(self, r)) for r in FRAME_ROLES if getattr(self, r) is not None]


class BagWriter:
    """Write rosbags messages to one MCAP file (zstd chunks). Use as a context manager.

    On an exception inside the ``with`` block the file is still finished (summary written), so what was
    written stays readable.
    """

    def __init__(self, path: str | Path, types: MsgTypes | None = None, chunk_size: int = 512 << 10) -> None:
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        self.types = types or rosbags_types()
        if self.types.kind != "rosbags":
            raise ValueError("BagWriter serialises with a rosbags typestore; pass rosbags_types(...)")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fh = open(self.path, "wb")  # noqa: SIM115 - closed by close() / __exit__
        except OSError as err:
            raise BagError(f"{self.path}: cannot create bag: {err}") from err
        self._writer = Writer(self._fh, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile="ros2", library="spore_ros.tools.bag_io")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, tuple[int, str]] = {}
        self._closed = False

    def _channel(self, topic: str, typename: str) -> int:
        if topic in self._channels:
            cid, known = self._channels[topic]
            if known != typename:
                raise BagError(f"{self.path}: topic {topic} already has type {known}, not {typename}")
            return cid
        if typename not in self._schemas:
            # ros_version=2: ROS 2 ``ros2msg`` text (builtin_interfaces/Time, not ROS 1 ``time``), as mcap_ros2,
            # Foxglove and ros2 bag expect; rosbags' default is the ROS 1 spelling
            msgdef, _ = self.types.typestore.generate_msgdef(typename, ros_version=2)
            self._schemas[typename] = self._writer.register_schema(typename, "ros2msg", msgdef.encode())
        cid = self._writer.register_channel(topic, "cdr", self._schemas[typename])
        self._channels[topic] = (cid, typename)
        return cid

    def write(self, topic: str, msg: Any, log_time_ns: int, typename: str | None = None) -> None:
        """Serialise ``msg`` (a rosbags message; type from ``msg.__msgtype__`` unless given) at ``log_time_ns``."""
        typename = typename or getattr(msg, "__msgtype__", None)
        if typename is None:
            raise ValueError(f"cannot tell the message type of {type(msg).__name__}; pass typename")
        data = self.types.typestore.serialize_cdr(msg, typename)
        self._writer.add_message(self._channel(topic, typename), int(log_time_ns), bytes(data), int(log_time_ns))

    def add_metadata(self, name: str, data: dict[str, Any]) -> None:
        """A metadata record (values converted with ``str``)."""
        self._writer.add_metadata(name, {str(k): str(v) for k, v in data.items()})

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            try:
                self._writer.finish()
            finally:
                self._fh.close()

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def frame_messages(types: MsgTypes, frame: Frame, depth_encoding: str = "16UC1") -> BagFrame:
    """The bag messages of a :class:`Frame` (depth 16UC1 mm or 32FC1 m, masks mono16, poses, ground truth
    when known)."""
    h = make_header(types, frame.stamp_ns, frame.frame_id)
    return BagFrame(
        stamp_ns=int(frame.stamp_ns),
        depth=depth_to_image(types, frame.depth, h, depth_encoding),
        camera_info=K_to_camera_info(types, frame.K, frame.size, h),
        masks=labels_to_image(types, frame.labels, h, "mono16"),
        initial_poses=matrices_to_pose_array(types, frame.init_poses, h),
        ground_truth_poses=None if frame.gt_poses is None else matrices_to_pose_array(types, frame.gt_poses, h),
    )


def write_frames(
    path: str | Path,
    frames: Iterable[Frame],
    *,
    dataset: str,
    scene: str,
    init_source: str,
    generator: str = "",
    types: MsgTypes | None = None,
    depth_encoding: str = "16UC1",
    extra_metadata: dict[str, Any] | None = None,
) -> int:
    """Write frames (stamps must increase) with /tf_static and metadata records; returns the frame count.

    A frame whose ``meta["detection"]`` is False (a tracking sequence between detections) gets depth, camera_info
    and ground truth only: no masks, no initial_poses.

    ``depth_encoding`` "32FC1" keeps depth finer than 1 mm (e.g. YCB-Video's 0.1 mm PNG steps) exactly;
    ``extra_metadata`` entries are added to the ``spore.bag`` record (e.g. a converter's seed and options).
    """
    types = types or rosbags_types()
    frames = list(frames)
    stamps = [int(f.stamp_ns) for f in frames]
    if any(b <= a for a, b in itertools.pairwise(stamps)):
        raise ValueError(f"frame stamps must strictly increase, got {stamps}")
    with BagWriter(path, types) as bag:
        bag.add_metadata(
            "spore.bag",
            {
                "dataset": dataset,
                "scene": scene,
                "frames": len(frames),
                "init_source": init_source,
                "generator": generator,
                "topics": json.dumps(BAG_TOPICS),
                **(extra_metadata or {}),
            },
        )
        for i, frame in enumerate(frames):
            if i == 0:
                tf_header = make_header(types, frame.stamp_ns, CAMERA_BODY_FRAME)
                T = make_pose(R_BODY_OPTICAL, np.zeros(3))
                bag.write(
                    BAG_TOPICS["tf_static"], make_static_transform(types, tf_header, frame.frame_id, T), frame.stamp_ns
                )
            bf = frame_messages(types, frame, depth_encoding)
            if not frame.meta.get("detection", True):  # a tracking sequence's frame between detections
                bf.masks = bf.initial_poses = None
            for role, msg in bf.messages():
                bag.write(BAG_TOPICS[role], msg, frame.stamp_ns)
            meta = {
                "stamp_ns": frame.stamp_ns,
                "scene_id": frame.meta.get("scene_id", scene),
                "image_id": frame.meta.get("image_id", i),
                "object_ids": ",".join(str(int(x)) for x in frame.object_ids),
                "init_source": init_source,
            }
            if frame.visib_fract is not None:
                meta["visib_fract"] = ",".join(f"{v:.4f}" for v in frame.visib_fract)
            bag.add_metadata("spore.frame", meta)
    return len(frames)


# -------------------------------------------------------------------------------------------------------- reading
#: Largest message record read (bytes): the largest image :mod:`msg_bridge` accepts (``MAX_PIXELS`` = 4096 x 4096
#: as 32FC1 is 64 MiB; a 1920 x 1200 32FC1 depth image is 9.2 MB) plus 1 MiB for its header and other fields.
MAX_RECORD_BYTES = 4 * MAX_PIXELS + (1 << 20)
#: Largest schema, channel or metadata record (bytes): a ``ros2msg`` schema with its dependencies is ~5 KB
#: (sensor_msgs/Image), a ``spore.frame`` metadata record ~200 B; 1 MiB leaves room for recorded bags' own.
MAX_SMALL_RECORD_BYTES = 1 << 20
#: Largest chunk, compressed or uncompressed (bytes). Writers cut chunks at 0.5-4 MiB (ours 512 KiB) but a chunk
#: holds at least one whole message, so twice :data:`MAX_RECORD_BYTES`. The declared uncompressed size is
#: checked before anything is decompressed, and decompression stops at it (a chunk inflating to more is corrupt).
MAX_CHUNK_BYTES = 2 * MAX_RECORD_BYTES
#: Most frames :func:`read_frames` holds waiting for their messages. Our writers write each frame's messages
#: together (1 frame waits); recorded bags interleave the topics of a few consecutive stamps. More is a bag whose
#: stamps go back in time, which would otherwise be held whole.
MAX_PENDING_FRAMES = 32
#: Most serialised message bytes the waiting frames may hold (130 MiB): one frame of the largest images (64 MiB
#: 32FC1 depth + 32 MiB mono16 mask) with the next one begun, or 9 frames of 1920 x 1200 (14 MB each). Waiting
#: frames are held while the caller processes the previous one, so this bounds what the reader adds to that.
MAX_PENDING_BYTES = 2 * MAX_RECORD_BYTES
_PIECE = 1 << 20  # bytes read or decompressed at a time
_OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 0x02, 0x03, 0x04, 0x05, 0x06
_OP_METADATA, _OP_DATA_END = 0x0C, 0x0F
_RECORD_NAMES = {_OP_SCHEMA: "schema", _OP_CHANNEL: "channel", _OP_MESSAGE: "message", _OP_METADATA: "metadata"}


class _Damage(Exception):
    """What the bounded MCAP reader found wrong (truncated, corrupt); the caller names the file."""


class _OverLimit(_Damage):
    """A record or chunk larger than the reader's limits (refused before it is read)."""


class _FileSource:
    """Exact reads from the bag file, never past its end, with the running CRC32 of every byte read."""

    def __init__(self, fh: Any) -> None:
        self.fh, self.crc = fh, 0
        self.left = os.fstat(fh.fileno()).st_size - fh.tell()

    def read(self, n: int) -> bytes:
        if n > self.left:
            raise _Damage("the file ends inside a record")
        data = self.fh.read(n)
        if len(data) != n:
            raise _Damage("the file ends inside a record")
        self.left -= n
        self.crc = zlib.crc32(data, self.crc)
        return data

    def skip(self, n: int) -> None:
        while n > 0:
            n -= len(self.read(min(n, _PIECE)))


class _Limited:
    """The next ``n`` bytes of a source as a file object (``read`` returns b"" at their end): a chunk's data."""

    def __init__(self, src: Any, n: int) -> None:
        self.src, self.left = src, n

    def read(self, size: int = -1) -> bytes:
        size = self.left if size is None or size < 0 else min(size, self.left)
        self.left -= size
        return self.src.read(size) if size else b""


def _inflate(raw: _Limited, compression: str) -> Iterator[bytes]:
    """The uncompressed bytes of a chunk's data, in pieces of at most :data:`_PIECE` bytes (a bomb is never
    decompressed further than the caller reads)."""
    try:
        if compression == "":
            while piece := raw.read(_PIECE):
                yield piece
        elif compression == "zstd":
            import zstandard

            reader = zstandard.ZstdDecompressor().stream_reader(raw, read_size=_PIECE)
            while piece := reader.read(_PIECE):
                yield piece
        else:  # lz4
            import lz4.frame

            dec = lz4.frame.LZ4FrameDecompressor()
            while not dec.eof:
                data = raw.read(_PIECE) if dec.needs_input else b""
                if dec.needs_input and not data:
                    raise _Damage("the lz4 data of a chunk ends inside its frame")
                if piece := dec.decompress(data, max_length=_PIECE):
                    yield piece
    except _Damage:
        raise
    except Exception as err:  # zstandard.ZstdError, lz4's RuntimeError
        raise _Damage(f"cannot decompress a {compression} chunk: {str(err)[:200]}") from err


class _ChunkSource:
    """Exact reads from the records of one chunk, decompressed piecewise: never more than the ``size`` bytes the
    chunk declares (:meth:`finish` checks that it holds exactly those, and their CRC)."""

    def __init__(self, raw: _Limited, compression: str, size: int) -> None:
        self.raw, self.pieces = raw, _inflate(raw, compression)
        self.cur, self.off, self.left, self.crc = b"", 0, size, 0

    def _next_piece(self) -> bool:
        self.cur, self.off = next(self.pieces, b""), 0
        self.crc = zlib.crc32(self.cur, self.crc)
        return bool(self.cur)

    def read(self, n: int) -> bytes | bytearray:
        """The next ``n`` bytes (a bytearray filled in place when they span pieces: no second copy)."""
        if n > self.left:
            raise _Damage("a record overruns its chunk")
        self.left -= n
        if self.off + n <= len(self.cur):
            self.off += n
            return self.cur[self.off - n : self.off]
        out, pos = bytearray(n), 0
        while pos < n:
            if self.off == len(self.cur) and not self._next_piece():
                raise _Damage("a chunk decompresses to fewer bytes than it declares")
            take = min(n - pos, len(self.cur) - self.off)
            out[pos : pos + take] = memoryview(self.cur)[self.off : self.off + take]
            self.off += take
            pos += take
        return out

    def skip(self, n: int) -> None:
        while n > 0:
            n -= len(self.read(min(n, _PIECE)))

    def finish(self, crc: int) -> None:
        if self.off < len(self.cur) or self._next_piece():
            raise _Damage("a chunk decompresses to more bytes than it declares")
        if crc and self.crc != crc:
            raise _Damage(f"chunk CRC mismatch (stored {crc:#010x}, computed {self.crc:#010x})")
        while self.raw.read(_PIECE):  # whatever compressed bytes follow the end of the frame
            pass


class _McapRecords:
    """The records of an MCAP file in file order, read with the limits above: every length is checked before
    anything is allocated, chunks are decompressed piecewise, chunk and data-section CRCs are checked.

    ``parse``: the opcodes to return (schema, channel, message, metadata); other records are skipped, and chunks
    are only decompressed when one of the first three is wanted. Raises :class:`_Damage`."""

    def __init__(self, fh: Any, parse: Iterable[int]) -> None:
        self.src, self.parse = _FileSource(fh), frozenset(parse)

    def __iter__(self) -> Iterator[Any]:
        if self.src.read(len(_MCAP_MAGIC)) != _MCAP_MAGIC:
            raise _Damage("bad magic")
        decode_chunks = bool(self.parse & {_OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE})
        while True:
            crc_before = self.src.crc
            opcode, length = struct.unpack("<BQ", self.src.read(9))
            if length > self.src.left:
                raise _Damage("the file ends inside a record")
            if opcode == _OP_CHUNK and decode_chunks:
                records = self._chunk(length)
                records.reverse()
                while records:  # handed over one by one, so that each is freed when its caller is done with it
                    yield records.pop()
            elif opcode == _OP_DATA_END and length >= 4:
                (stored,) = struct.unpack("<I", self.src.read(4))
                self.src.skip(length - 4)
                if stored and stored != crc_before:
                    raise _Damage(f"data section CRC mismatch (stored {stored:#010x}, computed {crc_before:#010x})")
            elif opcode == _OP_FOOTER:
                self.src.skip(length)
                if self.src.read(len(_MCAP_MAGIC)) != _MCAP_MAGIC:
                    raise _Damage("bad magic at the end")
                return
            elif (rec := self._record(opcode, length, self.src)) is not None:
                yield rec

    def _record(self, opcode: int, length: int, src: Any) -> Any:
        """One record's body from ``src`` (the file or a chunk): parsed when wanted, else skipped."""
        from mcap.data_stream import ReadDataStream
        from mcap.exceptions import EndOfFile
        from mcap.records import Channel, Message, Metadata, Schema

        if opcode == 0:
            raise _Damage("a record with opcode 0 (zeroed or corrupt data)")
        if opcode not in self.parse:
            src.skip(length)
            return None
        limit = MAX_RECORD_BYTES if opcode == _OP_MESSAGE else MAX_SMALL_RECORD_BYTES
        if length > limit:
            raise _OverLimit(f"a {_RECORD_NAMES[opcode]} record of {length} bytes, more than the limit of {limit}")
        if opcode == _OP_MESSAGE:
            if length < 22:
                raise _Damage(f"a message record of {length} bytes, shorter than its fields")
            channel_id, sequence, log_time, publish_time = struct.unpack("<HIQQ", src.read(22))
            return Message(channel_id, log_time, src.read(length - 22), publish_time, sequence)
        cls = {_OP_SCHEMA: Schema, _OP_CHANNEL: Channel, _OP_METADATA: Metadata}[opcode]
        try:
            return cls.read(ReadDataStream(io.BytesIO(src.read(length))))
        except (EndOfFile, struct.error, UnicodeDecodeError) as err:
            raise _Damage(f"a {_RECORD_NAMES[opcode]} record shorter than its fields ({type(err).__name__})") from err

    def _chunk(self, length: int) -> list[Any]:
        """The wanted records of one chunk (its declared size checked against :data:`MAX_CHUNK_BYTES` first)."""
        _start, _end, size, crc, name_len = struct.unpack("<QQQII", self.src.read(32))
        if name_len > 16:
            raise _Damage(f"a chunk whose compression name is {name_len} bytes long")
        compression = self.src.read(name_len).decode("ascii", "replace")
        (data_len,) = struct.unpack("<Q", self.src.read(8))
        if data_len > length - 40 - name_len:
            raise _Damage("a chunk whose data overruns its record")
        if compression not in ("", "zstd", "lz4"):
            raise _Damage(f"a chunk with unsupported compression {compression!r}")
        if size > MAX_CHUNK_BYTES or data_len > MAX_CHUNK_BYTES:
            raise _OverLimit(
                f"chunk declares {size} bytes uncompressed ({data_len} stored), more than the limit "
                f"of {MAX_CHUNK_BYTES}"
            )
        chunk = _ChunkSource(_Limited(self.src, data_len), compression, size)
        records = []
        while chunk.left:
            opcode, rec_len = struct.unpack("<BQ", chunk.read(9))
            if (rec := self._record(opcode, rec_len, chunk)) is not None:
                records.append(rec)
        chunk.finish(crc)
        self.src.skip(length - 40 - name_len - data_len)
        return records


def _open_checked(path: Path):
    if not path.is_file():
        raise BagError(f"{path}: no such bag file")
    fh = open(path, "rb")  # noqa: SIM115 - returned open to the reader
    if fh.read(len(_MCAP_MAGIC)) != _MCAP_MAGIC:
        fh.close()
        raise BagError(f"{path}: not an MCAP file (bad magic)")
    fh.seek(0)
    return fh


def read_metadata(path: str | Path) -> dict[str, list[dict[str, str]]]:
    """Metadata records: name -> list of their data dicts, in file order (chunks are skipped, not decompressed)."""
    path = Path(path)
    out: dict[str, list[dict[str, str]]] = {}
    with _open_checked(path) as fh:
        try:
            for rec in _McapRecords(fh, parse=(_OP_METADATA,)):
                out.setdefault(rec.name, []).append(dict(rec.metadata))
        except _Damage as err:
            if out:  # damaged after the records we have: keep them, the message reader reports the damage
                return out
            raise BagError(f"{path}: cannot read metadata (truncated or corrupt MCAP): {err}") from err
    return out


def _register_schema(types: MsgTypes, schema: Any) -> bool:
    """Teach the typestore a ``ros2msg`` schema (main definition + "MSG: pkg/Name" blocks); False if impossible."""
    from rosbags.typesys import get_types_from_msg

    try:
        text = schema.data.decode()
        blocks = [b.strip("\n") for b in text.split("=" * 80)]
        defs = get_types_from_msg(blocks[0], schema.name)
        for block in blocks[1:]:
            first, _, body = block.partition("\n")
            name = first.removeprefix("MSG:").strip()
            if name.count("/") == 1:
                name = name.replace("/", "/msg/")
            defs.update(get_types_from_msg(body, name))
        types.typestore.register(defs)
        return True
    except Exception:  # noqa: BLE001 - any failure to parse a schema skips that topic only
        log.warning("cannot decode type %s of a bag topic; skipping it", bounded(schema.name, 200))
        return False


def iter_messages(
    path: str | Path, topics: Iterable[str] | None = None, types: MsgTypes | None = None
) -> Iterator[BagMessage]:
    """Deserialised messages in file order; raises :class:`BagError` (naming the file) on damage, after
    yielding everything before it. Records and chunks are read within :data:`MAX_RECORD_BYTES` and
    :data:`MAX_CHUNK_BYTES`, so a damaged or hostile file cannot exhaust memory."""
    from mcap.records import Channel, Schema

    path = Path(path)
    types = types or rosbags_types()
    wanted = None if topics is None else set(topics)
    schemas: dict[int, Any] = {}
    channels: dict[int, Any] = {}
    n = 0
    with _open_checked(path) as fh:
        try:
            for rec in _McapRecords(fh, parse=(_OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE)):
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                    continue
                if isinstance(rec, Channel):
                    if rec.schema_id != 0 and rec.schema_id not in schemas:
                        raise _Damage(f"no schema record found with id {rec.schema_id}")
                    channels[rec.id] = rec
                    continue
                channel = channels.get(rec.channel_id)
                if channel is None:
                    raise _Damage(f"no channel record found with id {rec.channel_id}")
                if wanted is not None and channel.topic not in wanted:
                    continue
                schema = schemas.get(channel.schema_id)
                if schema is None or channel.message_encoding != "cdr":
                    raise BagError(f"{path}: topic {bounded(channel.topic, 200)} is not CDR with a ros2msg schema")
                if schema.name not in types.typestore.types and not _register_schema(types, schema):
                    continue  # a foreign type we cannot decode: not one of ours, skip it
                msg = types.typestore.deserialize_cdr(rec.data, schema.name)
                n += 1
                yield BagMessage(channel.topic, schema.name, int(rec.log_time), msg, len(rec.data))
        except BagError:
            raise
        except _OverLimit as err:
            raise BagError(f"{path}: MCAP beyond the reader's limits after {n} readable messages ({err})") from err
        except Exception as err:
            why = str(err) if isinstance(err, _Damage) else f"{type(err).__name__}: {str(err)[:300]}"
            raise BagError(f"{path}: truncated or corrupt MCAP after {n} readable messages ({why})") from err


def _int_or(text: Any, default: int) -> int:
    """``int(text)``, or ``default`` for a missing or malformed value (a metadata record is not trusted)."""
    try:
        return int(text)
    except (TypeError, ValueError):
        return default


def _too_many_pending(path: Path, pending: dict[int, Any], held: dict[int, int], bm: BagMessage) -> BagError | None:
    """The error for frames waiting beyond :data:`MAX_PENDING_FRAMES` / :data:`MAX_PENDING_BYTES`, else None."""
    n_bytes = sum(held.values())
    if len(pending) <= MAX_PENDING_FRAMES and n_bytes <= MAX_PENDING_BYTES:
        return None
    return BagError(
        f"{path}: {len(pending)} frames wait for their messages ({n_bytes} bytes), more than the limits "
        f"of {MAX_PENDING_FRAMES} frames / {MAX_PENDING_BYTES} bytes (stamps going back in time, or "
        f"frames too large; message on {bm.topic} at log time {bm.log_time_ns} ns, "
        f"stamp {min(pending)} ns)"
    )


def read_frames(
    path: str | Path,
    topics: dict[str, str] | None = None,
    types: MsgTypes | None = None,
    on_other: Callable[[BagMessage], None] | None = None,
) -> Iterator[BagFrame]:
    """Input frames grouped by header stamp, in stamp order of completion.

    A frame is yielded once a message with a later stamp arrives (or at the end), complete or not: a frame
    missing e.g. its camera_info is still yielded so that the caller can report it. Messages of other
    topics (e.g. /tf_static) go to ``on_other`` in file order when given (one pass over the file). Raises
    :class:`BagError` after the last complete frame of a damaged bag, and when more than
    :data:`MAX_PENDING_FRAMES` frames (or :data:`MAX_PENDING_BYTES`) would wait for their messages.
    """
    path = Path(path)
    topics = topics or BAG_TOPICS
    role_of = {topics[r]: r for r in FRAME_ROLES if r in topics}
    metas = {_int_or(m.get("stamp_ns"), -1): m for m in read_metadata(path).get("spore.frame", [])}
    pending: dict[int, BagFrame] = {}
    held: dict[int, int] = {}  # stamp -> serialised bytes of its messages

    def flush(before: int | None) -> Iterator[BagFrame]:
        for stamp in sorted(pending):
            if before is None or stamp < before:
                held.pop(stamp, None)
                yield pending.pop(stamp)

    seen: set[str] = set()
    for bm in iter_messages(path, None if on_other is not None else role_of, types):
        if bm.topic not in role_of:
            if on_other is not None:
                on_other(bm)
            continue
        role = role_of[bm.topic]
        if bm.typename != ROLE_TYPES[role]:  # a wrong schema would otherwise fail far from the cause
            yield from flush(None)
            raise BagError(
                f"{path}: topic {bm.topic} carries {bounded(bm.typename, 200)}, expected {ROLE_TYPES[role]} "
                "(wrong schema)"
            )
        try:
            stamp = stamp_to_ns(bm.msg.header.stamp)
        except ValueError as err:
            yield from flush(None)
            raise BagError(f"{path}: message on {bm.topic} at log time {bm.log_time_ns} ns: {err}") from err
        seen.add(role)
        yield from flush(stamp)
        bf = pending.setdefault(stamp, BagFrame(stamp_ns=stamp, meta=metas.get(stamp, {})))
        setattr(bf, role, bm.msg)
        held[stamp] = held.get(stamp, 0) + bm.nbytes
        if (err := _too_many_pending(path, pending, held, bm)) is not None:
            yield from flush(None)
            raise err
    yield from flush(None)
    missing = [topics[r] for r in REQUIRED_ROLES if r in topics and r not in seen]
    if missing:
        raise BagError(f"{path}: no messages on required topic(s) {missing} (every frame lacks them)")


def bag_frame_to_frame(bf: BagFrame) -> Frame:
    """Decode a complete :class:`BagFrame` into a :class:`Frame` (ids from the mask, ascending)."""
    if not bf.complete:
        missing = [r for r in REQUIRED_ROLES if getattr(bf, r) is None]
        raise ValueError(f"frame {bf.stamp_ns} lacks {missing}")
    labels = image_to_labels(bf.masks)
    ids = label_ids(labels)
    K, _ = camera_info_to_K(bf.camera_info)
    vf = bf.meta.get("visib_fract")
    return Frame(
        depth=image_to_depth(bf.depth),
        K=K,
        labels=labels,
        object_ids=ids,
        init_poses=pose_array_to_matrices(bf.initial_poses),
        gt_poses=None if bf.ground_truth_poses is None else pose_array_to_matrices(bf.ground_truth_poses),
        visib_fract=None if not vf else np.array([float(v) for v in vf.split(",")]),
        stamp_ns=bf.stamp_ns,
        frame_id=str(bf.depth.header.frame_id),
        meta=dict(bf.meta),
    )
