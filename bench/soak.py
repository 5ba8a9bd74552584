"""Soak the refiner node through rclpy: frames at 10 Hz (heavier than it can refine) for --seconds.

Starts ``python -m spore_ros.node.refiner`` as a child process on an isolated graph (LOCALHOST discovery, random
domain id), plays the demo bag's frames in a loop with fresh, increasing stamps, and records

- input rate (frames published), output rate (refined_poses received),
- drops from the node's own counters on /diagnostics: ``frames_replaced`` (keep-latest worker) and
  ``frames_rejected`` (all reasons), and the balance ``frames_in == refined + rejected`` (replaced is one of
  the rejection reasons) after a drain period,
- transport: messages published per input against the node's ``received.<input>`` counts (what the middleware
  lost before any callback ran) and the node's own estimate ``frames_without_depth`` (frames whose other inputs
  arrived but whose depth image never did),
- latency (publish -> refined_poses received, per stamp) p50 / p99,
- resident memory of the node process (plus its worker process) every few seconds, and its growth after warm-up (median of the last
  quarter minus median of the first quarter; must stay < 50 MB).

    .venv/bin/python bench/soak.py                 # 10 minutes, bench/results/soak.json
    .venv/bin/python bench/soak.py --seconds 20 --out /tmp/soak.json
"""
from __future__ import annotations

import argparse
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


