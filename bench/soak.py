"""Soak the refiner node through rclpy: frames at 10 Hz (heavier than it can refine) for --seconds.

Starts ``python -m spore_ros.node.refiner`` as a child process on an isolated graph (LOCALHOST discovery, random
domain id), plays the demo bag's frames in a loop with fresh, increasing stamps (the wall clock: the node drops
inputs older than ``sync.max_input_age_s``), and records

- input rate (frames published), output rate (refined_poses received),
- drops from the node's own counters on /diagnostics: ``frames_replaced`` (keep-latest worker) and
  ``frames_rejected`` (all reasons), and the balance ``frames_in == refined + rejected`` (replaced is one of
  the rejection reasons) after a drain period,
- transport: messages published per input against the node's ``received.<input>`` counts (what the middleware
  lost before any callback ran) and the node's own estimate ``frames_without_depth`` (frames whose other inputs
  arrived but whose depth image never did),
- latency (publish -> refined_poses received, per stamp) p50 / p99,
- resident memory of the node process (plus its worker process) every few seconds, and its growth after warm-up (median
  of the last quarter minus median of the first quarter; must stay < 50 MB).

``--detector-delay-ms LO,HI`` plays a late detector: depth and camera_info go out on time, each frame's masks and
initial_poses LO..HI ms later (uniform per frame, both at once and in frame order, as one detector thread publishes
them), still carrying the depth's stamp; the result adds the share of depth frames rejected ``unsynchronised`` and
the late-detection counters (``lost.*``). ``--node-param name:=value`` passes a parameter to the node (repeatable).

The pieces (graph environment, node process, the publishing and collecting rclpy node, bag frames as rclpy
messages) are shared with bench/transport.py.

    .venv/bin/python bench/soak.py                 # 10 minutes, bench/results/soak.json
    .venv/bin/python bench/soak.py --seconds 20 --out /tmp/soak.json
    .venv/bin/python bench/soak.py --backend spore_icp --rate 15 --threads 1 --hog 1   # cores shared with a hog
    .venv/bin/python bench/soak.py --seconds 30 --rate 30 --detector-delay-ms 100,300 \
        --out bench/results/soak_late_detector.json
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
MAX_GROWTH_MB = 50.0
#: the node's Fast DDS profile; the publishing side needs it too (its shared-memory segment carries the images)
FASTDDS_PROFILE = ROOT / "config" / "fastdds.xml"

from bench.results_io import write_result  # noqa: E402
from spore_ros.node.counters import percentile  # noqa: E402  (one percentile for the node and the benches)


def rss_mb(pid: int) -> float:
    """Resident set size of ``pid`` in MiB (Linux /proc), 0 when the process is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return 0.0


def tree_rss_mb(pid: int, worker_pid: int) -> float:
    """RSS of the node plus its refinement worker process (``worker_pid`` from /diagnostics; the node's own pid
    or 0 in thread mode), MiB."""
    return rss_mb(pid) + (rss_mb(worker_pid) if worker_pid not in (0, pid) else 0.0)


def graph_env(domain: int, profile: Path | str | None = FASTDDS_PROFILE) -> dict[str, str]:
    """Environment of a process on the isolated graph: LOCALHOST discovery, domain ``domain``, and the Fast DDS
    profile ``profile`` (None: Fast DDS's defaults; the node is told so by an empty variable)."""
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", PYTHONUNBUFFERED="1")
    for var in ("FASTDDS_DEFAULT_PROFILES_FILE", "FASTDDS_BUILTIN_TRANSPORTS", "ROS_STATIC_PEERS"):
        env.pop(var, None)
    env["FASTRTPS_DEFAULT_PROFILES_FILE"] = "" if profile is None else str(profile)
    return env


def start_node(ros_args: list[str], env: dict[str, str], log_path: Path) -> tuple[subprocess.Popen, Any]:
    """``python -m spore_ros.node.refiner --ros-args <ros_args>``; (process, its log file handle)."""
    log_fh = open(log_path, "wb")  # noqa: SIM115 - handed to the caller with the process
    proc = subprocess.Popen(
        [sys.executable, "-m", "spore_ros.node.refiner", "--ros-args", *ros_args],
        env=env,
        stdout=log_fh,
        stderr=subprocess.STDOUT,
        cwd=str(ROOT),
        start_new_session=True,
    )
    return proc, log_fh


