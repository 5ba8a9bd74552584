"""Refinement in a spawned worker process, so that CPU-heavy backends never starve the node's executor.

Why a process: Open3D ICP, numpy and torch hold the GIL for long stretches. In a worker *thread* they kept the
executor thread from taking messages, so the middleware's KEEP_LAST reader queues overflowed and frames were
lost before any callback saw them (bench/soak.py: 651 of 2400). A process has its own interpreter and GIL; the
node's thread that waits for it sits in ``Connection.poll`` (GIL released).

Protocol over one ``multiprocessing`` pipe ('spawn' context: a fresh interpreter, no forked rclpy / DDS state):

- child -> parent once at start: ``("ready", {"backend": name, "objects": n})`` or ``("error", text)``;
- parent -> child per frame: ``("frame", epoch, [cdr_depth, cdr_info, cdr_masks, cdr_poses])`` (the four
  input messages serialised to CDR bytes by rclpy);
- child -> parent per frame: ``("result", WorkerReply)``, whose outputs are CDR bytes per output topic;
- parent -> child ``("stop",)`` or a closed pipe ends the child.

The child loads the registry and backend once (startup) and keeps its :class:`RefinePipeline` across frames
(out-of-order checks, marker geometry cache). ``epoch`` changes when the node's synchroniser reset on a clock
jump; the child then resets its pipeline before that frame.
"""
from __future__ import annotations

import multiprocessing as mp
import os
import signal
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

#: input classes in synchroniser order, by import path (the child imports them itself)
_INPUT_CLASSES = (("sensor_msgs.msg", "Image"), ("sensor_msgs.msg", "CameraInfo"),
                  ("sensor_msgs.msg", "Image"), ("geometry_msgs.msg", "PoseArray"))


@dataclass(frozen=True)
class WorkerConfig:
    """What the child needs to build its pipeline (picklable).

    Attributes:
        registry: resolved ``objects.registry`` spec ("ycbv" or an absolute YAML path).
        backend: backend name (``pipeline.make_backend``).
        backend_kwargs: keyword arguments of ``make_backend`` (device, weights).
        pipeline: ``PipelineParams`` fields.
        nice: added to the child's scheduling niceness (0..19): on a saturated machine the node's middleware
            threads, which must keep acknowledging incoming messages, win over refinement.
        threads: threads of the child's numeric libraries (0 = their defaults): torch.set_num_threads, and the
            OpenMP / BLAS environment, which Open3D's OpenMP runtime reads when the backend loads it.
    """

    registry: str
    backend: str
    backend_kwargs: dict[str, Any] = field(default_factory=dict)
    pipeline: dict[str, Any] = field(default_factory=dict)
    nice: int = 0
    threads: int = 0


#: environment variables the OpenMP runtime (Open3D) and the BLAS libraries read when they load
THREAD_ENV_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


@dataclass
class WorkerReply:
    """Outcome of one frame in the child.

    Attributes:
        ok: the frame was refined.
        reason, detail: rejection reason code (``pipeline.REASONS``) and message when not ok.
        stamp_ns: depth stamp, nanoseconds (0 when unknown).
        refine_ms: wall time of ``RefinePipeline.process`` in the child, milliseconds.
        outputs: output topic -> CDR-serialised message (``RefinePipeline.build_outputs``).
    """

    ok: bool
    reason: str | None
    detail: str
    stamp_ns: int
    refine_ms: float
    outputs: dict[str, bytes]


class WorkerDied(RuntimeError):
    """The worker process exited (crash, OOM kill, signal) while a frame was in it, or could not start."""


class WorkerStopped(RuntimeError):
    """:meth:`ProcessRefiner.process` was abandoned because the refiner is closing."""


def _import_class(module: str, name: str) -> type:
    import importlib

    return getattr(importlib.import_module(module), name)


