"""The refinement worker kept alive for the node (:mod:`spore_ros.node.worker`): a worker found dead between frames
is counted and respawned before the next frame; one that dies with a frame, or is killed by the frame budget
(``refiner.frame_timeout_s``), has the frame reported lost (``worker_died`` / ``timeout``) and is respawned, so
that one bad frame never stops the node. A respawn that fails is logged and retried with the next frame.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from msg_bridge.contract import DEPTH
from spore_core.refiner_api import RejectReason
from spore_ros.node.approx_sync import stamp_to_ns
from spore_ros.node.counters import NodeCounters
from spore_ros.node.worker import Worker, WorkerDied, WorkerReply, WorkerStopped, WorkerTimeout


class WorkerSupervisor:
    """Runs frames through ``worker``, respawning it.

    Args:
        worker: the started refinement worker.
        counters: the node's counters (``worker_died`` counts every death, not a timeout kill).
        log: the node's logger.
        on_lost: ``on_lost(msgs, reason, detail)``, called (before the respawn) for a frame the worker died with
            or was killed for; ``reason`` is ``worker_died`` or ``timeout``.
    """

    def __init__(
        self, worker: Worker, counters: NodeCounters, log: Any, on_lost: Callable[[tuple[Any, ...], str, str], None]
    ) -> None:
        self.worker, self.counters, self.log, self.on_lost = worker, counters, log, on_lost

    def refine(self, msgs: tuple[Any, ...], epoch: int) -> WorkerReply | None:
        """One frame through the worker, or None when there is nothing to publish: the node is shutting down (the
        frame is dropped with its publishers), or the worker process died with the frame (``on_lost``, and the
        worker respawned)."""
        worker, log = self.worker, self.log
        stamp = stamp_to_ns(msgs[DEPTH].header.stamp)
        try:
            if not worker.alive():
                if worker.pid is not None:  # died between frames: no frame lost, but a death all the same
                    self.counters.worker_died()
                    log.error(
                        f"refinement worker {worker.pid} died while idle (exit code {worker.exitcode}); respawning it"
                    )
                worker.start()  # also retries a respawn that failed after an earlier death
            return worker.process(msgs, epoch)
        except WorkerStopped:
            return None
        except (WorkerDied, ValueError) as err:
            timeout = isinstance(err, WorkerTimeout)  # killed by the frame budget, not dead of its own
            if not timeout:
                self.counters.worker_died()
            log.error(f"refinement worker {'killed' if timeout else 'died'} with frame {stamp} ns ({err}); respawning")
            reason = RejectReason.TIMEOUT if timeout else RejectReason.WORKER_DIED
            self.on_lost(msgs, reason, str(err))  # before the respawn
        try:
            worker.start()
        except WorkerStopped:
            pass
        except Exception as start_err:  # noqa: BLE001 - retried with the next frame
            log.error(f"refinement worker respawn failed: {start_err}")
        return None
