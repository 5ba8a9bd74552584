"""Where the node's frames are refined: one :class:`Worker` interface, two implementations.

- :class:`ThreadWorker` (``refiner.worker: thread``, and whenever the node is given a registry or backend object):
  the pipeline runs in the node's own process, on the caller's thread; outputs are message objects.
- :class:`ProcessWorker` (``refiner.worker: process``, the default): the pipeline runs in a spawned worker
  process, so that CPU-heavy backends never starve the node's executor; outputs are CDR bytes (published raw),
  except ``/diagnostics``, decoded here so that the node can add its counters.

Both build their pipeline with :func:`spore_ros.pipeline.make_pipeline` from the node's
:class:`~spore_ros.params.NodeParams` and node name, and both reset it themselves when ``epoch`` (the number of
synchroniser resets, i.e. clock jumps backwards) changes, before refining that frame.

Why a process: Open3D ICP, numpy and torch hold the GIL for long stretches. In a worker *thread* they kept the
executor thread from taking messages, so the middleware's KEEP_LAST reader queues overflowed and frames were
lost before any callback saw them (bench/soak.py: 651 of 2400). A process has its own interpreter and GIL; the
node's thread that waits for it sits in ``Connection.poll`` (GIL released).

Protocol over one ``multiprocessing`` pipe ('spawn' context: a fresh interpreter, no forked rclpy / DDS state):

- child -> parent once at start: ``("ready", info)`` (see :meth:`Worker.start`) or ``("error", text)``;
- parent -> child per frame: ``("frame", epoch, [cdr_depth, cdr_info, cdr_masks, cdr_poses])`` (the four
  input messages of ``params.inputs`` (:func:`msg_bridge.contract.inputs`) serialised to CDR bytes by rclpy);
- child -> parent per frame: ``("result", WorkerReply)``, whose outputs are CDR bytes per output topic;
- parent -> child ``("stop",)`` or a closed pipe ends the child.

The child builds its pipeline once (startup) and keeps it across frames (out-of-order checks, marker geometry
cache).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

from msg_bridge.contract import INITIAL_POSES, MASKS, NODE_NAME, OUTPUTS, TOPIC_DIAGNOSTICS
from spore_core.refiner_api import RejectReason

#: environment variables the OpenMP runtime (Open3D) and the BLAS libraries read when they load
THREAD_ENV_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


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


class WorkerDied(RuntimeError):
    """The worker process exited (crash, OOM kill, signal) while a frame was in it, or could not start."""


class WorkerTimeout(WorkerDied):
    """The worker process was still refining a frame after the frame budget (``refiner.frame_timeout_s``) and was
    killed; it is respawned like a dead one."""


class WorkerStopped(RuntimeError):
    """:meth:`Worker.process` or :meth:`Worker.start` was abandoned because the worker is closing."""


class Worker(Protocol):
    """What the node needs from a refinement worker. :meth:`process` has one caller (the node's keep-latest
    thread); :meth:`close` may be called from any thread.

    Attributes:
        mode: ``refiner.worker`` value of this implementation ("process" or "thread").
        starts: worker processes started so far (0: no process, the thread worker).
    """

    mode: str
    starts: int

    @property
    def pid(self) -> int | None:
        """Process id refining the frames (None: no process running)."""

    @property
    def exitcode(self) -> int | None:
        """Exit code of a worker process that has exited, else None."""

    def alive(self) -> bool:
        """Ready to refine (False: not started yet, or its process died)."""

    def start(self) -> dict[str, Any]:
        """(Re)build the pipeline; returns ``{"backend", "objects", "registry", "threads"}`` (backend name, object
        models, resolved ``objects.registry`` or "" when given as an object, torch threads or 0).

        Raises:
            ValueError: bad registry, backend or weights. WorkerDied: a process that did not start.
            WorkerStopped: :meth:`close` was called.
        """

    def process(self, msgs: Sequence[Any], epoch: int) -> WorkerReply:
        """Refine one frame (the four rclpy input messages); ``epoch`` changes reset the pipeline first.

        Raises:
            WorkerDied: the worker process died with the frame. WorkerStopped: :meth:`close` was called.
        """

    def close(self, timeout_s: float = 0.5) -> None:
        """Stop: a running :meth:`process` is abandoned (WorkerStopped) within ``timeout_s`` or so."""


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
            threads=params.worker_threads,
            frame_timeout_s=float(getattr(params, "frame_timeout_s", 0.0)),
        )


def _torch_threads() -> int:
    """torch's intra-op thread count in this process (0 when torch is not loaded)."""
    import sys

    torch = sys.modules.get("torch")
    return int(torch.get_num_threads()) if torch is not None else 0


