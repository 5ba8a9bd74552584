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

Writing: :mod:`spore_ros.tools.bag_writer`. Reading is a stream pass in file order (our writers write in time
order), so a truncated bag yields every complete frame before :class:`BagError` reports the damage, naming the
file. It is bounded, so that a hostile or
damaged file cannot exhaust memory: the records come from :mod:`spore_ros.tools.mcap_records` (record and chunk
sizes checked before anything is read, chunks decompressed piecewise up to the size they declare), and frames
waiting for their messages are capped (:data:`MAX_PENDING_FRAMES`, :data:`MAX_PENDING_BYTES`).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from msg_bridge import contract
from msg_bridge.camera_info import camera_info_to_K
from msg_bridge.headers import stamp_to_ns
from msg_bridge.images import image_to_depth, image_to_labels
from msg_bridge.poses import pose_array_to_matrices
from msg_bridge.types import MsgTypes, rosbags_types
from spore_core.frame import Frame, label_ids
from spore_core.text import bounded
from spore_ros.tools.mcap_records import (
    MAX_RECORD_BYTES,
    MCAP_MAGIC,
    OP_CHANNEL,
    OP_MESSAGE,
    OP_METADATA,
    OP_SCHEMA,
    McapDamage,
    McapOverLimit,
    McapRecords,
)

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


def bag_topics(objects: str = "initial_poses") -> dict[str, str]:
    """:data:`BAG_TOPICS` with the objects' role (``initial_poses``) on the topic of the objects input ``objects``
    (``inputs.objects``: ``/detections`` for a recording of a detector publishing vision_msgs/Detection3DArray)."""
    return {**BAG_TOPICS, contract.INITIAL_POSES_ROLE: contract.bag_topic(objects)}


def role_type(role: str, objects: str = "initial_poses") -> str:
    """The message type the topic of ``role`` carries when the objects come from ``objects``."""
    return contract.OBJECT_INPUTS[objects] if role == contract.INITIAL_POSES_ROLE else ROLE_TYPES[role]


#: node output topic (``pipeline.build_outputs`` key) -> topic in replay output bags
OUTPUT_TOPICS: dict[str, str] = {t: contract.bag_topic(t) for t in (*contract.OUTPUTS, *contract.OPTIONAL_OUTPUTS)}
log = logging.getLogger("spore_ros.tools.bag_io")


class BagError(RuntimeError):
    """A bag that cannot be read or written (missing, not MCAP, truncated, corrupt); the message names the file."""


class BagWriteError(BagError):
    """A bag that cannot be written (a folder or a device where a file is expected, no permission, no space)."""


@dataclass
class BagMessage:
    """One deserialised message: topic, ROS type name, log time (ns), the rosbags message, the size of its
    serialised form (bytes) and its channel's metadata (rosbag2's ``offered_qos_profiles``, ...; shared by the
    messages of a channel, not to be changed)."""

    topic: str
    typename: str
    log_time_ns: int
    msg: Any
    nbytes: int = 0
    channel_metadata: dict[str, str] = field(default_factory=dict)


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


#: Most frames :func:`read_frames` holds waiting for their messages. Our writers write each frame's messages
#: together (1 frame waits); recorded bags interleave the topics of a few consecutive stamps. More is a bag whose
#: stamps go back in time, which would otherwise be held whole.
MAX_PENDING_FRAMES = 32
#: Most serialised message bytes the waiting frames may hold (130 MiB): one frame of the largest images (64 MiB
#: 32FC1 depth + 32 MiB mono16 mask) with the next one begun, or 9 frames of 1920 x 1200 (14 MB each). Waiting
#: frames are held while the caller processes the previous one, so this bounds what the reader adds to that.
MAX_PENDING_BYTES = 2 * MAX_RECORD_BYTES