def _torch_threads() -> int:
    """torch's intra-op thread count in this process (0 when torch is not loaded)."""
    import sys

    torch = sys.modules.get("torch")
    return int(torch.get_num_threads()) if torch is not None else 0


def _child_main(conn: Any, config: WorkerConfig) -> None:
    """Worker process entry point (module level: 'spawn' pickles it by name)."""
    # Ctrl-C reaches the whole process group; the parent decides when the worker ends (stop / terminate)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if config.nice > 0:
        os.nice(config.nice)
    if config.threads > 0:  # Open3D (OpenMP) loads with the backend below, after this; torch is set explicitly
        for var in THREAD_ENV_VARS:
            os.environ[var] = str(config.threads)
    try:
        if config.threads > 0:
            import torch

            torch.set_num_threads(config.threads)
        from rclpy.serialization import deserialize_message, serialize_message

        from msg_bridge.types import RCLPY_TYPES
        from spore_core.objects.model_io import load_registry

        from spore_ros.pipeline import PipelineParams, RefinePipeline, make_backend

        registry = load_registry(config.registry)
        backend = make_backend(config.backend, registry, **config.backend_kwargs)
        pipeline = RefinePipeline(registry, backend, PipelineParams(**config.pipeline))
        classes = [_import_class(m, n) for m, n in _INPUT_CLASSES]
    except Exception as err:  # noqa: BLE001 - reported to the parent, which turns it into a start-up error
        conn.send(("error", f"{type(err).__name__}: {err}"))
        conn.close()
        return
    conn.send(("ready", {"backend": str(getattr(backend, "name", config.backend)), "objects": len(registry),
                         "threads": _torch_threads()}))
    epoch = 0
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):  # the parent is gone
            return
        if msg[0] == "stop":
            return
        _, frame_epoch, blobs = msg
        if frame_epoch != epoch:
            pipeline.reset()
            epoch = frame_epoch
        t0 = time.monotonic()
        try:
            msgs = [None if b is None else deserialize_message(b, c) for b, c in zip(blobs, classes)]
            res = pipeline.process(*msgs)
            refine_ms = (time.monotonic() - t0) * 1e3
            outputs = {t: serialize_message(m) for t, m in pipeline.build_outputs(res, RCLPY_TYPES).items()
                       if m is not None}
            reply = WorkerReply(bool(res.ok), res.reason, str(res.detail), int(res.stamp_ns), refine_ms, outputs)
        except Exception as err:  # noqa: BLE001 - process() never raises; decoding / building still might
            reply = WorkerReply(False, "internal_error", f"worker: {type(err).__name__}: {err}", 0, 0.0, {})
        try:
            conn.send(("result", reply))
        except (BrokenPipeError, OSError):
            return