class _FrameRunner:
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

        p = config.params
        spec = resolve_registry(p.registry) if registry is None else ""
        self.pipeline = make_pipeline(p, config.node_name, registry=registry, backend=backend)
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

    def run(self, msgs: Sequence[Any], epoch: int) -> WorkerReply:
        """One frame; never raises (a failure to decode or build outputs is an ``internal_error`` reply)."""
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


class ThreadWorker:
    """The pipeline in this process, run on the calling thread (``refiner.worker: thread``).

    Args:
        config: what to build (``nice`` / ``threads`` do not apply: this is the node's own process).
        registry, backend: objects to use instead of the ones ``config.params`` names.
    """

    mode = "thread"
    starts = 0  # no worker process, ever

    def __init__(self, config: WorkerConfig, *, registry: Any = None, backend: Any = None) -> None:
        self.config = config
        self._registry, self._backend = registry, backend
        self._runner: _FrameRunner | None = None
        self._closing = threading.Event()
        self.info: dict[str, Any] = {}

    @property
    def pid(self) -> int | None:
        return os.getpid() if self._runner is not None else None

    @property
    def exitcode(self) -> int | None:
        return None

    def alive(self) -> bool:
        return self._runner is not None

    def start(self) -> dict[str, Any]:
        if self._closing.is_set():
            raise WorkerStopped("closing")
        if self._runner is None:
            self._runner = _FrameRunner(self.config, self._registry, self._backend)
            self.info = dict(self._runner.info)
        return self.info

    def process(self, msgs: Sequence[Any], epoch: int) -> WorkerReply:
        if self._closing.is_set():
            raise WorkerStopped("closing")
        if self._runner is None:
            raise WorkerDied("thread worker was not started")
        reply = self._runner.run(msgs, epoch)
        if self._closing.is_set():  # closed while refining: the result is dropped with the publishers
            raise WorkerStopped("closing")
        budget = self.config.frame_timeout_s
        reply.late = budget > 0 and reply.refine_ms > budget * 1e3  # a thread cannot be killed: counted late
        return reply

    def close(self, timeout_s: float = 0.5) -> None:
        self._closing.set()


def _child_setup(config: WorkerConfig) -> None:
    # Ctrl-C reaches the whole process group; the parent decides when the worker ends (stop / terminate)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if config.nice > 0:
        os.nice(config.nice)
    if config.threads > 0:  # Open3D (OpenMP) loads with the backend, after this; torch is set explicitly
        for var in THREAD_ENV_VARS:
            os.environ[var] = str(config.threads)
        import torch

        torch.set_num_threads(config.threads)


def _child_main(conn: Any, config: WorkerConfig) -> None:
    """Worker process entry point (module level: 'spawn' pickles it by name)."""
    try:
        _child_setup(config)
        from rclpy.serialization import deserialize_message, serialize_message

        runner = _FrameRunner(config, decode=deserialize_message, encode=serialize_message)
    except Exception as err:  # noqa: BLE001 - reported to the parent, which turns it into a start-up error
        conn.send(("error", f"{type(err).__name__}: {err}"))
        conn.close()
        return
    conn.send(("ready", runner.info))
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):  # the parent is gone
            return
        if msg[0] == "stop":
            return
        _, epoch, blobs = msg
        try:
            conn.send(("result", runner.run(blobs, epoch)))
        except (BrokenPipeError, OSError):
            return