def stop_node(proc: subprocess.Popen, timeout_s: float = 10.0) -> bool:
    """SIGINT, then SIGKILL; True when it exited by itself."""
    if proc.poll() is not None:
        return True
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout_s)
        return True
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5)
        return False


def bag_frames_rclpy(bag: Path) -> list[dict[str, Any]]:
    """The bag's complete frames as rclpy messages, input name -> message (re-serialised through CDR)."""
    from rclpy.serialization import deserialize_message
    from rosbags.typesys import Stores, get_typestore

    from msg_bridge.contract import INPUTS
    from msg_bridge.types import RCLPY_TYPES
    from spore_ros.tools.bag_io import read_frames

    store = get_typestore(Stores.ROS2_JAZZY)
    classes = {name: RCLPY_TYPES.cls(typename) for name, typename in INPUTS.items()}
    return [
        {
            r: deserialize_message(bytes(store.serialize_cdr(getattr(bf, r), getattr(bf, r).__msgtype__)), c)
            for r, c in classes.items()
        }
        for bf in read_frames(bag)
        if bf.complete
    ]


class Client:
    """The other end of the node, as a camera driver plus a consumer would be: one rclpy node on its own context
    with a publisher per input (``reliability``) and subscriptions to refined_poses and /diagnostics; it keeps
    every refined_poses arrival (time.time_ns, stamp) and the newest node status."""

    def __init__(self, domain: int, name: str, reliability: str = "reliable", depth: int = 10) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        from msg_bridge.contract import INPUTS, OUTPUTS, TOPIC_DIAGNOSTICS, TOPIC_REFINED_POSES
        from msg_bridge.types import RCLPY_TYPES
        from spore_ros.node.qos import make_qos

        if os.environ.get("FASTRTPS_DEFAULT_PROFILES_FILE") == "":  # graph_env's "no profile": Fast DDS defaults
            os.environ.pop("FASTRTPS_DEFAULT_PROFILES_FILE")
        self._rclpy = rclpy
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx, domain_id=domain)
        self.node = rclpy.create_node(name, context=self.ctx)
        pub_qos = make_qos(reliability, depth)
        self.pubs = {r: self.node.create_publisher(RCLPY_TYPES.cls(t), r, pub_qos) for r, t in INPUTS.items()}
        self.lock = threading.Lock()
        self.outputs: list[tuple[int, int]] = []  # (receive time ns, stamp ns) per refined_poses
        self.values: dict[str, str] = {}
        self.status_count = 0
        out_qos = make_qos("reliable", 10)
        self.node.create_subscription(
            RCLPY_TYPES.cls(OUTPUTS[TOPIC_REFINED_POSES]), TOPIC_REFINED_POSES, self._on_poses, out_qos
        )
        self.node.create_subscription(
            RCLPY_TYPES.cls(OUTPUTS[TOPIC_DIAGNOSTICS]), TOPIC_DIAGNOSTICS, self._on_diag, out_qos
        )
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self._spin = threading.Thread(target=self.executor.spin, daemon=True)
        self._spin.start()

    def _on_poses(self, msg: Any) -> None:
        now = time.time_ns()
        with self.lock:
            self.outputs.append((now, msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec))

    def _on_diag(self, msg: Any) -> None:
        from msg_bridge.contract import NODE_NAME
        from msg_bridge.diagnostics import diagnostics_to_dicts

        for st in diagnostics_to_dicts(msg):
            if st["name"] == NODE_NAME and "silent_inputs" in st["values"]:
                with self.lock:
                    self.values = dict(st["values"])
                    self.status_count += 1

    def node_values(self) -> dict[str, str]:
        with self.lock:
            return dict(self.values)

    def wait_connected(self, node_proc: subprocess.Popen, timeout_s: float, what: str) -> None:
        """Until the node subscribes every input and publishes refined_poses; RuntimeError naming ``what``."""
        deadline = time.monotonic() + timeout_s
        while not (
            all(p.get_subscription_count() > 0 for p in self.pubs.values())
            and self.node.count_publishers("/refined_poses") > 0
        ):
            if time.monotonic() > deadline or node_proc.poll() is not None:
                raise RuntimeError(f"the refiner did not come up; see {what}")
            time.sleep(0.2)

    def publish(self, msgs: dict[str, Any], stamp_ns: int, inputs: tuple[str, ...] | None = None) -> None:
        """Stamp the messages of a frame on ``inputs`` (None: every input) with ``stamp_ns`` and publish each on its
        input (stamped right before publishing: a message object may be shared by frames in flight)."""
        names = tuple(self.pubs) if inputs is None else inputs
        for r in names:
            msgs[r].header.stamp.sec, msgs[r].header.stamp.nanosec = divmod(int(stamp_ns), 1_000_000_000)
        for r in names:
            self.pubs[r].publish(msgs[r])

    def wait_settled(self, timeout_s: float, done: Any = None) -> dict[str, str]:
        """The node status once two statuses in a row are equal (and ``done(values)``, if given, holds), or the
        last one after ``timeout_s``: nothing more in flight."""
        deadline = time.monotonic() + timeout_s
        last: dict[str, str] = {}
        while time.monotonic() < deadline:
            time.sleep(1.0)
            v = self.node_values()
            if v and v == last and (done is None or done(v)):
                return v
            last = v
        return self.node_values()

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=2)
        self._spin.join(5)
        self.node.destroy_node()
        self._rclpy.try_shutdown(context=self.ctx)


