"""Table-driven tests of the approximate-time synchroniser (in the spirit of message_filters' ApproximateTime
tests), plus shuffled-arrival properties and the lock discipline."""
from __future__ import annotations

import random
import threading

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from spore_ros.node.sync import ApproximateTimeSync, KeepLatestWorker, describe_stats, stamp_to_ns

# Each case: (name, n_inputs, queue_size, slop_ns, reset_backwards_ns, arrivals, expected sets, expected stats).
# An arrival is (input, stamp) or (input, stamp, tag); a message is its (input, stamp, tag) tuple, so an emitted
# set is written as the stamps of its messages (tags only where a case checks which copy won).
CASES = [
    ("exact", 2, 5, 0, 10**9,
     [(0, 0), (1, 0), (0, 10), (1, 10), (0, 20), (1, 20)],
     [(0, 0), (10, 10), (20, 20)],
     {"matched": 3, "dropped": [0, 0]}),
    ("imperfect", 2, 5, 3, 10**9,
     [(0, 0), (1, 1), (0, 10), (1, 12), (0, 20), (1, 19)],
     [(0, 1), (10, 12), (20, 19)],
     {"matched": 3}),
    ("slop is inclusive", 2, 5, 3, 10**9,
     [(0, 0), (1, 3), (0, 10), (1, 14)],
     [(0, 3)],
     {"matched": 1}),
    ("smallest spread wins", 2, 5, 10, 10**9,
     [(0, 0), (0, 8), (1, 10)],
     [(8, 10)],
     {"dropped": [1, 0]}),
    ("dropped frame is passed over", 2, 5, 0, 10**9,
     [(0, 0), (1, 0), (0, 10), (0, 20), (1, 20), (0, 30), (1, 30)],
     [(0, 0), (20, 20), (30, 30)],
     {"dropped": [1, 0]}),
    ("queue overflow evicts the oldest", 2, 2, 0, 10**9,
     [(0, 0), (0, 10), (0, 20), (1, 0), (1, 10)],
     [(10, 10)],
     {"dropped": [1, 1]}),
    ("double publish before the match: newer copy wins", 2, 5, 0, 10**9,
     [(0, 0, "first"), (0, 0, "second"), (1, 0)],
     [((0, "second"), 0)],
     {"duplicates": [1, 0], "matched": 1}),
    ("double publish after the match is out of order", 2, 5, 0, 10**9,
     [(0, 0), (1, 0), (0, 0), (1, 5), (0, 5)],
     [(0, 0), (5, 5)],
     {"out_of_order": [1, 0]}),
    ("four topics", 4, 5, 10, 10**9,
     [(0, 0), (1, 2), (2, -3), (3, 4), (0, 100), (1, 102), (2, 97), (3, 104), (0, 200), (1, 202), (2, 197),
      (3, 204)],
     [(0, 2, -3, 4), (100, 102, 97, 104), (200, 202, 197, 204)],
     {"matched": 3}),
    ("four topics, one input misses a frame", 4, 5, 10, 10**9,
     [(0, 0), (1, 0), (2, 0), (3, 0), (0, 100), (1, 100), (2, 100), (0, 200), (1, 200), (2, 200), (3, 200)],
     [(0, 0, 0, 0), (200, 200, 200, 200)],
     {"dropped": [1, 1, 1, 0]}),
    ("late arrival inside the window is used", 2, 5, 0, 10**9,
     [(0, 10), (0, 0), (1, 0), (1, 10)],
     [(0, 0), (10, 10)],
     {"out_of_order": [0, 0], "dropped": [0, 0]}),
    ("backwards jump resets (looped bag)", 2, 5, 0, 1000,
     [(0, 5000), (1, 5000), (0, 6000), (0, 0), (1, 0)],
     [(5000, 5000), (0, 0)],
     {"resets": 1, "out_of_order": [0, 0]}),
    ("small backwards step is rejected, not a reset", 2, 5, 0, 1000,
     [(0, 5000), (1, 5000), (0, 4500), (1, 4500), (0, 6000), (1, 6000)],
     [(5000, 5000), (6000, 6000)],
     {"resets": 0, "out_of_order": [1, 1]}),
]


def _run(n: int, q: int, slop: int, reset: int, arrivals: list[tuple]) -> tuple[list[tuple], ApproximateTimeSync]:
    got: list[tuple] = []
    sync = ApproximateTimeSync(n, queue_size=q, slop_ns=slop, reset_backwards_ns=reset,
                               callback=lambda *msgs: got.append(msgs))
    for a in arrivals:
        i, t = a[0], a[1]
        tag = a[2] if len(a) > 2 else None
        returned = sync.add(i, t, (i, t, tag))
        if returned is not None:
            assert returned == got[-1]  # the returned set is the one given to the callback
    return got, sync


