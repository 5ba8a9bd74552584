"""Writing MCAP bags of refiner inputs and outputs (the format :mod:`spore_ros.tools.bag_io` describes and reads):
:class:`BagWriter` (one bag, written atomically: a temporary file beside the target, renamed when complete; or a
rosbag2 bag folder) and :func:`write_frames` (frames with their metadata records and ``/tf_static``).

Every channel carries rosbag2's ``offered_qos_profiles`` and ``topic_type_hash`` and every bag a ``rosbag2``
metadata record (:mod:`spore_ros.tools.rosbag2_meta`), so that ``ros2 bag play`` offers each topic with the QoS of
the node's contract. The summary holds the schemas, channels, statistics (message counts per channel, start and
end times), chunk indexes with message indexes, and the metadata index."""

from __future__ import annotations

import itertools
import json
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from msg_bridge.camera_info import K_to_camera_info
from msg_bridge.headers import make_header
from msg_bridge.images import depth_to_image, labels_to_image
from msg_bridge.poses import make_static_transform, matrices_to_pose_array
from msg_bridge.types import MsgTypes, rosbags_types
from spore_core.frame import Frame
from spore_core.geometry import make_pose
from spore_ros.tools.bag_io import BAG_TOPICS, BagError, BagFrame, BagWriteError
from spore_ros.tools.output_paths import (
    BAG_FOLDER_MARK,
    AtomicFile,
    AtomicFolder,
    OutputError,
    cannot_write,
    write_text_atomic,
)
from spore_ros.tools.rosbag2_meta import ROSBAG2_RECORD, TopicRecord, metadata_yaml, topic_profiles, type_hash

CAMERA_BODY_FRAME = "camera_link"
# REP 103: optical z forward, x right, y down, expressed in the body frame (x forward, y left, z up)
R_BODY_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


