"""Table-driven tests of the approximate-time synchroniser (in the spirit of message_filters' ApproximateTime
tests), plus shuffled-arrival properties and the lock discipline."""

from __future__ import annotations

import random
import threading

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from spore_ros.node.approx_sync import ApproximateTimeSync, describe_stats, stamp_to_ns
from spore_ros.node.keep_latest import KeepLatestWorker
from spore_ros.node.static_sync import LatestPerKey, StaticInputSync

# Each case: (name, n_inputs, queue_size, slop_ns, reset_backwards_ns, arrivals, expected sets, expected stats).
# An arrival is (input, stamp) or (input, stamp, tag); a message is its (input, stamp, tag) tuple, so an emitted
# set is written as the stamps of its messages (tags only where a case checks which copy won).
CASES = [
    (
        "exact",
        2,
        5,
        0,
        10**9,
        [(0, 0), (1, 0), (0, 10), (1, 10), (0, 20), (1, 20)],
        [(0, 0), (10, 10), (20, 20)],
        {"matched": 3, "dropped": [0, 0]},
    ),
    (
        "imperfect",
        2,
        5,
        3,
        10**9,
        [(0, 0), (1, 1), (0, 10), (1, 12), (0, 20), (1, 19)],
        [(0, 1), (10, 12), (20, 19)],
        {"matched": 3},
    ),
    ("slop is inclusive", 2, 5, 3, 10**9, [(0, 0), (1, 3), (0, 10), (1, 14)], [(0, 3)], {"matched": 1}),
    ("smallest spread wins", 2, 5, 10, 10**9, [(0, 0), (0, 8), (1, 10)], [(8, 10)], {"dropped": [1, 0]}),
    (
        "dropped frame is passed over",
        2,
        5,
        0,
        10**9,
        [(0, 0), (1, 0), (0, 10), (0, 20), (1, 20), (0, 30), (1, 30)],
        [(0, 0), (20, 20), (30, 30)],
        {"dropped": [1, 0]},
    ),
    (
        "queue overflow evicts the oldest",
        2,
        2,
        0,
        10**9,
        [(0, 0), (0, 10), (0, 20), (1, 0), (1, 10)],
        [(10, 10)],
        {"dropped": [1, 1]},
    ),
    (
        "double publish before the match: newer copy wins",
        2,
        5,
        0,
        10**9,
        [(0, 0, "first"), (0, 0, "second"), (1, 0)],
        [((0, "second"), 0)],
        {"duplicates": [1, 0], "matched": 1},
    ),
    (
        "double publish after the match is out of order",
        2,
        5,
        0,
        10**9,
        [(0, 0), (1, 0), (0, 0), (1, 5), (0, 5)],
        [(0, 0), (5, 5)],
        {"out_of_order": [1, 0]},
    ),
    (
        "four topics",
        4,
        5,
        10,
        10**9,
        [
            (0, 0),
            (1, 2),
            (2, -3),
            (3, 4),
            (0, 100),
            (1, 102),
            (2, 97),
            (3, 104),
            (0, 200),
            (1, 202),
            (2, 197),
            (3, 204),
        ],
        [(0, 2, -3, 4), (100, 102, 97, 104), (200, 202, 197, 204)],
        {"matched": 3},
    ),
    (
        "four topics, one input misses a frame",
        4,
        5,
        10,
        10**9,
        [(0, 0), (1, 0), (2, 0), (3, 0), (0, 100), (1, 100), (2, 100), (0, 200), (1, 200), (2, 200), (3, 200)],
        [(0, 0, 0, 0), (200, 200, 200, 200)],
        {"dropped": [1, 1, 1, 0]},
    ),
    (
        "late arrival inside the window is used",
        2,
        5,
        0,
        10**9,
        [(0, 10), (0, 0), (1, 0), (1, 10)],
        [(0, 0), (10, 10)],
        {"out_of_order": [0, 0], "dropped": [0, 0]},
    ),
    (
        "a run of three backwards frames resets (looped bag), and the run's frames are kept",
        2,
        5,
        0,
        1000,
        [(0, 5000), (1, 5000), (0, 6000), (0, 0), (1, 0), (0, 100), (1, 100), (0, 200), (1, 200)],
        [(5000, 5000), (0, 0), (100, 100), (200, 200)],
        {"resets": 1, "out_of_order": [0, 0]},
    ),
    (
        "one far-backwards frame of every input is rejected, not a reset (nor published)",
        3,
        5,
        0,
        1000,
        [(0, 5000), (1, 5000), (2, 5000), (0, 0), (1, 0), (2, 0), (0, 6000), (1, 6000), (2, 6000)],
        [(5000, 5000, 5000), (6000, 6000, 6000)],
        {"resets": 0, "out_of_order": [1, 1, 1]},
    ),
    (
        "small backwards step is rejected, not a reset",
        2,
        5,
        0,
        1000,
        [(0, 5000), (1, 5000), (0, 4500), (1, 4500), (0, 6000), (1, 6000)],
        [(5000, 5000), (6000, 6000)],
        {"resets": 0, "out_of_order": [1, 1]},
    ),
    (
        "one far-backwards stamp is rejected, not a reset",
        2,
        5,
        0,
        1000,
        [(0, 5000), (1, 5000), (0, 0), (0, 6000), (1, 6000)],
        [(5000, 5000), (6000, 6000)],
        {"resets": 0, "out_of_order": [1, 0]},
    ),
    (
        "two backwards stamps between real frames are no run",
        2,
        5,
        0,
        1000,
        [(0, 5000), (1, 5000), (0, 0), (1, 0), (0, 6000), (1, 6000), (0, 1), (0, 7000), (1, 7000)],
        [(5000, 5000), (6000, 6000), (7000, 7000)],
        {"resets": 0, "out_of_order": [2, 1]},
    ),
    (
        "a far-future stamp before each frame neither resets nor crowds the queue out",
        2,
        2,
        0,
        1000,
        [
            (0, 10**12),
            (0, 0),
            (1, 0),
            (0, 10**12 + 1),
            (0, 100),
            (1, 100),
            (0, 10**12 + 2),
            (0, 200),
            (1, 200),
            (0, 10**12 + 3),
            (0, 300),
            (1, 300),
        ],
        [(0, 0), (100, 100), (200, 200), (300, 300)],
        {"resets": 0, "matched": 4, "dropped": [3, 0]},
    ),
]