def _as_stamps(msgs: tuple, with_tags: bool) -> tuple:
    return tuple((m[1], m[2]) if with_tags and m[2] is not None else m[1] for m in msgs)


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_table(case):
    _, n, q, slop, reset, arrivals, expected, stats = case
    got, sync = _run(n, q, slop, reset, arrivals)
    with_tags = any(isinstance(x, tuple) for s in expected for x in s)
    assert [_as_stamps(s, with_tags) for s in got] == expected
    for s in got:  # every set holds one message per input, in input order
        assert [m[0] for m in s] == list(range(n))
    st_ = sync.stats()
    for key, want in stats.items():
        assert getattr(st_, key) == want, key


def _interleave(seqs: list[list], choices) -> list:
    """Merge sequences keeping each one's order, picking the next source with ``choices(k)``."""
    pos = [0] * len(seqs)
    out = []
    while any(p < len(s) for p, s in zip(pos, seqs)):
        live = [i for i, s in enumerate(seqs) if pos[i] < len(s)]
        i = live[choices(len(live))]
        out.append(seqs[i][pos[i]])
        pos[i] += 1
    return out


def _frames(rng: random.Random, n_inputs: int, n_frames: int, period: int, slop: int) -> list[list]:
    # jitter below slop/2 keeps a frame's messages within slop; the period keeps frames apart
    return [[(i, k * period + rng.randint(-(slop // 2) + 1, slop // 2 - 1), k) for k in range(n_frames)]
            for i in range(n_inputs)]


def test_shuffled_arrival_fixed_seed_matches_every_frame_in_order():
    rng = random.Random(0)
    n_inputs, n_frames, period, slop = 4, 30, 100_000_000, 20_000_000
    seqs = _frames(rng, n_inputs, n_frames, period, slop)
    arrivals = _interleave(seqs, lambda k: rng.randrange(k))
    got: list[tuple] = []
    sync = ApproximateTimeSync(n_inputs, queue_size=n_frames, slop_ns=slop, callback=lambda *m: got.append(m))
    for i, t, k in arrivals:
        sync.add(i, t, (i, t, k))
    assert [[m[2] for m in s] for s in got] == [[k] * n_inputs for k in range(n_frames)]
    st_ = sync.stats()
    assert st_.dropped == [0] * n_inputs and st_.out_of_order == [0] * n_inputs


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n_inputs=st.integers(2, 4), n_frames=st.integers(1, 12),
       queue=st.integers(1, 6))
def test_shuffled_arrival_property(seed, n_inputs, n_frames, queue):
    """Any per-input-ordered interleaving: sets are whole frames, in order, and every frame is accounted for."""
    rng = random.Random(seed)
    period, slop = 1000, 100
    seqs = _frames(rng, n_inputs, n_frames, period, slop)
    arrivals = _interleave(seqs, lambda k: rng.randrange(k))
    got: list[tuple] = []
    sync = ApproximateTimeSync(n_inputs, queue_size=queue, slop_ns=slop, callback=lambda *m: got.append(m))
    for i, t, k in arrivals:
        sync.add(i, t, (i, t, k))
    frames = [s[0][2] for s in got]
    assert all(len({m[2] for m in s}) == 1 for s in got)  # never mixes frames
    assert frames == sorted(set(frames))  # in order, each at most once
    st_ = sync.stats()
    left = sync.pending()
    for i in range(n_inputs):  # each message was matched, dropped (counted) or is still queued
        assert len(got) + st_.dropped[i] + left[i] == n_frames
    if queue >= n_frames:
        assert frames == list(range(n_frames))


def test_callback_runs_outside_the_lock():
    sync = ApproximateTimeSync(2, slop_ns=0)
    seen: list[list[int]] = []
    # pending() takes the lock: called from inside the lock this would deadlock
    sync.callback = lambda *msgs: seen.append(sync.pending())
    worker = threading.Thread(target=lambda: (sync.add(0, 1, "a"), sync.add(1, 1, "b")), daemon=True)
    worker.start()
    worker.join(timeout=10)
    assert not worker.is_alive(), "callback was called with the lock held"
    assert seen == [[0, 0]]


def test_concurrent_producers_lose_nothing():
    sync = ApproximateTimeSync(2, queue_size=1000, slop_ns=0)
    got: list[tuple] = []
    lock = threading.Lock()

    def cb(*msgs):
        with lock:
            got.append(msgs)

    sync.callback = cb
    threads = [threading.Thread(target=lambda i=i: [sync.add(i, t, t) for t in range(300)]) for i in range(2)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    st_ = sync.stats()
    # a frame is either matched or passed over by a newer match: nothing disappears uncounted
    assert len(got) + st_.dropped[0] + sync.pending()[0] == 300
    assert all(a == b for a, b in got)


@pytest.mark.parametrize("kwargs,match", [
    (dict(n_inputs=1), "n_inputs"),
    (dict(n_inputs=2, queue_size=0), "queue_size"),
    (dict(n_inputs=2, slop_ns=-1), "slop_ns"),
    (dict(n_inputs=2, reset_backwards_ns=-5), "reset_backwards_ns"),
])
def test_bad_construction(kwargs, match):
    n = kwargs.pop("n_inputs")
    with pytest.raises(ValueError, match=match):
        ApproximateTimeSync(n, **kwargs)


@given(index=st.integers().filter(lambda i: not 0 <= i < 3))
def test_bad_index(index):
    with pytest.raises(ValueError, match="input index"):
        ApproximateTimeSync(3).add(index, 0, None)


def test_stamp_and_stats_helpers():
    class T:
        sec, nanosec = 3, 25

    assert stamp_to_ns(T()) == 3_000_000_025
    sync = ApproximateTimeSync(2, slop_ns=0)
    sync.add(0, 1, "a")
    sync.add(1, 1, "b")
    flat = describe_stats(sync.stats(), ["depth", "masks"])
    assert flat["matched"] == 1 and flat["dropped.depth"] == 0 and "out_of_order.masks" in flat
    with pytest.raises(ValueError, match="names"):
        describe_stats(sync.stats(), ["depth"])


def test_discard_hook_names_what_was_missing():
    """A frame passed over because camera_info never came is reported with input 1 missing."""
    reports: list[tuple] = []
    sync = ApproximateTimeSync(3, slop_ns=10, on_discard=lambda i, m, why, missing: reports.append((i, m, why, missing)))
    for i in (0, 2):  # frame 0 without input 1
        sync.add(i, 0, f"f0-{i}")
    for i in (0, 1, 2):
        sync.add(i, 100, f"f1-{i}")
    assert sorted(reports) == [(0, "f0-0", "passed_over", (1,)), (2, "f0-2", "passed_over", (1,))]
    reports.clear()
    sync.add(0, 100, "again")  # already matched: stale
    sync.add(1, 300, "x")
    sync.add(1, 300, "y")  # duplicate replaces x
    assert reports == [(0, "again", "out_of_order", (1, 2)), (1, "x", "duplicate", (0, 2))]
    reports.clear()
    sync.add(0, 10**12, "far")
    sync.add(0, 0, "looped")  # backwards jump: everything queued is reported as reset
    assert {r[1] for r in reports} == {"y", "far"} and {r[2] for r in reports} == {"reset"}


def test_keep_latest_worker_replaces_and_counts():
    gate = threading.Event()
    started = threading.Event()
    done: list[int] = []
    replaced: list[int] = []

    def process(x: int) -> None:
        started.set()
        gate.wait(10)
        done.append(x)

    w = KeepLatestWorker(process, on_replaced=replaced.append)
    w.submit(0)
    assert started.wait(10)
    for x in (1, 2, 3):  # 0 is in progress: 1 and 2 get replaced, 3 stays pending
        w.submit(x)
    assert replaced == [1, 2] and not w.idle()
    gate.set()
    assert w.wait_idle(10)
    assert done == [0, 3]
    assert (w.submitted, w.processed, w.replaced) == (4, 2, 2)
    w.stop()
    with pytest.raises(RuntimeError, match="stopped"):
        w.submit(9)


def test_keep_latest_worker_survives_errors():
    errors: list[str] = []
    done: list[int] = []

    def process(x: int) -> None:
        if x < 0:
            raise ValueError("bad frame")
        done.append(x)

    w = KeepLatestWorker(process, on_error=lambda item, err: errors.append(f"{item}:{err}"))
    w.submit(-1)
    assert w.wait_idle(10)
    w.submit(5)
    assert w.wait_idle(10)
    w.stop()
    assert errors == ["-1:bad frame"] and done == [5] and w.failed == 1
