"""What both refinement workers (:mod:`spore_ros.node.worker`) run: :class:`FrameRunner`, a pipeline and how
messages get in and out of it, built from a :class:`WorkerConfig`, answering each frame with a
:class:`WorkerReply`. Dynamic parameters changed at run time reach it through :meth:`FrameRunner.set_params` and
are taken between two frames.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from msg_bridge.contract import INITIAL_POSES, MASKS, NODE_NAME
from spore_core.refiner_api import RejectReason


@dataclass
class WorkerReply:
    """Outcome of one frame.

    Attributes:
        ok: the frame was refined.
        reason, detail: rejection reason (:class:`spore_core.refiner_api.RejectReason`) and message when not ok.
        stamp_ns: depth stamp, nanoseconds (0 when unknown).
        refine_ms: wall time of ``RefinePipeline.process``, milliseconds.
        outputs: output topic -> message (``RefinePipeline.build_outputs``): message objects, or CDR bytes from
            the worker process (``/diagnostics`` always a message object once it reaches the node).
        late: the frame took longer than the frame budget (thread worker: it could not be stopped).
    """

    ok: bool
    reason: str | None
    detail: str
    stamp_ns: int
    refine_ms: float
    outputs: dict[str, Any]
    late: bool = False


@dataclass(frozen=True)
class WorkerConfig:
    """What a worker builds (picklable: the worker process gets it).

    Attributes:
        params: the node's parameters (registry, backend, device, weights, limits, outputs).
        node_name: name of the node's own diagnostic status.
        nice: added to the child's scheduling niceness (0..19): on a saturated machine the node's middleware
            threads, which must keep acknowledging incoming messages, win over refinement.
        threads: threads of the child's numeric libraries (0 = their defaults): torch.set_num_threads, and the
            OpenMP / BLAS environment, which Open3D's OpenMP runtime reads when the backend loads it.
        frame_timeout_s: per-frame budget, seconds (0 = none): a process worker past it is killed
            (:class:`WorkerTimeout`); a thread worker's reply is marked ``late``.
    """

    params: Any  # spore_ros.params.NodeParams (not imported here: the child's environment is set up first)
    node_name: str = NODE_NAME
    nice: int = 0
    threads: int = 0
    frame_timeout_s: float = 0.0

    @classmethod
    def of(cls, params: Any, node_name: str) -> WorkerConfig:
        """The config of node parameters ``params`` (``refiner.worker_nice`` / ``worker_threads`` /
        ``frame_timeout_s``)."""
        return cls(
            params,
            node_name,
            nice=params.worker_nice,
            threads=library_threads(params.worker_threads),
            frame_timeout_s=float(getattr(params, "frame_timeout_s", 0.0)),
        )


def library_threads(worker_threads: int) -> int:
    """The numeric libraries' thread count of ``refiner.worker_threads``: N > 0 as given; 0 (automatic) half the
    cores this process may run on, at least 1 (bench/results/soak_threads.json: on 2 cores shared with a busy
    process, 2 threads refined 0.48 frames/s, 1 thread 2.2; alone 3.1 and 3.0); -1 the libraries' own default (all
    cores), given as 0 (:attr:`WorkerConfig.threads`)."""
    if worker_threads > 0:
        return int(worker_threads)
    if worker_threads < 0:
        return 0
    return max(1, len(os.sched_getaffinity(0)) // 2)


def _torch_threads() -> int:
    """torch's intra-op thread count in this process (0 when torch is not loaded)."""
    import sys

    torch = sys.modules.get("torch")
    return int(torch.get_num_threads()) if torch is not None else 0


class FrameRunner:
    """A pipeline, the epoch it last saw, and how messages get in and out (shared by both workers)."""

    def __init__(
        self,
        config: WorkerConfig,
        registry: Any = None,
        backend: Any = None,
        decode: Callable[[Any, type], Any] | None = None,
        encode: Callable[[Any], Any] | None = None,
    ) -> None:
        from msg_bridge.types import RCLPY_TYPES
        from spore_ros.params import resolve_registry
        from spore_ros.pipeline import make_pipeline

        p = self.params = config.params
        self.node_name = config.node_name
        spec = resolve_registry(p.registry) if registry is None else ""
        self.pipeline = make_pipeline(p, config.node_name, registry=registry, backend=backend)
        self._changes: dict[str, Any] = {}  # dynamic parameters changed since the last frame
        self._changes_lock = threading.Lock()
        self.types = RCLPY_TYPES
        inputs = list(p.inputs.values())  # then a late detection's mask and objects (tracking on)
        self.classes = [RCLPY_TYPES.cls(t) for t in (*inputs, inputs[MASKS], inputs[INITIAL_POSES])]
        self._decode = decode
        self._encode = encode
        self.epoch = 0
        # RefinePipeline keeps what it was built from; fall back to the parameters if that ever changes
        backend_obj = getattr(self.pipeline, "refiner", None)
        objects = getattr(self.pipeline, "registry", None)
        self.info = {
            "backend": str(getattr(backend_obj, "name", p.backend)),
            "objects": len(objects) if objects is not None else 0,
            "registry": spec,
            "threads": _torch_threads(),
        }

    def set_params(self, changes: dict[str, Any]) -> None:
        """Dynamic parameters changed (ROS name -> value): taken at the start of the next :meth:`run`."""
        with self._changes_lock:
            self._changes.update(changes)

    def _retune(self) -> None:
        from spore_ros.params import with_values
        from spore_ros.pipeline import pipeline_params

        with self._changes_lock:
            changes, self._changes = self._changes, {}
        if changes:
            self.params = with_values(self.params, changes)
            self.pipeline.set_params(pipeline_params(self.params, self.node_name))

    def run(self, msgs: Sequence[Any], epoch: int) -> WorkerReply:
        """One frame; never raises (a failure to decode or build outputs is an ``internal_error`` reply)."""
        self._retune()
        if epoch != self.epoch:
            # stamps jumped back (looped bag): the pipeline must forget the old last stamp, and only the
            # worker may tell it, after the frame of the old epoch it may still have been refining
            self.pipeline.reset()
            self.epoch = epoch
        t0 = time.monotonic()
        try:
            if self._decode is not None:
                msgs = [None if m is None else self._decode(m, c) for m, c in zip(msgs, self.classes)]
            res = self.pipeline.process(*msgs)
            refine_ms = (time.monotonic() - t0) * 1e3
            outputs = {
                t: m if self._encode is None else self._encode(m)
                for t, m in self.pipeline.build_outputs(res, self.types).items()
                if m is not None
            }
            return WorkerReply(bool(res.ok), res.reason, str(res.detail), int(res.stamp_ns), refine_ms, outputs)
        except Exception as err:  # noqa: BLE001 - process() never raises; decoding / building still might
            return WorkerReply(False, RejectReason.INTERNAL_ERROR, f"worker: {type(err).__name__}: {err}", 0, 0.0, {})