class ProcessRefiner:
    """Parent side of the worker process: start it, hand it frames one at a time, restart it when it dies.

    Not thread-safe for :meth:`process` (one caller: the node's keep-latest worker thread); :meth:`close` may
    be called from any thread and makes a running :meth:`process` raise :class:`WorkerStopped` within
    ``poll_s``.

    Args:
        config: what the child builds.
        start_timeout_s: how long a (re)start may take (imports, registry, backend), seconds.
        poll_s: how often a waiting :meth:`process` checks for shutdown and for a dead child, seconds.
        log: ``log(text)`` for starts and deaths (e.g. a ROS logger's ``info``).
    """

    def __init__(self, config: WorkerConfig, *, start_timeout_s: float = 180.0, poll_s: float = 0.05,
                 log: Callable[[str], None] | None = None) -> None:
        if start_timeout_s <= 0 or poll_s <= 0:
            raise ValueError(f"start_timeout_s and poll_s must be > 0, got {start_timeout_s}, {poll_s}")
        self.config = config
        self.start_timeout_s = float(start_timeout_s)
        self.poll_s = float(poll_s)
        self._log = log or (lambda text: None)
        self._ctx = mp.get_context("spawn")
        self._closing = threading.Event()
        self._proc: Any = None
        self._conn: Any = None
        self.starts = 0
        self.info: dict[str, Any] = {}

    @property
    def pid(self) -> int | None:
        """Process id of the running child, or None."""
        return None if self._proc is None else self._proc.pid

    @property
    def exitcode(self) -> int | None:
        """Exit code of the child once it has exited (negative: killed by that signal), else None."""
        return None if self._proc is None else self._proc.exitcode

    def alive(self) -> bool:
        return self._proc is not None and self._proc.is_alive()

    def start(self) -> dict[str, Any]:
        """Spawn the child and wait until it has built its pipeline; returns its ready info.

        Raises:
            ValueError: the child could not build the pipeline (bad registry, backend, weights): its message.
            WorkerDied: the child exited or did not report within ``start_timeout_s``.
            WorkerStopped: :meth:`close` was called meanwhile.
        """
        self._kill()
        parent, child = self._ctx.Pipe(duplex=True)
        proc = self._ctx.Process(target=_child_main, args=(child, self.config), name="spore-refine-worker",
                                 daemon=True)
        proc.start()
        child.close()  # only the child holds that end now: its exit shows up as EOF here
        self._proc, self._conn = proc, parent
        self.starts += 1
        deadline = time.monotonic() + self.start_timeout_s
        while not parent.poll(self.poll_s):
            if self._closing.is_set():
                self._kill()
                raise WorkerStopped("closing")
            if not proc.is_alive() or time.monotonic() > deadline:
                code = proc.exitcode
                self._kill()
                raise WorkerDied(f"worker process did not start (exit code {code})")
        try:
            kind, payload = parent.recv()
        except (EOFError, OSError) as err:
            self._kill()
            raise WorkerDied(f"worker process exited during start (exit code {proc.exitcode})") from err
        if kind == "error":
            self._kill()
            raise ValueError(payload)
        self.info = dict(payload)
        self._log(f"refinement worker process {proc.pid} ready (start {self.starts})")
        return self.info

    def process(self, msgs: Sequence[Any], epoch: int) -> WorkerReply:
        """Refine one frame (four rclpy input messages) in the child; blocks until its reply.

        Raises:
            WorkerDied: the child died with the frame (it is not restarted here: call :meth:`start`).
            WorkerStopped: :meth:`close` was called meanwhile.
        """
        from rclpy.serialization import serialize_message

        if self._closing.is_set():
            raise WorkerStopped("closing")
        if not self.alive():
            raise WorkerDied("worker process is not running")
        blobs = [None if m is None else serialize_message(m) for m in msgs]
        proc, conn = self._proc, self._conn
        try:
            conn.send(("frame", int(epoch), blobs))
            while not conn.poll(self.poll_s):
                if self._closing.is_set():
                    raise WorkerStopped("closing")
                if not proc.is_alive():
                    break
            kind, reply = conn.recv()
        except (EOFError, OSError, BrokenPipeError) as err:
            if self._closing.is_set():
                raise WorkerStopped("closing") from err
            proc.join(1.0)
            raise WorkerDied(f"worker process {proc.pid} died while refining (exit code {proc.exitcode})") from err
        return reply

    def close(self, timeout_s: float = 0.5) -> None:
        """Stop the child: ask it to leave, then terminate / kill it if it is still busy after ``timeout_s``."""
        self._closing.set()
        proc, conn = self._proc, self._conn
        if proc is None:
            return
        try:
            conn.send(("stop",))
        except (OSError, BrokenPipeError):
            pass
        proc.join(max(0.0, timeout_s))
        self._kill()

    def _kill(self) -> None:
        proc, conn = self._proc, self._conn
        self._proc = self._conn = None
        if conn is not None:
            conn.close()
        if proc is None:
            return
        if proc.is_alive():
            proc.terminate()
            proc.join(0.3)
        if proc.is_alive():
            proc.kill()
            proc.join(0.3)
