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
- parent -> child, between any two frames: ``("params", values)``, dynamic parameters changed at run time (ROS name
  -> value, :func:`spore_ros.params.with_values`), taken from the next frame on (no reply);
- parent -> child ``("stop",)`` or a closed pipe ends the child.

The child builds its pipeline once (startup) and keeps it across frames (out-of-order checks, marker geometry
cache).
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import signal
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from typing import Any, Protocol

from msg_bridge.contract import OUTPUTS, TOPIC_DIAGNOSTICS
from spore_ros.node.frame_runner import FrameRunner, WorkerConfig, WorkerReply

__all__ = ["ProcessWorker", "ThreadWorker", "Worker", "WorkerConfig", "WorkerDied", "WorkerReply", "make_worker"]

#: environment variables the OpenMP runtime (Open3D) and the BLAS libraries read when they load
THREAD_ENV_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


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

    def set_params(self, params: Any, changes: dict[str, Any]) -> None:
        """From the next frame on, refine with node parameters ``params``: those before with the dynamic parameters
        ``changes`` (ROS name -> value) changed. A respawned worker process starts with them too."""

    def close(self, timeout_s: float = 0.5) -> None:
        """Stop: a running :meth:`process` is abandoned (WorkerStopped) within ``timeout_s`` or so."""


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
        self._runner: FrameRunner | None = None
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
            self._runner = FrameRunner(self.config, self._registry, self._backend)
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

    def set_params(self, params: Any, changes: dict[str, Any]) -> None:
        self.config = replace(self.config, params=params, frame_timeout_s=float(params.frame_timeout_s))
        if self._runner is not None:
            self._runner.set_params(changes)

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

        runner = FrameRunner(config, decode=deserialize_message, encode=serialize_message)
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
        if msg[0] == "params":
            runner.set_params(msg[1])
            continue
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
        with self._send_lock:  # a set_params meanwhile reaches this child: in its config, or sent on its pipe
            parent, child = self._ctx.Pipe(duplex=True)
            args = (child, self.config)
            proc = self._ctx.Process(target=_child_main, args=args, name="spore-refine-worker", daemon=True)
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

    def set_params(self, params: Any, changes: dict[str, Any]) -> None:
        """Sent as ``("params", changes)``, queued behind a frame being refined; a child that is not running gets
        them with its config when it is (re)started."""
        self.config = replace(self.config, params=params, frame_timeout_s=float(params.frame_timeout_s))
        with self._send_lock:
            conn = self._conn
            if conn is not None:
                with contextlib.suppress(OSError):  # died (BrokenPipeError): the respawn takes the new config
                    conn.send(("params", dict(changes)))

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