class BagWriter:
    """Write rosbags messages to one MCAP file (zstd chunks), or with ``folder`` to a rosbag2 bag folder
    (``<path>/<name>_0.mcap`` and ``metadata.yaml``, rosbag2's layout: ``ros2 bag play <path>``). Use as a
    context manager.

    The bag is written as ``<path>.tmp`` beside the target (:class:`spore_ros.tools.output_paths.AtomicFile`) and
    renamed over it when the ``with`` block ends, so a killed writer leaves the previous file intact. On an
    exception inside the block the temporary file is removed, unless ``keep_partial``: then it is finished
    (summary written) and renamed too, so what was written stays readable (the writer's metadata should say it is
    partial). A target that is a folder or not a regular file, or one that cannot be written, is a
    :class:`BagError` naming the path and the reason. A ``folder`` is written as ``<path>.tmp/`` and renamed
    into place the same way (:class:`spore_ros.tools.output_paths.AtomicFolder`: it replaces an empty folder or a
    previous bag only).
    """

    def __init__(
        self,
        path: str | Path,
        types: MsgTypes | None = None,
        chunk_size: int = 512 << 10,
        keep_partial: bool = False,
        folder: bool = False,
    ) -> None:
        from mcap.writer import CompressionType, IndexType, Writer

        self.path = Path(path)
        self.keep_partial = keep_partial
        self.types = types or rosbags_types()
        if self.types.kind != "rosbags":
            raise ValueError("BagWriter serialises with a rosbags typestore; pass rosbags_types(...)")
        self._folder: AtomicFolder | None = None
        try:
            self._folder = AtomicFolder(self.path) if folder else None
            # a bag folder holds <name>_0.mcap, as rosbag2 names the first file of a bag folder <name>
            mcap = self._folder.tmp / f"{self._folder.target.name}_0.mcap" if self._folder else self.path
            self._out = AtomicFile(mcap)
        except OutputError as err:
            if self._folder is not None:
                self._folder.discard()
            raise BagWriteError(str(err)) from err
        self._fh = self._out.fh
        self._writer = Writer(
            self._fh,
            chunk_size=chunk_size,
            compression=CompressionType.ZSTD,
            index_types=IndexType.ALL,
            use_chunking=True,
            use_statistics=True,
            use_summary_offsets=True,
        )
        self._writer.start(profile="ros2", library="spore_ros.tools.bag_io")
        self._writer.add_metadata(*ROSBAG2_RECORD)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, tuple[int, TopicRecord]] = {}
        self._log_times: list[int] = []  # [first, last] log time written, ns
        self._closed = False

    def _channel(self, topic: str, typename: str, recorded: dict[str, str] | None) -> tuple[int, TopicRecord]:
        if topic in self._channels:
            cid, rec = self._channels[topic]
            if rec.typename != typename:
                raise BagError(f"{self.path}: topic {topic} already has type {rec.typename}, not {typename}")
            return cid, rec
        if typename not in self._schemas:
            # ros_version=2: ROS 2 ``ros2msg`` text (builtin_interfaces/Time, not ROS 1 ``time``), as mcap_ros2,
            # Foxglove and ros2 bag expect; rosbags' default is the ROS 1 spelling
            msgdef, _ = self.types.typestore.generate_msgdef(typename, ros_version=2)
            self._schemas[typename] = self._writer.register_schema(typename, "ros2msg", msgdef.encode())
        # the hash needs what the schema text needed (every nested type known), so it cannot fail after it
        digest = type_hash(self.types.typestore, typename)
        rec = TopicRecord(topic, typename, digest, topic_profiles(topic, recorded))
        cid = self._writer.register_channel(topic, "cdr", self._schemas[typename], rec.channel_metadata())
        self._channels[topic] = (cid, rec)
        return cid, rec

    def write(
        self,
        topic: str,
        msg: Any,
        log_time_ns: int,
        typename: str | None = None,
        recorded: dict[str, str] | None = None,
    ) -> None:
        """Serialise ``msg`` (a rosbags message; type from ``msg.__msgtype__`` unless given) at ``log_time_ns``.
        ``recorded``: the channel metadata of the bag it comes from (its QoS is kept for a topic outside the
        node's contract)."""
        typename = typename or getattr(msg, "__msgtype__", None)
        if typename is None:
            raise ValueError(f"cannot tell the message type of {type(msg).__name__}; pass typename")
        data = self.types.typestore.serialize_cdr(msg, typename)
        cid, rec = self._channel(topic, typename, recorded)
        t = int(log_time_ns)
        try:
            self._writer.add_message(cid, t, bytes(data), t)
        except OSError as err:
            raise BagWriteError(f"{self.path}: cannot write: {err.strerror or err}") from err
        rec.count += 1
        self._log_times = [min(self._log_times[0], t), max(self._log_times[1], t)] if self._log_times else [t, t]

    def add_metadata(self, name: str, data: dict[str, Any]) -> None:
        """A metadata record (values converted with ``str``)."""
        self._writer.add_metadata(name, {str(k): str(v) for k, v in data.items()})

    def close(self, keep: bool = True) -> None:
        """Finish the bag and rename it over the target (``keep``), or remove it (the target left as it was)."""

        if self._closed:
            return
        self._closed = True
        if not keep:
            self._discard()
            return
        try:
            self._writer.finish()
        except OSError as err:
            self._discard()
            raise BagWriteError(cannot_write(self.path, err)) from err
        try:
            self._out.commit()
            if self._folder is not None:
                first, last = self._log_times or [0, 0]
                topics = [rec for _, rec in self._channels.values()]
                text = metadata_yaml(self._out.target.name, topics, first, last)
                write_text_atomic(self._folder.tmp / BAG_FOLDER_MARK, text)
                self._folder.commit()
        except OutputError as err:
            self._discard()
            raise BagWriteError(str(err)) from err

    def _discard(self) -> None:
        self._out.discard()
        if self._folder is not None:
            self._folder.discard()

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, exc_type: Any, *exc: Any) -> None:
        self.close(keep=exc_type is None or self.keep_partial)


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
