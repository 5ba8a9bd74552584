"""The refiner node's bookkeeping, without ROS: what came in, what was refined, what was rejected and why.

Every frame in (a ``depth`` message, :meth:`NodeCounters.received`) ends as refined (:meth:`NodeCounters.refined`)
or rejected with a :class:`spore_core.refiner_api.RejectReason` (:meth:`NodeCounters.rejected`), so that
``frames_in == frames_refined + frames_rejected`` once the node is idle. :meth:`NodeCounters.summary` turns the
counters into the node status of ``/diagnostics`` (level, message, key -> value; the keys are
:data:`NODE_VALUES`); :func:`arrival_problem` says why a message is dropped on arrival (stale, or an image its
header already rejects), :func:`depth_rejection` names the reason of a depth image that left the synchroniser
without a set, :func:`merge_node_values` adds the node's values to a per-frame DiagnosticArray built by the pipeline.
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from msg_bridge.contract import CAMERA_INFO, DEPTH, INITIAL_POSES, INPUTS, MASKS, is_lifetime_value
from msg_bridge.diagnostics import ERROR, OK, WARN, node_status
from msg_bridge.headers import stamp_to_ns
from msg_bridge.images import ImageError, check_image_header
from spore_core.refiner_api import RejectReason
from spore_core.text import MAX_TEXT_CHARS, bounded

#: seconds of depth arrivals the input rate is computed over
RATE_WINDOW_S = 5.0
#: seconds of published frames the stamp-to-publish percentiles are computed over
LATENCY_WINDOW_S = 10.0
#: seconds a rejection stays on the node status as ``last_rejection.*`` (the counters stay for good)
LAST_REJECTION_TTL_S = 30.0
#: longest text derived from an input that the node publishes or logs (``last_rejection.detail``)
MAX_DETAIL_CHARS = MAX_TEXT_CHARS

#: key -> meaning of each value of the node status (:meth:`NodeCounters.summary`); ``<input>``, ``<reason>``,
#: ``<why>`` and ``<topic>`` stand for one key per input, rejection reason, discard reason and topic
NODE_VALUES: dict[str, str] = {
    "frames_in": "depth images received: every one ends refined or rejected",
    "frames_refined": "frames refined and published",
    "frames_rejected": "frames rejected, all reasons together (replaced included)",
    "frames_replaced": "frames replaced by a newer one while the worker was busy (rejected.replaced)",
    "input_rate_hz": f"depth images per second over the last {RATE_WINDOW_S:g} s",
    "latency_ms_mean": "mean ms from a matched set to its outputs",
    "latency_ms_last": "the same, of the last frame",
    "refine_ms_mean": "mean ms of the pipeline per frame",
    "worker_ms_mean": "mean ms the worker is busy per frame (frame sent, refined, outputs built and returned)",
    "stamp_latency_ms_p50": f"median of node clock at publish minus input stamp, over the last {LATENCY_WINDOW_S:g} s",
    "stamp_latency_ms_p99": "the same, 99th percentile",
    "frames_late": "frames refined after refiner.frame_timeout_s (thread worker, which cannot be stopped)",
    "sync_matched": "sets the synchroniser matched",
    "sync_resets": "times the synchroniser cleared its buffers because stamps jumped backwards",
    "worker": "worker mode: process or thread",
    "worker_starts": "times the worker was started",
    "worker_pid": "process id of the worker (0 with none)",
    "worker_deaths": "worker processes that died, with a frame or between frames",
    "frames_without_depth": "initial_poses that left the synchroniser with no depth image near their stamp",
    "received.<input>": "messages the subscription delivered (a publisher's count minus it: lost in transport)",
    "rejected.<reason>": "frames rejected for that reason",
    "lost.<input>.<why>": "messages of a non-depth input that left the synchroniser without a set",
    "dropped.<input>": "messages that left the synchroniser's queue without a set (overflow or passed over)",
    "qos_incompatible.<topic>": "incompatible-QoS incidents of the topic, with the policy",
    "silent_inputs": "inputs the watchdog finds silent, comma-separated",
    "short_inputs": "inputs with a publisher that delivered under 90 % of the messages expected over the last 5 s "
    "(what arrived plus what the middleware reported lost; for depth and masks at least the small inputs of the same "
    "frames), comma-separated topics",
    "qos.<input>": "the input subscription's reliability now, '(auto)' when it follows the publishers",
    "transport_lost.<input>": "messages the middleware reported lost on the input (a best-effort gap: a large image "
    "the publisher's shared-memory segment could not hold, or fragments dropped)",
    "last_rejection.reason": f"the last rejection's reason, for {LAST_REJECTION_TTL_S:g} s after it",
    "last_rejection.detail": f"its detail, cut to {MAX_DETAIL_CHARS} characters",
    "last_rejection.stamp_ns": "its depth stamp, ns",
}


def percentile(values: Sequence[float], q: float) -> float:
    """Nearest-rank ``q``-th percentile (0..100) of ``values``; NaN when there are none."""
    if not values:
        return float("nan")
    s = sorted(values)
    return float(s[min(len(s) - 1, int(round(q / 100.0 * (len(s) - 1))))])


def _mean(values: Sequence[float]) -> float:
    return float(sum(values) / len(values)) if values else 0.0


class NodeCounters:
    """Thread-safe counters of one node (every method takes the lock).

    Args:
        inputs: input names in synchroniser order (default :data:`msg_bridge.contract.INPUTS`).
        worker: worker mode reported as ``worker`` ("process" or "thread").
        clock: monotonic seconds (tests pass a fake one).
    """

    def __init__(
        self,
        inputs: Sequence[str] = tuple(INPUTS),
        worker: str = "process",
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.inputs = tuple(inputs)
        self.worker = worker
        self._clock = clock
        self._lock = threading.Lock()
        self.frames_in = 0
        self.frames_refined = 0
        self.rejections: collections.Counter[RejectReason] = collections.Counter()
        self.last_rejection: tuple[RejectReason, str, int] | None = None  # reason, detail (bounded), stamp_ns
        self.last_rejection_at = 0.0  # clock time of last_rejection
        self.frames_late = 0  # refined (thread worker) after refiner.frame_timeout_s
        self.lost_inputs: collections.Counter[str] = collections.Counter()  # non-depth inputs left unmatched
        self.received_by_input: collections.Counter[str] = collections.Counter()  # messages per input, delivered
        self.worker_deaths = 0
        self.depthless = 0  # initial_poses that left unmatched with no depth near their stamp
        self.arrivals: collections.deque[float] = collections.deque(maxlen=200)  # depth receive times, s
        self.latency_ms: collections.deque[float] = collections.deque(maxlen=100)
        self.refine_ms: collections.deque[float] = collections.deque(maxlen=100)
        self.worker_ms: collections.deque[float] = collections.deque(maxlen=100)
        # (clock time, now - header.stamp in ms) of each refined frame at publish
        self.stamp_latency: collections.deque[tuple[float, float]] = collections.deque(maxlen=2000)

    # ------------------------------------------------------------------------------------------ events
    def received(self, index: int) -> None:
        """A message of input ``index`` was delivered; a depth image is a frame in."""
        with self._lock:
            self.received_by_input[self.inputs[index]] += 1
            if index == DEPTH:
                self.frames_in += 1
                self.arrivals.append(self._clock())

    def refined(self, refine_ms: float, latency_ms: float, worker_ms: float | None = None) -> None:
        """A frame was refined: ``refine_ms`` in the pipeline, ``worker_ms`` in the worker in all (frame sent,
        refined, outputs built and returned: how long the worker is busy per frame), ``latency_ms`` from the
        matched set to its outputs."""
        with self._lock:
            self.frames_refined += 1
            self.refine_ms.append(float(refine_ms))
            self.worker_ms.append(float(refine_ms if worker_ms is None else worker_ms))
            self.latency_ms.append(float(latency_ms))

    def published(self, stamp_latency_ms: float) -> None:
        """A refined frame is being published ``stamp_latency_ms`` after its header stamp (node clock)."""
        with self._lock:
            self.stamp_latency.append((self._clock(), float(stamp_latency_ms)))

    def late(self) -> None:
        """A frame took longer than the frame budget but could not be stopped (thread worker)."""
        with self._lock:
            self.frames_late += 1

    def rejected(self, reason: RejectReason, detail: str, stamp_ns: int) -> None:
        """A frame was rejected for ``reason`` (``detail`` is bounded to :data:`MAX_DETAIL_CHARS`)."""
        with self._lock:
            reason = RejectReason(reason)
            self.rejections[reason] += 1
            self.last_rejection = (reason, bounded(detail, MAX_DETAIL_CHARS), int(stamp_ns))
            self.last_rejection_at = self._clock()

    def lost(self, index: int, why: str, missing: Sequence[int]) -> None:
        """A message of a non-depth input ``index`` left the synchroniser without a set (``why``, ``missing``
        as ``ApproximateTimeSync``'s ``on_discard``)."""
        with self._lock:
            self.lost_inputs[f"{self.inputs[index]}.{why}"] += 1
            if index == INITIAL_POSES and DEPTH in missing and why not in ("duplicate", "out_of_order"):
                # one initial_poses per frame: its depth image never reached this node (lost in transport, or
                # never sent). Not in frames_in, so counted on its own.
                self.depthless += 1

    def worker_died(self) -> None:
        with self._lock:
            self.worker_deaths += 1

    # ------------------------------------------------------------------------------------------ status
    def input_rate_hz(self) -> float:
        """Depth images per second over the last :data:`RATE_WINDOW_S` seconds (0 with fewer than two)."""
        with self._lock:
            return self._rate_locked()

    def _rate_locked(self) -> float:
        now = self._clock()
        recent = [t for t in self.arrivals if now - t <= RATE_WINDOW_S]
        if len(recent) > 1 and recent[-1] > recent[0]:
            return (len(recent) - 1) / (recent[-1] - recent[0])
        return 0.0

    def summary(
        self,
        sync_stats: Any,
        incidents: Mapping[str, tuple[int, str]],
        silent: Sequence[str],
        worker_starts: int = 0,
        worker_pid: int = 0,
        short: Sequence[str] = (),
        transport: Mapping[str, Any] | None = None,
    ) -> tuple[int, str, dict[str, Any]]:
        """The node status: (level, message, values).

        Args:
            sync_stats: the synchroniser's ``SyncStats`` (matched, resets, dropped per input).
            incidents: incompatible-QoS incidents, topic -> (count, policy) (``QosIncidents.snapshot``).
            silent: inputs the watchdog finds silent.
            worker_starts, worker_pid: of the refinement worker (0 when there is none).
            short: one line per input losing messages, ``"<topic>: ... <fix>"`` (``InputSubscriptions.short``).
            transport: ``qos.<input>`` and ``transport_lost.<input>`` values (``InputSubscriptions.values``).
        """
        with self._lock:
            values = self._values_locked(sync_stats, worker_starts, worker_pid)
            fresh = self._clock() - self.last_rejection_at <= LAST_REJECTION_TTL_S
            last = self.last_rejection if fresh else None  # one bad frame is not re-published for ever
        for name, n in zip(self.inputs, sync_stats.dropped):
            values[f"dropped.{name}"] = n
        for topic, (n, policy) in sorted(incidents.items()):
            values[f"qos_incompatible.{topic}"] = f"{n} ({policy})"
        values.update(transport or {})
        silent = sorted(silent)
        values["silent_inputs"] = ",".join(silent)
        values["short_inputs"] = ",".join(line.split(":", 1)[0] for line in short)
        if last is not None:
            values["last_rejection.reason"], values["last_rejection.detail"], values["last_rejection.stamp_ns"] = last
        if incidents:
            return ERROR, "incompatible QoS on " + ", ".join(sorted(incidents)), values
        if short:  # the loss and the fix: before "no input", which it explains
            return WARN, bounded("inputs losing messages: " + "; ".join(short), 2 * MAX_DETAIL_CHARS), values
        if silent:
            return WARN, "no input on " + ", ".join(silent), values
        if last is not None and last[0] != RejectReason.REPLACED:
            return WARN, f"last frame rejected: {last[0]}", values
        return OK, "running", values

    def _stamp_latency_locked(self) -> dict[str, str]:
        now = self._clock()
        recent = [ms for t, ms in self.stamp_latency if now - t <= LATENCY_WINDOW_S]
        return {f"stamp_latency_ms_p{q}": f"{percentile(recent, q):.1f}" if recent else "" for q in (50, 99)}

    def _values_locked(self, sync: Any, worker_starts: int, worker_pid: int) -> dict[str, Any]:
        values: dict[str, Any] = {
            "frames_in": self.frames_in,
            "frames_refined": self.frames_refined,
            "frames_rejected": sum(self.rejections.values()),
            "frames_replaced": self.rejections.get(RejectReason.REPLACED, 0),
            "input_rate_hz": f"{self._rate_locked():.2f}",
            "latency_ms_mean": f"{_mean(self.latency_ms):.1f}",
            "latency_ms_last": f"{self.latency_ms[-1]:.1f}" if self.latency_ms else "",
            "refine_ms_mean": f"{_mean(self.refine_ms):.1f}",
            "worker_ms_mean": f"{_mean(self.worker_ms):.1f}",
            **self._stamp_latency_locked(),
            "frames_late": self.frames_late,
            "sync_matched": sync.matched,
            "sync_resets": sync.resets,
            "worker": self.worker,
            "worker_starts": worker_starts,
            "worker_pid": worker_pid,
            "worker_deaths": self.worker_deaths,
            "frames_without_depth": self.depthless,
        }
        for name in self.inputs:
            values[f"received.{name}"] = self.received_by_input.get(name, 0)
        for reason, n in sorted(self.rejections.items()):
            values[f"rejected.{reason}"] = n
        for key, n in sorted(self.lost_inputs.items()):
            values[f"lost.{key}"] = n
        return values


#: image inputs whose header is checked on arrival (:func:`arrival_problem`), with the name messages give them
_IMAGE_INPUTS = {DEPTH: "depth", MASKS: "mask"}


def arrival_problem(
    index: int,
    msg: Any,
    age_s: float,
    max_input_age_s: float,
    max_pixels: int,
    inputs: Sequence[str] = tuple(INPUTS),
    max_future_s: float = 0.0,
) -> tuple[RejectReason, str] | None:
    """Why a message of input ``index`` is dropped on arrival, before it is stored or sent to the worker, or None.

    ``stale``: older than ``max_input_age_s`` (s, 0 = no limit; ``age_s`` = node clock minus its stamp);
    ``future_stamp``: stamped more than ``max_future_s`` ahead of the node clock (s, 0 = no limit). An image
    whose header alone rejects it (:func:`msg_bridge.images.check_image_header`: ``too_many_pixels`` over
    ``max_pixels``, ``empty_image``, ``bad_data_length``), the check the bridge makes again when decoding, so
    that an oversized image is never copied to the worker."""
    if 0 < max_input_age_s < age_s:  # refining it would only add latency
        return RejectReason.STALE, (
            f"{inputs[index]} stamp {stamp_to_ns(msg.header.stamp)} ns is {age_s:.3g} s old on arrival "
            f"(sync.max_input_age_s {max_input_age_s} s; a bag replayed without use_sim_time?)"
        )
    if 0 < max_future_s < -age_s:  # refined, it would make every later frame out of order
        return RejectReason.FUTURE_STAMP, (
            f"{inputs[index]} stamp {stamp_to_ns(msg.header.stamp)} ns is {-age_s:.3g} s ahead of the node clock "
            f"on arrival (sync.max_future_s {max_future_s} s; the publisher's clock is off?)"
        )
    if index in _IMAGE_INPUTS:
        try:
            check_image_header(msg, _IMAGE_INPUTS[index], max_pixels)
        except ImageError as err:
            return err.code, str(err)
    return None


def depth_rejection(
    why: str,
    missing: Sequence[int],
    stamp_ns: int,
    slop_s: float,
    inputs: Sequence[str] = tuple(INPUTS),
    frame_id: str = "",
) -> tuple[RejectReason, str]:
    """(reason, detail) of a depth image that left the synchroniser without a set (``why`` and ``missing`` as
    ``ApproximateTimeSync``'s ``on_discard``; ``why`` ``no_static``: matched, but no camera_info has been
    received for its ``frame_id``, with ``sync.camera_info: latest``)."""
    stamp = stamp_ns
    if why == "no_static":  # sync.camera_info: latest, and none received for this frame_id
        return RejectReason.MISSING_CAMERA_INFO, bounded(
            f"no camera_info received yet for frame_id {frame_id!r} (depth stamp {stamp} ns; sync.camera_info: latest)"
        )
    if why == "out_of_order":
        return RejectReason.STAMP_OUT_OF_ORDER, f"depth stamp {stamp} ns is not newer than the last frame used"
    if why == "duplicate":
        return RejectReason.DUPLICATE_STAMP, f"a second depth image with stamp {stamp} ns replaced the first"
    if why == "reset":
        return RejectReason.STAMP_RESET, "stamps jumped backwards (looped replay?): synchroniser buffers cleared"
    if CAMERA_INFO in missing:
        return RejectReason.MISSING_CAMERA_INFO, f"no camera_info within {slop_s} s of depth stamp {stamp} ns"
    lacking = ", ".join(inputs[j] for j in missing) or "none (a better match won)"
    return RejectReason.UNSYNCHRONISED, f"depth stamp {stamp} ns left the queue ({why}); missing: {lacking}"


def merge_node_values(msg: Any, node_name: str, values: Mapping[str, Any], types: Any) -> None:
    """Add the node's ``values`` to the node status ``node_name`` of a per-frame DiagnosticArray ``msg``.

    Keys both report (``frames_in``) take the node's value: the pipeline (in the worker) only counts the frames
    that reached it, and one node status must not mean two things depending on who published it."""
    for status in msg.status:
        if status.name == node_name:
            kept = [kv for kv in status.values if kv.key not in values]
            extra = node_status(types, node_name, OK, "", values)
            status.values = kept + list(extra.values)
            return


class WorkerTotals:
    """The pipeline's lifetime counts (:func:`msg_bridge.contract.is_lifetime_value`) on the node status across
    worker respawns. The pipeline counts in the worker process, so a respawned one starts from 0: :meth:`add_earlier`
    adds the last counts of every earlier process to what the current one reports (the parent side of the worker,
    :class:`spore_ros.node.worker.ProcessWorker`, calls it on each reply; one caller at a time).
    """

    def __init__(self) -> None:
        self._earlier: collections.Counter[str] = collections.Counter()  # the ended workers' last counts
        self._last: dict[str, int] = {}  # the current worker's last reported counts
        self._worker: int | None = None  # which start of the worker reported them

    def add_earlier(self, msg: Any, node_name: str, worker_start: int, types: Any) -> None:
        """Add the earlier workers' counts to the node status ``node_name`` of a per-frame DiagnosticArray ``msg``
        from worker start number ``worker_start`` (in place; a count the current worker has not reported yet is
        added with the earlier value); remember this worker's counts."""
        if worker_start != self._worker:
            self._earlier.update(self._last)
            self._last, self._worker = {}, worker_start
        for status in msg.status:
            if status.name != node_name:
                continue
            for kv in status.values:
                if is_lifetime_value(kv.key):
                    try:
                        n = int(kv.value)
                    except ValueError:
                        continue
                    self._last[kv.key] = n
                    kv.value = str(n + self._earlier[kv.key])
            have = {kv.key for kv in status.values}
            missing = {k: n for k, n in sorted(self._earlier.items()) if n and k not in have}
            if missing:
                status.values = list(status.values) + list(node_status(types, node_name, OK, "", missing).values)
            return