def percentile(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    s = sorted(values)
    return s[min(len(s) - 1, int(round(q / 100.0 * (len(s) - 1))))]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=600.0, help="publishing time (default 600 = 10 minutes)")
    ap.add_argument("--rate", type=float, default=10.0, help="input frames per second (default 10)")
    ap.add_argument("--backend", default="icp", help="refiner.backend of the node (default icp)")
    ap.add_argument("--worker", default="process", choices=("process", "thread"),
                    help="refiner.worker of the node (default process)")
    ap.add_argument("--warmup", type=float, default=None, help="seconds before the memory baseline (default 20%%)")
    ap.add_argument("--bag", type=Path, default=ROOT / "bags" / "demo.mcap")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "soak.json")
    args = ap.parse_args(argv)
    if args.seconds <= 0 or args.rate <= 0:
        ap.error("--seconds and --rate must be > 0")
    warmup = args.warmup if args.warmup is not None else 0.2 * args.seconds

    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.serialization import deserialize_message
    from rosbags.typesys import Stores, get_typestore

    from msg_bridge.contract import INPUTS, NODE_NAME, OUTPUTS, TOPIC_DIAGNOSTICS, TOPIC_REFINED_POSES
    from msg_bridge.diagnostics import diagnostics_to_dicts
    from msg_bridge.types import RCLPY_TYPES
    from spore_ros.tools.bag_io import read_frames
    from spore_ros.node.qos import make_qos

    classes = {name: RCLPY_TYPES.cls(typename) for name, typename in INPUTS.items()}
    poses_cls = RCLPY_TYPES.cls(OUTPUTS[TOPIC_REFINED_POSES])
    diagnostics_cls = RCLPY_TYPES.cls(OUTPUTS[TOPIC_DIAGNOSTICS])
    store = get_typestore(Stores.ROS2_JAZZY)
    frames = [{r: deserialize_message(bytes(store.serialize_cdr(getattr(bf, r), getattr(bf, r).__msgtype__)), c)
               for r, c in classes.items()} for bf in read_frames(args.bag) if bf.complete]

    domain = random.SystemRandom().randint(101, 200)
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", PYTHONUNBUFFERED="1")
    os.environ.update(ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    log_path = args.out.with_suffix(".node.log")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    log_fh = open(log_path, "wb")
    node_proc = subprocess.Popen(
        [sys.executable, "-m", "spore_ros.node.refiner", "--ros-args", "-p", f"refiner.backend:={args.backend}",
         "-p", f"refiner.worker:={args.worker}"],
        env=env, stdout=log_fh, stderr=subprocess.STDOUT, cwd=str(ROOT), start_new_session=True)

    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain)
    node = rclpy.create_node("spore_soak", context=ctx)
    qos = make_qos("reliable", 10)
    pubs = {r: node.create_publisher(c, r, qos) for r, c in classes.items()}
    lock = threading.Lock()
    sent: dict[int, float] = {}
    latencies: list[float] = []
    received: list[float] = []
    node_values: dict[str, str] = {}

    def on_poses(msg: Any) -> None:
        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        with lock:
            t = sent.pop(stamp, None)
            received.append(time.monotonic())
            if t is not None:
                latencies.append((time.monotonic() - t) * 1000.0)

    def on_diag(msg: Any) -> None:
        for st in diagnostics_to_dicts(msg):
            if st["name"] == NODE_NAME and "silent_inputs" in st["values"]:
                with lock:
                    node_values.clear()
                    node_values.update(st["values"])

    def worker_pid() -> int:
        with lock:
            return int(node_values.get("worker_pid", 0))

    node.create_subscription(poses_cls, TOPIC_REFINED_POSES, on_poses, qos)
    node.create_subscription(diagnostics_cls, TOPIC_DIAGNOSTICS, on_diag, qos)
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    spin = threading.Thread(target=executor.spin, daemon=True)
    spin.start()

    rc = 0
    memory: list[tuple[float, float]] = []
    n_pub = 0
    try:
        deadline = time.monotonic() + 120.0
        while not (all(p.get_subscription_count() > 0 for p in pubs.values())
                   and node.count_publishers("/refined_poses") > 0):
            if time.monotonic() > deadline or node_proc.poll() is not None:
                raise RuntimeError(f"the refiner did not come up; see {log_path}")
            time.sleep(0.2)
        time.sleep(1.0)  # let the reliable publishers match before the first frame
        print(f"soak: node up (pid {node_proc.pid}, domain {domain}), publishing {args.rate:g} Hz for "
              f"{args.seconds:g} s with backend {args.backend}")
        t0 = time.monotonic()
        stamp = 1_800_000_000_000_000_000
        period = 1.0 / args.rate
        next_mem = t0
        while (now := time.monotonic()) - t0 < args.seconds:
            msgs = frames[n_pub % len(frames)]
            stamp += int(period * 1e9)
            for m in msgs.values():
                m.header.stamp.sec, m.header.stamp.nanosec = divmod(stamp, 1_000_000_000)
            with lock:
                sent[stamp] = time.monotonic()
            for r in classes:
                pubs[r].publish(msgs[r])
            n_pub += 1
            if now >= next_mem:
                memory.append((round(now - t0, 1), round(tree_rss_mb(node_proc.pid, worker_pid()), 1)))
                next_mem = now + max(2.0, args.seconds / 100.0)
            if node_proc.poll() is not None:
                raise RuntimeError(f"the refiner died (exit {node_proc.returncode}); see {log_path}")
            time.sleep(max(0.0, t0 + n_pub * period - time.monotonic()))
        t_pub = time.monotonic() - t0
        # drain: the frame being refined finishes, the node's status (published every second) catches up
        drain_deadline = time.monotonic() + 30.0
        last_values: dict[str, str] = {}
        while time.monotonic() < drain_deadline:
            time.sleep(1.0)
            with lock:
                v = dict(node_values)
            n_in = int(v.get("frames_in", -1))
            settled = (n_in >= 0 and int(v.get("frames_refined", 0)) + int(v.get("frames_rejected", 0)) == n_in
                       and all(int(v.get(f"received.{r}", -1)) >= n_pub for r in classes))
            if settled and v == last_values:  # two equal statuses in a row: nothing more in flight
                break
            last_values = v
        memory.append((round(time.monotonic() - t0, 1), round(tree_rss_mb(node_proc.pid, worker_pid()), 1)))
    finally:
        if node_proc.poll() is None:
            node_proc.send_signal(signal.SIGINT)
            try:
                node_proc.wait(10)
            except subprocess.TimeoutExpired:
                node_proc.kill()
                node_proc.wait(5)
                rc = 1
        executor.shutdown(timeout_sec=2)
        spin.join(5)
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
        log_fh.close()

    with lock:
        v = dict(node_values)
        lat = list(latencies)
        n_out = len(received)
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
    received = {r: int(v.get(f"received.{r}", 0)) for r in classes}
    lost_by_input = {r: n_pub - n for r, n in received.items()}
    balanced = refined + rejected == n_in and n_out == refined and received["depth"] == n_in
    no_transport_loss = all(n == 0 for n in lost_by_input.values())
    result = {
        "seconds": args.seconds,
        "backend": args.backend,
        "worker": args.worker,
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
        "rss_mb": memory,
        "warmup_s": warmup,
        "rss_growth_after_warmup_mb": round(growth, 1),
        "rss_peak_above_warmup_mb": round(peak, 1),
        "node_exit_code": node_proc.returncode,
    }
    args.out.write_text(json.dumps(result, indent=1))
    print(f"{'input rate':<28}{result['input_rate_hz']:>10} Hz   ({n_pub} frames published)")
    print(f"{'output rate':<28}{result['output_rate_hz']:>10} Hz   ({n_out} refined_poses received)")
    print(f"{'node in / refined':<28}{n_in:>10} / {refined}   (lost in transport {n_pub - n_in})")
    print(f"{'received per input':<28}{' / '.join(str(n) for n in received.values()):>10}   "
          f"(lost in transport {lost_by_input}; node saw {v.get('frames_without_depth', 0)} frames without depth)")
    print(f"{'dropped: replaced':<28}{replaced:>10}")
    print(f"{'dropped: rejected (all)':<28}{rejected:>10}   {result['rejected_by_reason']}")
    print(f"{'in == refined + rejected':<28}{str(balanced):>10}")
    print(f"{'latency p50 / p99':<28}{result['latency_ms_p50']:>10} / {result['latency_ms_p99']} ms")
    print(f"{'RSS start / end':<28}{memory[0][1] if memory else 0:>10} / {memory[-1][1] if memory else 0} MiB")
    print(f"{'RSS growth after warm-up':<28}{growth:>10.1f} MiB (limit {MAX_GROWTH_MB:g}; peak +{peak:.1f})")
    print(f"wrote {args.out}")
    # transport loss is reported (per input), not a failure: the node cannot prevent it, only count it
    if not balanced or growth >= MAX_GROWTH_MB or node_proc.returncode != 0:
        rc = 1
    return rc


if __name__ == "__main__":
    sys.exit(main())
