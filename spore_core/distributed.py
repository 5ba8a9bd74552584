"""One map over units of work (a bag, a scene, a scene part), run serially or as Ray tasks, results in unit order.

The tools (``spore convert | eval | generate --ray``) cut their work into units, give each to one pure function
``fn(shared, unit) -> result`` and merge the results in unit order. The serial path (the default) and the Ray path
call the same function on the same arguments, so a run with Ray gives what the serial run gives; only where a
unit runs changes. Ray is imported only when a :class:`RayTarget` is given (``import ray`` costs the CLI ~0.5 s).

Fault tolerance: a unit whose worker process dies (killed, out of memory, node lost) is run again by Ray, up to
``max_retries`` times; the driver takes exactly one result per unit (the first that completes), so a retried unit
is neither lost nor counted twice. Exceptions a unit raises (bad input) are not retried, except those of
:data:`TRANSIENT_ERRORS`; the first one in unit order is raised in the driver as itself, and units still running
are cancelled.

Determinism is the unit function's job: whatever it draws must come from the run's seed and the unit's index
(e.g. ``np.random.default_rng([seed, index])``), never from which worker runs it or when.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Any, TypeVar

U = TypeVar("U")
R = TypeVar("R")

#: exceptions of a unit that Ray runs again (a file system or network hiccup), besides a dead worker
TRANSIENT_ERRORS: tuple[type[BaseException], ...] = (TimeoutError, ConnectionError)
#: object store of a local runtime, MB (results of units are small: reports, not frames)
LOCAL_OBJECT_STORE_MB = 200


class DistributedError(RuntimeError):
    """Ray could not run the units: no cluster at the address, or a unit whose workers kept dying."""


@dataclass(frozen=True)
class RayTarget:
    """Where Ray units run.

    Attributes:
        address: "auto" (the running cluster, ``ray start`` / ``RAY_ADDRESS``, else a new local runtime), "local"
            (a new local runtime on this machine), or a cluster address ("host:6379", "ray://host:10001").
        num_cpus: CPUs of a new local runtime (None: ``os.cpu_count()``); ignored when connecting to a cluster.
        cpus_per_unit: CPUs each unit asks for (Ray runs at most num_cpus / cpus_per_unit units at once per node).
        max_retries: runs of a unit after its worker died, before the run fails.
        object_store_mb: object store of a new local runtime, MB.
    """

    address: str = "auto"
    num_cpus: int | None = None
    cpus_per_unit: float = 1.0
    max_retries: int = 3
    object_store_mb: int = LOCAL_OBJECT_STORE_MB

    def __post_init__(self) -> None:
        if not self.address:
            raise ValueError("a Ray address must be 'auto', 'local' or host:port")
        if self.num_cpus is not None and self.num_cpus < 1:
            raise ValueError(f"num_cpus must be >= 1, got {self.num_cpus}")
        if self.cpus_per_unit <= 0 or self.max_retries < 0:
            raise ValueError(
                f"cpus_per_unit must be > 0 and max_retries >= 0, got {self.cpus_per_unit}, {self.max_retries}"
            )


def _init_local(ray: Any, target: RayTarget) -> None:
    # address "local": a new runtime even when a `ray start` cluster runs here (ray.init() would join it)
    ray.init(
        address="local",
        num_cpus=target.num_cpus or os.cpu_count() or 1,
        include_dashboard=False,
        object_store_memory=target.object_store_mb << 20,
        log_to_driver=False,
    )


@contextlib.contextmanager
def ray_session(target: RayTarget) -> Iterator[Any]:
    """The ``ray`` module, connected as ``target`` says; a runtime this call started is shut down at the end, one
    already running (``ray.is_initialized()``, e.g. a test's) is used and left running."""
    os.environ.setdefault("RAY_DISABLE_USAGE_STATS", "1")
    import ray

    if ray.is_initialized():
        yield ray
        return
    if target.address == "local":
        _init_local(ray, target)
    elif target.address == "auto":
        try:
            ray.init(address="auto", log_to_driver=False)
        except ConnectionError:  # no cluster running: this machine
            _init_local(ray, target)
    else:
        try:
            ray.init(address=target.address, log_to_driver=False)
        except (ConnectionError, ValueError, RuntimeError) as err:
            raise DistributedError(f"cannot join the Ray cluster at {target.address}: {err}") from err
    try:
        yield ray
    finally:
        ray.shutdown()


def map_units(
    fn: Callable[[Any, U], R],
    units: Iterable[U],
    shared: Any = None,
    ray: RayTarget | None = None,
    window: int | None = None,
) -> Iterator[R]:
    """``fn(shared, unit)`` for every unit, yielded in unit order.

    Args:
        fn: a module-level function (Ray ships it by reference: the workers import its module).
        units: the units (small: paths, indices, loaders); shared: what every unit needs (a registry, the
            options), sent to the object store once.
        ray: None runs the units here one after the other; a :class:`RayTarget` runs them as Ray tasks.
        window: most units submitted and not yet merged (bounds the results held; default 4 per cluster CPU).
    """
    units = list(units)
    if ray is None:
        for u in units:
            yield fn(shared, u)
        return
    with ray_session(ray) as rt:
        task = rt.remote(
            num_cpus=ray.cpus_per_unit, max_retries=ray.max_retries, retry_exceptions=list(TRANSIENT_ERRORS)
        )(_run_unit)
        yield from _ordered_results(rt, task, fn, units, [rt.put(shared)], window)


#: the worker's copy of the last ``shared`` object: (object id, value)
_SHARED: dict[str, Any] = {}


def _run_unit(fn: Callable[[Any, U], R], shared_ref: list, unit: U) -> R:
    """A unit in a Ray worker: ``shared`` (a registry can be 10-100 MB of meshes) is fetched and unpickled once
    per worker process, not once per unit (the reference comes in a list, so Ray does not resolve it)."""
    import ray

    key = shared_ref[0].hex()
    if key not in _SHARED:
        _SHARED.clear()
        _SHARED[key] = ray.get(shared_ref[0])
    return fn(_SHARED[key], unit)


def _ordered_results(
    rt: Any, task: Any, fn: Callable, units: list, shared_ref: list, window: int | None
) -> Iterator[Any]:
    """Submit ``task(fn, shared_ref, unit)`` over ``units`` (at most ``window`` ahead of the merge) and yield the
    results in order."""
    from ray.exceptions import RayError, RayTaskError

    window = window or max(2, 4 * int(rt.cluster_resources().get("CPU", 1)))
    pending: list[Any] = []
    nxt = 0
    try:
        while nxt < len(units) or pending:
            while nxt < len(units) and len(pending) < window:
                pending.append(task.remote(fn, shared_ref, units[nxt]))
                nxt += 1
            index = nxt - len(pending)
            try:
                result = rt.get(pending.pop(0))
            except RayTaskError as err:  # the unit's own exception, as the serial run raises it
                raise err.cause from None
            except RayError as err:  # e.g. its worker died more than max_retries times
                raise DistributedError(f"unit {index} ({units[index]!r}) failed: {type(err).__name__}: {err}") from err
            yield result
    finally:
        for ref in pending:  # a failure (or a consumer that stopped early): nothing left running
            rt.cancel(ref, force=True)