class FakeClock:
    def __init__(self, t: float = 100.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def _run(n: int, q: int, slop: int, reset: int, arrivals: list[tuple]) -> tuple[list[tuple], ApproximateTimeSync]:
    got: list[tuple] = []
    sync = ApproximateTimeSync(
        n,
        max_messages=q,
        slop_ns=slop,
        reset_backwards_ns=reset,
        callback=lambda *msgs: got.append(msgs),
        clock=FakeClock(),
    )  # time stands still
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
    return [
        [(i, k * period + rng.randint(-(slop // 2) + 1, slop // 2 - 1), k) for k in range(n_frames)]
        for i in range(n_inputs)
    ]


def test_shuffled_arrival_fixed_seed_matches_every_frame_in_order():
    rng = random.Random(0)
    n_inputs, n_frames, period, slop = 4, 30, 100_000_000, 20_000_000
    seqs = _frames(rng, n_inputs, n_frames, period, slop)
    arrivals = _interleave(seqs, lambda k: rng.randrange(k))
    got: list[tuple] = []
    sync = ApproximateTimeSync(
        n_inputs, queue_ns=n_frames * period, max_messages=n_frames, slop_ns=slop, callback=lambda *m: got.append(m)
    )  # one input may run all frames ahead of another: the queues span them all
    for i, t, k in arrivals:
        sync.add(i, t, (i, t, k))
    assert [[m[2] for m in s] for s in got] == [[k] * n_inputs for k in range(n_frames)]
    st_ = sync.stats()
    assert st_.dropped == [0] * n_inputs and st_.out_of_order == [0] * n_inputs


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n_inputs=st.integers(2, 4), n_frames=st.integers(1, 12), queue=st.integers(1, 6))
def test_shuffled_arrival_property(seed, n_inputs, n_frames, queue):
    """Any per-input-ordered interleaving: sets are whole frames, in order, and every frame is accounted for."""
    rng = random.Random(seed)
    period, slop = 1000, 100
    seqs = _frames(rng, n_inputs, n_frames, period, slop)
    arrivals = _interleave(seqs, lambda k: rng.randrange(k))
    got: list[tuple] = []
    sync = ApproximateTimeSync(n_inputs, max_messages=queue, slop_ns=slop, callback=lambda *m: got.append(m))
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
    sync = ApproximateTimeSync(2, max_messages=1000, slop_ns=0)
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


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(n_inputs=1), "n_inputs"),
        (dict(n_inputs=2, max_messages=0), "max_messages"),
        (dict(n_inputs=2, slop_ns=-1), "slop_ns"),
        (dict(n_inputs=2, reset_backwards_ns=-5), "reset_backwards_ns"),
    ],
)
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
    sync = ApproximateTimeSync(
        3, slop_ns=10, on_discard=lambda i, m, why, missing: reports.append((i, m, why, missing))
    )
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
    sync.add(0, 10**12, "far")  # far future: queued, but no reference for what is backwards
    sync.add(0, 50, "late")  # behind the last set (100), not far: out of order, no reset
    assert reports == [(0, "late", "out_of_order", (1, 2))]
    reports.clear()
    sync.add(2, 300, "z")  # input 2's floor is 100: a set (300, 300, ...) needs input 0
    for k in range(3):  # two seconds before the floor: backwards; the third frame of the run resets
        for i in range(3):
            sync.add(i, -2 * 10**9 + k, f"l{k}{i}")
    assert {r[1] for r in reports} == {"y", "far", "z"} and {r[2] for r in reports} == {"reset"}
    assert sync.stats().resets == 1 and sync.pending() == [0, 0, 0]  # the run's frames matched afresh


def test_a_run_of_backwards_stamps_also_resets_after_reset_backwards_s_of_wall_time():
    clock = FakeClock()
    got: list[tuple] = []
    sync = ApproximateTimeSync(2, slop_ns=0, reset_backwards_ns=10**9, callback=lambda *m: got.append(m), clock=clock)
    sync.add(0, 10 * 10**9, "a")
    sync.add(1, 10 * 10**9, "b")
    sync.add(0, 0, "loop0")  # backwards, held
    assert sync.stats().resets == 0
    clock.t += 1.5  # a slow stream: the second backwards message comes 1.5 s later (> reset_backwards_s)
    sync.add(1, 0, "loop1")
    assert sync.stats().resets == 1 and got[-1] == ("loop0", "loop1")


def _node_like_frames(n: int, future_before_each: bool) -> list[tuple[int, int, str]]:
    out = []
    for k in range(n):
        t = (k + 1) * 100_000_000
        if future_before_each:
            out.append((0, 4 * 10**18 + k, f"future{k}"))  # a 1-pixel depth stamped far in the future
        out += [(i, t, f"f{k}-{i}") for i in range(4)]
    return out


def test_far_future_depth_before_each_real_frame_does_not_discard_the_real_frames():
    got: list[tuple] = []
    reports: list[tuple] = []
    sync = ApproximateTimeSync(
        4,
        max_messages=5,
        slop_ns=50_000_000,
        reset_backwards_ns=10**9,
        callback=lambda *m: got.append(m),
        on_discard=lambda *r: reports.append(r),
    )
    for i, t, tag in _node_like_frames(20, future_before_each=True):
        sync.add(i, t, tag)
    assert [s[0] for s in got] == [f"f{k}-0" for k in range(20)]  # every real frame, in order
    assert sync.stats().resets == 0
    assert {r[2] for r in reports} == {"overflow"} and all(r[1].startswith("future") for r in reports)


def test_static_input_sync_uses_the_latest_camera_info_per_frame_id():
    got: list[tuple] = []
    reports: list[tuple] = []
    sync = StaticInputSync(
        4,
        static=1,
        key=0,
        frame_id=lambda m: m[0],
        slop_ns=0,
        callback=lambda *m: got.append(m),
        on_discard=lambda *r: reports.append(r),
    )
    depth = lambda t, fid="cam": (fid, "depth", t)  # noqa: E731
    for i in (0, 2, 3):  # a frame before any camera_info: reported, not emitted
        sync.add(i, 0, depth(0) if i == 0 else ("cam", i, 0))
    assert got == [] and reports == [(0, depth(0), "no_static", (1,))]
    sync.add(1, 12345, ("cam", "info-a"))  # its stamp does not matter
    sync.add(1, 1, ("other", "info-other"))
    for k in range(1, 4):  # three frames, one camera_info: all matched with it
        for i in (0, 2, 3):
            sync.add(i, k, depth(k) if i == 0 else ("cam", i, k))
    assert [s[1] for s in got] == [("cam", "info-a")] * 3 and [s[0][2] for s in got] == [1, 2, 3]
    sync.add(1, 0, ("cam", "info-b"))  # a newer one replaces it
    for i in (0, 2, 3):
        sync.add(i, 4, depth(4) if i == 0 else ("cam", i, 4))
    assert got[-1][1] == ("cam", "info-b") and len(got[-1]) == 4
    st_ = sync.stats()
    assert st_.matched == 5 and len(st_.dropped) == 4 and st_.dropped[1] == 0
    assert sync.pending() == [0, 2, 0, 0]  # two frame_ids remembered


def test_latest_per_key_fallbacks_and_bound():
    latest = LatestPerKey(max_keys=2)
    assert latest.get("cam") is None
    latest.put("", "anon")
    assert latest.get("cam") == "anon"  # an empty frame_id is accepted for any frame
    latest.put("a", 1)
    latest.put("b", 2)  # three keys > 2: the least recently updated ("") is forgotten
    assert len(latest) == 2 and latest.get("cam") is None and latest.get("a") == 1
    assert latest.get("") == 2  # an empty depth frame_id takes the newest of any
    with pytest.raises(ValueError):
        LatestPerKey(0)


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