def _stored(path: Path, run: str, result: dict[str, Any]) -> dict[str, Any]:
    """What to write: ``result`` alone, or with ``run`` the file at ``path`` with ``runs[run]`` set to it."""
    if not run:
        return result
    data = json.loads(path.read_text()) if path.exists() else {}
    data = data if "runs" in data else {"runs": {}}
    data["runs"][run] = result
    return data


def _delay_range(text: str) -> tuple[float, float]:
    """``"LO,HI"`` (ms) -> (lo, hi); ValueError unless 0 <= lo <= hi."""
    lo, hi = (float(x) for x in text.split(","))
    if not 0 <= lo <= hi:
        raise ValueError(f"--detector-delay-ms needs 0 <= LO <= HI, got {text!r}")
    return lo, hi


class LateDetector:
    """Publishes frames through ``client``: with ``delay_ms`` (lo, hi) None, every input at once; else depth and
    camera_info at once and masks + initial_poses of each frame lo..hi ms later (uniform, seeded), in frame order."""

    DETECTIONS = ("masks", "initial_poses")

    def __init__(self, client: Client, delay_ms: tuple[float, float] | None, seed: int = 0) -> None:
        self.client, self.delay_ms = client, delay_ms
        self._rng = random.Random(seed)
        # (monotonic s it is due, frame, stamp) per frame whose detections are still to be published
        self._due: collections.deque[tuple[float, dict[str, Any], int]] = collections.deque()

    def publish(self, msgs: dict[str, Any], stamp_ns: int, now: float) -> None:
        """Publish frame ``msgs`` stamped ``stamp_ns`` at monotonic time ``now`` (its detections later, if late)."""
        if self.delay_ms is None:
            self.client.publish(msgs, stamp_ns)
            return
        self.client.publish(msgs, stamp_ns, tuple(r for r in msgs if r not in self.DETECTIONS))
        due = now + self._rng.uniform(*self.delay_ms) * 1e-3
        self._due.append((max(due, self._due[-1][0]) if self._due else due, msgs, stamp_ns))

    def publish_due(self, until: float) -> None:
        """Publish, each at its time, the detections due before monotonic ``until`` (inf: all of them)."""
        while self._due and self._due[0][0] < until:
            time.sleep(max(0.0, self._due[0][0] - time.monotonic()))
            _, msgs, stamp = self._due.popleft()
            self.client.publish(msgs, stamp, self.DETECTIONS)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=600.0, help="publishing time (default 600 = 10 minutes)")
    ap.add_argument("--rate", type=float, default=10.0, help="input frames per second (default 10)")
    ap.add_argument("--backend", default="icp", help="refiner.backend of the node (default icp)")
    ap.add_argument(
        "--worker",
        default="process",
        choices=("process", "thread"),
        help="refiner.worker of the node (default process)",
    )
    ap.add_argument(
        "--threads", type=int, default=None, help="refiner.worker_threads of the node (default: the node's default)"
    )
    ap.add_argument(
        "--hog", type=int, default=0, help="CPU-bound processes spinning beside the node all along (default 0)"
    )
    ap.add_argument("--warmup", type=float, default=None, help="seconds before the memory baseline (default 20%%)")
    ap.add_argument(
        "--detector-delay-ms",
        default="",
        help="LO,HI: masks and initial_poses published LO..HI ms after their depth (a late detector; default: with it)",
    )
    ap.add_argument("--node-param", action="append", default=[], help="name:=value passed to the node (repeatable)")
    ap.add_argument("--run", default="", help="store the result as runs.<RUN> of --out, next to the other runs")
    ap.add_argument("--bag", type=Path, default=ROOT / "bags" / "demo.mcap")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "soak.json")
    args = ap.parse_args(argv)
    if args.seconds <= 0 or args.rate <= 0:
        ap.error("--seconds and --rate must be > 0")
    delay = _delay_range(args.detector_delay_ms) if args.detector_delay_ms else None
    warmup = args.warmup if args.warmup is not None else 0.2 * args.seconds

    from msg_bridge.contract import INPUTS

    frames = bag_frames_rclpy(args.bag)
    load_before = os.getloadavg()[0]  # the machine is shared: say how busy it was
    domain = random.SystemRandom().randint(101, 200)
    env = graph_env(domain)
    os.environ.update(ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", FASTRTPS_DEFAULT_PROFILES_FILE=str(FASTDDS_PROFILE))
    log_path = args.out.with_suffix(".node.log")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    node_params = [f"refiner.backend:={args.backend}", f"refiner.worker:={args.worker}", *args.node_param]
    if args.threads is not None:
        node_params.append(f"refiner.worker_threads:={args.threads}")
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(max(0, args.hog))]
    node_proc, log_fh = start_node([a for p in node_params for a in ("-p", p)], env, log_path)
    client = Client(domain, "spore_soak")
    rc = 0
    memory: list[tuple[float, float]] = []
    n_pub = 0
    try:
        client.wait_connected(node_proc, 120.0, str(log_path))
        time.sleep(1.0)  # let the reliable publishers match before the first frame
        print(
            f"soak: node up (pid {node_proc.pid}, domain {domain}), publishing {args.rate:g} Hz for "
            f"{args.seconds:g} s with backend {args.backend}"
        )
        t0 = time.monotonic()
        stamp = 0
        period = 1.0 / args.rate
        next_mem = t0
        late = LateDetector(client, delay)
        while (now := time.monotonic()) - t0 < args.seconds:
            stamp = max(stamp + 1, time.time_ns())  # the publish time (wall clock, as the node's clock)
            late.publish(frames[n_pub % len(frames)], stamp, now)
            n_pub += 1
            if now >= next_mem:
                worker_pid = int(client.node_values().get("worker_pid", 0))
                memory.append((round(now - t0, 1), round(tree_rss_mb(node_proc.pid, worker_pid), 1)))
                next_mem = now + max(2.0, args.seconds / 100.0)
            if node_proc.poll() is not None:
                raise RuntimeError(f"the refiner died (exit {node_proc.returncode}); see {log_path}")
            late.publish_due(t0 + n_pub * period)
            time.sleep(max(0.0, t0 + n_pub * period - time.monotonic()))
        late.publish_due(float("inf"))
        t_pub = time.monotonic() - t0

        def drained(v: dict[str, str]) -> bool:  # the frame being refined finished, the status caught up
            n_in = int(v.get("frames_in", -1))
            return (
                n_in >= 0
                and int(v.get("frames_refined", 0)) + int(v.get("frames_rejected", 0)) == n_in
                and all(int(v.get(f"received.{r}", -1)) >= n_pub for r in INPUTS)
            )

        v = client.wait_settled(30.0, drained)
        memory.append(
            (round(time.monotonic() - t0, 1), round(tree_rss_mb(node_proc.pid, int(v.get("worker_pid", 0))), 1))
        )
    finally:
        for hog in hogs:
            hog.kill()
            hog.wait()
        rc = 0 if stop_node(node_proc) else 1
        with client.lock:
            outputs = list(client.outputs)
        client.close()
        log_fh.close()

    lat = [(t - s) * 1e-6 for t, s in outputs]  # publish (= stamp) -> refined_poses received, ms
    n_out = len(outputs)
    n_in = int(v.get("frames_in", 0))
    refined, rejected, replaced = (int(v.get(k, 0)) for k in ("frames_refined", "frames_rejected", "frames_replaced"))
    after = [m for t, m in memory if t >= warmup]
    # growth = median RSS of the last quarter after warm-up minus that of the first quarter: a leak moves the
    # median, the allocator's transient peaks (a frame's buffers, +-30 MB) do not
    quarter = max(1, len(after) // 4)
    growth = (percentile(after[-quarter:], 50) - percentile(after[:quarter], 50)) if len(after) >= 2 else 0.0
    peak = (max(after) - after[0]) if after else 0.0
    # the node's books must balance, and so must transport: every input message published reached a callback
    # (received.<input>), or the difference is reported per input as lost in transport
    received = {r: int(v.get(f"received.{r}", 0)) for r in INPUTS}
    lost_by_input = {r: n_pub - n for r, n in received.items()}
    balanced = refined + rejected == n_in and n_out == refined and received["depth"] == n_in
    no_transport_loss = all(n == 0 for n in lost_by_input.values())
    result = {
        "seconds": args.seconds,
        "backend": args.backend,
        "worker": args.worker,
        "worker_threads": "default" if args.threads is None else args.threads,
        "cpu_hogs": args.hog,
        "rate_hz_target": args.rate,
        "frames_published": n_pub,
        "input_rate_hz": round(n_pub / t_pub, 2),
        "output_rate_hz": round(n_out / t_pub, 2),
        "node_frames_in": n_in,
        "lost_in_transport": n_pub - n_in,
        "received_by_input": received,
        "lost_in_transport_by_input": lost_by_input,
        "no_transport_loss": no_transport_loss,
        "node_frames_without_depth": int(v.get("frames_without_depth", 0)),
        "worker_starts": int(v.get("worker_starts", 0)),
        "worker_deaths": int(v.get("worker_deaths", 0)),
        "node_frames_refined": refined,
        "refined_poses_received": n_out,
        "node_frames_rejected": rejected,
        "node_frames_replaced": replaced,
        "rejected_by_reason": {k.split(".", 1)[1]: int(x) for k, x in v.items() if k.startswith("rejected.")},
        "balanced": balanced,
        "latency_ms_p50": round(percentile(lat, 50), 1),
        "latency_ms_p99": round(percentile(lat, 99), 1),
        "node_stamp_latency_ms_p50": v.get("stamp_latency_ms_p50", ""),
        "node_stamp_latency_ms_p99": v.get("stamp_latency_ms_p99", ""),
        "rss_mb": memory,
        "warmup_s": warmup,
        "rss_growth_after_warmup_mb": round(growth, 1),
        "rss_peak_above_warmup_mb": round(peak, 1),
        "node_exit_code": node_proc.returncode,
        "node_params": node_params,
        "detector_delay_ms": list(delay) if delay else None,
        "unsynchronised_share": round(int(v.get("rejected.unsynchronised", 0)) / max(1, n_in), 4),
        "lost_by_why": {k.split(".", 1)[1]: int(x) for k, x in v.items() if k.startswith("lost.")},
        "sync_matched": int(v.get("sync_matched", 0)),
    }
    result["load_average_1min"] = [round(load_before, 2), round(os.getloadavg()[0], 2)]
    write_result(args.out, _stored(args.out, args.run, result), __file__, argv, record=result)
    print(f"{'input rate':<28}{result['input_rate_hz']:>10} Hz   ({n_pub} frames published)")
    print(f"{'output rate':<28}{result['output_rate_hz']:>10} Hz   ({n_out} refined_poses received)")
    print(f"{'node in / refined':<28}{n_in:>10} / {refined}   (lost in transport {n_pub - n_in})")
    print(
        f"{'received per input':<28}{' / '.join(str(n) for n in received.values()):>10}   "
        f"(lost in transport {lost_by_input}; node saw {v.get('frames_without_depth', 0)} frames without depth)"
    )
    print(f"{'dropped: replaced':<28}{replaced:>10}")
    print(f"{'dropped: rejected (all)':<28}{rejected:>10}   {result['rejected_by_reason']}")
    print(f"{'in == refined + rejected':<28}{balanced!s:>10}")
    if delay:
        print(f"{'unsynchronised share':<28}{result['unsynchronised_share']:>10}   lost: {result['lost_by_why']}")
    print(f"{'latency p50 / p99':<28}{result['latency_ms_p50']:>10} / {result['latency_ms_p99']} ms")
    print(f"{'RSS start / end':<28}{memory[0][1] if memory else 0:>10} / {memory[-1][1] if memory else 0} MiB")
    print(f"{'RSS growth after warm-up':<28}{growth:>10.1f} MiB (limit {MAX_GROWTH_MB:g}; peak +{peak:.1f})")
    # transport loss is reported (per input), not a failure: the node cannot prevent it, only count it
    if not balanced or growth >= MAX_GROWTH_MB or node_proc.returncode != 0:
        rc = 1
    return rc


if __name__ == "__main__":
    sys.exit(main())