def _open_checked(path: Path):
    if not path.is_file():
        raise BagError(f"{path}: no such bag file")
    fh = open(path, "rb")  # noqa: SIM115 - returned open to the reader
    if fh.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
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
            for rec in McapRecords(fh, parse=(OP_METADATA,)):
                out.setdefault(rec.name, []).append(dict(rec.metadata))
        except McapDamage as err:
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
    path: str | Path,
    topics: Iterable[str] | None = None,
    types: MsgTypes | None = None,
    required: Iterable[str] | None = None,
) -> Iterator[BagMessage]:
    """Deserialised messages of ``topics`` (None = all) in file order; raises :class:`BagError` (naming the file)
    on damage, after yielding everything before it. Records and chunks are read within
    :data:`spore_ros.tools.mcap_records.MAX_RECORD_BYTES` and :data:`~spore_ros.tools.mcap_records.MAX_CHUNK_BYTES`,
    one record at a time, and messages of other topics are skipped unread, so a damaged or hostile file cannot
    exhaust memory. A message that does not deserialise is damage on the ``required`` topics (None = all); on the
    others it is skipped, with one warning per topic."""
    from mcap.records import Channel, Schema

    path = Path(path)
    types = types or rosbags_types()
    wanted = None if topics is None else set(topics)
    strict = None if required is None else set(required)
    schemas: dict[int, Any] = {}
    channels: dict[int, Any] = {}
    skipped: set[str] = set()  # topics with a message that did not deserialise (not required)

    def read(channel_id: int) -> bool:  # an unknown channel is read, to be reported below
        return wanted is None or channel_id not in channels or channels[channel_id].topic in wanted

    n = 0
    with _open_checked(path) as fh:
        try:
            for rec in McapRecords(fh, parse=(OP_SCHEMA, OP_CHANNEL, OP_MESSAGE), messages_of=read):
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                    continue
                if isinstance(rec, Channel):
                    if rec.schema_id != 0 and rec.schema_id not in schemas:
                        raise McapDamage(f"no schema record found with id {rec.schema_id}")
                    channels[rec.id] = rec
                    continue
                channel = channels.get(rec.channel_id)
                if channel is None:
                    raise McapDamage(f"no channel record found with id {rec.channel_id}")
                if wanted is not None and channel.topic not in wanted:
                    continue
                schema = schemas.get(channel.schema_id)
                if schema is None or channel.message_encoding != "cdr":
                    raise BagError(f"{path}: topic {bounded(channel.topic, 200)} is not CDR with a ros2msg schema")
                if schema.name not in types.typestore.types and not _register_schema(types, schema):
                    continue  # a foreign type we cannot decode: not one of ours, skip it
                try:
                    msg = types.typestore.deserialize_cdr(rec.data, schema.name)
                except Exception as err:
                    if strict is None or channel.topic in strict:
                        raise
                    if channel.topic not in skipped:
                        skipped.add(channel.topic)
                        log.warning(
                            "%s: a message on %s does not deserialise (%s); skipping such messages of that topic",
                            path,
                            bounded(channel.topic, 200),
                            type(err).__name__,
                        )
                    continue
                n += 1
                yield BagMessage(channel.topic, schema.name, int(rec.log_time), msg, len(rec.data), channel.metadata)
        except BagError:
            raise
        except McapOverLimit as err:
            raise BagError(f"{path}: MCAP beyond the reader's limits after {n} readable messages ({err})") from err
        except Exception as err:
            why = str(err) if isinstance(err, McapDamage) else f"{type(err).__name__}: {str(err)[:300]}"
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
    objects: str = "initial_poses",
) -> Iterator[BagFrame]:
    """Input frames grouped by header stamp, in stamp order of completion; ``objects`` is the objects input
    (``inputs.objects``): the ``initial_poses`` role is read from its topic and type (:func:`bag_topics`).

    A frame is yielded once a message with a later stamp arrives (or at the end), complete or not: a frame
    missing e.g. its camera_info is still yielded so that the caller can report it. Messages of other
    topics (e.g. /tf_static) go to ``on_other`` in file order when given (one pass over the file). Raises
    :class:`BagError` after the last complete frame of a damaged bag, and when more than
    :data:`MAX_PENDING_FRAMES` frames (or :data:`MAX_PENDING_BYTES`) would wait for their messages.
    """
    path = Path(path)
    topics = topics or bag_topics(objects)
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
    for bm in iter_messages(path, None if on_other is not None else role_of, types, required=role_of):
        if bm.topic not in role_of:
            if on_other is not None:
                on_other(bm)
            continue
        role = role_of[bm.topic]
        if bm.typename != role_type(role, objects):  # a wrong schema would otherwise fail far from the cause
            yield from flush(None)
            raise BagError(
                f"{path}: topic {bm.topic} carries {bounded(bm.typename, 200)}, expected {role_type(role, objects)} "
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
        other = next(o for o in contract.OBJECT_INPUTS if o != objects)
        no_objects = topics.get(contract.INITIAL_POSES_ROLE) in missing
        hint = f"; objects on /{other}? set inputs.objects: {other}" if no_objects else ""
        raise BagError(f"{path}: no messages on required topic(s) {missing} (every frame lacks them){hint}")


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