class ProcessWorker:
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

    mode = "process"

    def __init__(
        self,
        config: WorkerConfig,
        *,
        start_timeout_s: float = 180.0,
        poll_s: float = 0.05,
        log: Callable[[str], None] | None = None,
    ) -> None:
        if start_timeout_s <= 0 or poll_s <= 0:
            raise ValueError(f"start_timeout_s and poll_s must be > 0, got {start_timeout_s}, {poll_s}")
        self.config = config
        self.start_timeout_s = float(start_timeout_s)
        self.poll_s = float(poll_s)
        self._log = log or (lambda text: None)
        self._ctx = mp.get_context("spawn")
        self._closing = threading.Event()
        # a frame is megabytes, written in pieces: the shutdown's "stop" written meanwhile from another thread
        # would land inside it and the child would unpickle garbage. One writer at a time.
        self._send_lock = threading.Lock()
        self._proc: Any = None
        self._conn: Any = None
        self.starts = 0
        self.info: dict[str, Any] = {}
        from spore_ros.node.counters import WorkerTotals  # here: the child imports this module before numpy

        self._totals = WorkerTotals()  # the pipeline's lifetime counts go on over respawns

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    @property
    def exitcode(self) -> int | None:
        """Negative: killed by that signal."""
        return None if self._proc is None else self._proc.exitcode

    def alive(self) -> bool:
        return self._proc is not None and self._proc.is_alive()

    def start(self) -> dict[str, Any]:
        """Spawn the child and wait until it has built its pipeline (see :meth:`Worker.start`)."""
        if self._closing.is_set():
            raise WorkerStopped("closing")
        self._kill()
        parent, child = self._ctx.Pipe(duplex=True)
        proc = self._ctx.Process(target=_child_main, args=(child, self.config), name="spore-refine-worker", daemon=True)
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
        """Refine one frame in the child; blocks until its reply. A dead child is not restarted here."""
        from rclpy.serialization import deserialize_message, serialize_message

        if self._closing.is_set():
            raise WorkerStopped("closing")
        if not self.alive():
            raise WorkerDied("worker process is not running")
        reply = self._exchange([None if m is None else serialize_message(m) for m in msgs], epoch)
        # outputs stay CDR bytes (published raw): turning a mesh MarkerArray back into Python objects here would
        # hold this process's GIL for tens of ms per frame, time the executor needs for taking input messages.
        # Only /diagnostics is decoded, for the node's counters and the earlier children's counts.
        if TOPIC_DIAGNOSTICS in reply.outputs:
            from msg_bridge.types import RCLPY_TYPES

            cls = RCLPY_TYPES.cls(OUTPUTS[TOPIC_DIAGNOSTICS])
            diag = reply.outputs[TOPIC_DIAGNOSTICS] = deserialize_message(reply.outputs[TOPIC_DIAGNOSTICS], cls)
            self._totals.add_earlier(diag, self.config.node_name, self.starts, RCLPY_TYPES)
        return reply

    def _exchange(self, blobs: list[bytes | None], epoch: int) -> WorkerReply:
        proc, conn = self._proc, self._conn
        budget = self.config.frame_timeout_s
        deadline = time.monotonic() + budget if budget > 0 else float("inf")
        try:
            with self._send_lock:
                conn.send(("frame", int(epoch), blobs))
            while not conn.poll(self.poll_s):
                if self._closing.is_set():
                    raise WorkerStopped("closing")
                if not proc.is_alive():
                    break
                if time.monotonic() > deadline:
                    self._kill()
                    raise WorkerTimeout(
                        f"frame not refined within refiner.frame_timeout_s = {budget:g} s: worker "
                        f"process {proc.pid} killed"
                    )
            _, reply = conn.recv()
        except (EOFError, OSError, BrokenPipeError) as err:
            if self._closing.is_set():
                raise WorkerStopped("closing") from err
            proc.join(1.0)
            raise WorkerDied(f"worker process {proc.pid} died while refining (exit code {proc.exitcode})") from err
        return reply

    def close(self, timeout_s: float = 0.5) -> None:
        """Ask the child to leave, then terminate / kill it if it is still busy after ``timeout_s``."""
        self._closing.set()
        proc, conn = self._proc, self._conn
        if proc is None:
            return
        budget = max(0.0, timeout_s)
        deadline = time.monotonic() + budget
        if self._send_lock.acquire(timeout=budget):  # else a frame send is stuck: terminate
            try:
                conn.send(("stop",))
            except (OSError, BrokenPipeError):
                pass
            finally:
                self._send_lock.release()
        proc.join(max(0.0, deadline - time.monotonic()))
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


def make_worker(
    mode: str,
    params: Any,
    node_name: str,
    *,
    registry: Any = None,
    backend: Any = None,
    log: Callable[[str], None] | None = None,
) -> Worker:
    """The worker of ``refiner.worker`` ``mode`` ("process" or "thread"); objects given (``registry``,
    ``backend``) live in this process, so either one means a :class:`ThreadWorker`. Not started yet."""
    config = WorkerConfig.of(params, node_name)
    if mode == "thread" or registry is not None or backend is not None:
        return ThreadWorker(config, registry=registry, backend=backend)
    if mode != "process":
        raise ValueError(f"refiner.worker must be 'process' or 'thread', got {mode!r}")
    return ProcessWorker(config, log=log)
