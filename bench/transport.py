"""What a camera driver and a consumer see of the node's transport: frames received, stamp-to-output latency, stalls.

For each cell an rclpy publisher process (a camera driver: depth 32FC1 + mask + camera_info + initial_poses made
from the demo bag's frames, resized) publishes for --seconds at a rate, with reliable or best-effort QoS, at
640 x 480 or 1280 x 720, into the refiner (bench/soak.py's pieces: graph, node process, client), idle (backend
``init``) or busy (backend ``spore_icp``), and collects refined_poses. Set-ups (:data:`SETUPS`):

- ``defaults``: the node's defaults (best-effort subscriptions, camera_info latest, the shipped Fast DDS profile),
  the driver with the profile too (as the launch file sets it);
- ``defaults_driver_without_profile``: the same node, the driver at Fast DDS's defaults (what drivers ship): with
  ``auto`` reliability a reliable driver is subscribed reliable, and its lost fragments are sent again;
- ``best_effort_driver_without_profile``: best-effort subscriptions fixed (``qos.*.reliability: best_effort``, the
  default before ``auto``), the driver at Fast DDS's defaults: what ``auto`` changes;
- ``reliable_by_stamp``: reliable subscriptions, camera_info matched by stamp, no profile anywhere.

Per cell: share of frames the node received (its ``received.depth`` / frames published), stamp-to-output p50 /
p99 (refined_poses received minus the input stamp, the wall clock as the node's), stalls (gaps between
consecutive outputs longer than 2 x the frame time = max(frame period, the backend's frame time)), and the
targets: >= 95 % received when idle (on the node's defaults), no stalls, p99 <= 2 x the backend's frame time + one frame
period. The backend's frame time is the node's ``worker_ms_mean``: how long the worker is busy per frame (frame
sent, refined, outputs built and returned), not only ``refine_ms_mean`` (the pipeline's refinement).

    .venv/bin/python bench/transport.py                        # ~7 minutes, bench/results/transport.json
    .venv/bin/python bench/transport.py --cells quick --seconds 5
    .venv/bin/python bench/transport.py --cells qos --seconds 10   # 640 x 480 at 15 Hz, drivers without the profile
"""

from __future__ import annotations

import argparse
import array
import itertools
import json
import os
import platform
import random
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

BENCH = Path(__file__).resolve().parent
sys.path.insert(0, str(BENCH))

import soak  # noqa: E402  (graph_env, start_node, stop_node, bag_frames_rclpy, Client, percentile)
from results_io import machine_description, write_result  # noqa: E402

ROOT = soak.ROOT
SIZES = {"640x480": (640, 480), "1280x720": (1280, 720)}
#: set-up -> (the node's QoS and sync: its defaults or reliable by stamp, node has the profile, driver has it)
SETUPS = {
    "defaults": ("defaults", True, True),
    "defaults_driver_without_profile": ("defaults", True, False),
    "best_effort_driver_without_profile": ("best_effort", True, False),
    "reliable_by_stamp": ("reliable_by_stamp", False, False),
}
#: the node parameters of the ``reliable_by_stamp`` node: reliable subscriptions, camera_info matched by stamp
RELIABLE_BY_STAMP = [
    "-p",
    "sync.camera_info:=stamp",
    "-p",
    "sync.max_input_age_s:=0.0",
    "-p",
    "limits.max_pixels:=16777216",
] + [a for t in ("depth", "camera_info", "masks", "initial_poses") for a in ("-p", f"qos.{t}.reliability:=reliable")]
#: the node parameters of the ``best_effort`` node: every input subscription fixed best effort
BEST_EFFORT = [
    a for t in ("depth", "camera_info", "masks", "initial_poses") for a in ("-p", f"qos.{t}.reliability:=best_effort")
]


def cells(kind: str) -> list[dict[str, Any]]:
    """The cells of a run, grouped by node (setup's node side, backend) so that each node starts once."""
    both, full = ("reliable", "best_effort"), kind == "full"
    if kind == "qos":  # a camera driver at 640 x 480, 15 Hz, with and without the profile, idle node
        return [
            dict(setup=s, backend="init", rate=15, reliability=q, size="640x480", encoding=e)
            for s, qs, encodings in (
                ("defaults", both, ("16UC1",)),
                ("defaults_driver_without_profile", both, ("16UC1", "32FC1")),
                ("best_effort_driver_without_profile", ("reliable",), ("16UC1",)),
            )
            for q in qs
            for e in (encodings if q == "reliable" else encodings[:1])
        ]
    rates, sizes = ((10, 30), tuple(SIZES)) if full else ((30,), ("1280x720",))
    # busy cells at the highest rate only, reliable by stamp with the reliable publisher it can hear (plus one
    # best-effort cell to show the mismatch): ~21 cells, about 7 minutes
    groups = [
        ("defaults", "init", rates, both, sizes),
        ("defaults_driver_without_profile", "init", (30,), both, ("1280x720",)),
        ("defaults", "spore_icp", (30,), both, sizes),
        ("reliable_by_stamp", "init", rates, ("reliable",), sizes),
        ("reliable_by_stamp", "init", (10,), ("best_effort",), ("640x480",)),
        ("reliable_by_stamp", "spore_icp", (30,), ("reliable",), sizes),
    ]
    if not full:
        groups = [g for g in groups if g[0] != "defaults_driver_without_profile"]
    return [
        dict(setup=s, backend=b, rate=r, reliability=q, size=z)
        for s, b, rs, qs, zs in groups
        for r in rs
        for q in qs
        for z in zs
    ]


# ---------------------------------------------------------------------------------------------- the driver
def resized_frames(width: int, height: int, bag: Path, encoding: str = "32FC1") -> list[dict[str, Any]]:
    """The bag's frames at ``width`` x ``height`` (nearest neighbour): depth as 32FC1 metres (or ``encoding``
    ``16UC1``, millimetres: half the bytes), the mask as it is, camera_info with K / P scaled, initial_poses
    unchanged."""
    import numpy as np

    out = []
    for msgs in soak.bag_frames_rclpy(bag):
        d, m, info = msgs["depth"], msgs["masks"], msgs["camera_info"]
        rows = (np.arange(height) * d.height // height)[:, None]
        cols = (np.arange(width) * d.width // width)[None, :]
        depth_mm = np.frombuffer(bytes(d.data), np.uint16).reshape(d.height, d.width)[rows, cols]
        if encoding == "16UC1":
            d.encoding, d.is_bigendian, d.height, d.width, d.step = "16UC1", 0, height, width, 2 * width
            d.data = array.array("B", depth_mm.astype("<u2").tobytes())
        else:
            d.encoding, d.is_bigendian, d.height, d.width, d.step = "32FC1", 0, height, width, 4 * width
            d.data = array.array("B", (depth_mm * np.float32(1e-3)).astype("<f4").tobytes())
        mask = np.frombuffer(bytes(m.data), np.uint16).reshape(m.height, m.width)[rows, cols]
        m.height, m.width, m.step, m.data = height, width, 2 * width, array.array("B", mask.astype("<u2").tobytes())
        sx, sy = width / info.width, height / info.height
        k, p = list(info.k), list(info.p)
        k[0], k[2], k[4], k[5] = k[0] * sx, k[2] * sx, k[4] * sy, k[5] * sy
        p[0], p[2], p[5], p[6] = p[0] * sx, p[2] * sx, p[5] * sy, p[6] * sy
        info.k, info.p, info.width, info.height = k, p, width, height
        out.append(msgs)
    return out


def run_driver(cfg: dict[str, Any]) -> dict[str, Any]:
    """One cell's publisher + collector (runs in its own process: its Fast DDS profile is the cell's)."""
    width, height = SIZES[cfg["size"]]
    frames = resized_frames(width, height, Path(cfg["bag"]), cfg.get("encoding", "32FC1"))
    client = soak.Client(cfg["domain"], "spore_transport_driver", reliability=cfg["reliability"], depth=5)
    try:
        deadline = time.monotonic() + 30.0
        while client.node.count_subscribers("/depth") == 0 or client.status_count == 0:
            if time.monotonic() > deadline:
                raise RuntimeError("no refiner on the graph")
            time.sleep(0.1)
        matched = all(p.get_subscription_count() > 0 for p in client.pubs.values())
        t_match = time.monotonic() + 3.0
        while not matched and time.monotonic() < t_match:  # an incompatible QoS never matches
            time.sleep(0.1)
            matched = all(p.get_subscription_count() > 0 for p in client.pubs.values())
        adapt_s = wait_adapted(client, cfg["reliability"]) if cfg.get("auto") else None
        time.sleep(0.5)
        if cfg.get("warmup"):  # a node's first frames load and compile (seconds): not what a cell measures
            for k in range(3):
                client.publish(frames[k % len(frames)], time.time_ns())
                time.sleep(0.5)
            client.wait_settled(
                30.0, lambda v: int(v["frames_in"]) == int(v["frames_refined"]) + int(v["frames_rejected"])
            )
        before = client.wait_settled(6.0)
        period, n, stamps = 1.0 / cfg["rate"], 0, []
        t0 = time.monotonic()
        while time.monotonic() - t0 < cfg["seconds"]:
            stamps.append(max(stamps[-1] + 1 if stamps else 0, time.time_ns()))
            client.publish(frames[n % len(frames)], stamps[-1])
            n += 1
            time.sleep(max(0.0, t0 + n * period - time.monotonic()))
        rate = n / (time.monotonic() - t0)
        during = client.node_values()  # the node status at the end of the stream (short_inputs: a 5 s window)
        after = client.wait_settled(
            8.0, lambda v: int(v["frames_in"]) == int(v["frames_refined"]) + int(v["frames_rejected"])
        )
        with client.lock:
            outputs = [(t, s) for t, s in client.outputs if s in set(stamps)]
    finally:
        client.close()
    return {
        "published": n,
        "rate_hz": round(rate, 2),
        "matched": matched,
        "qos_adapt_s": adapt_s,
        "outputs": outputs,
        "stamps": stamps,
        "before": before,
        "during": during,
        "after": after,
    }


def wait_adapted(client: Any, reliability: str, timeout_s: float = 15.0) -> float:
    """Seconds until the node's /depth subscription has ``reliability`` (``qos.*.reliability: auto`` follows the
    publishers: a new one is looked at within a second) and has matched every publisher again; RuntimeError after
    ``timeout_s``. A cell measures the steady state: the switch costs about a second of frames, once."""
    from rclpy.qos import ReliabilityPolicy

    from msg_bridge.contract import NODE_NAME

    want = ReliabilityPolicy.RELIABLE if reliability == "reliable" else ReliabilityPolicy.BEST_EFFORT
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        subs = [s for s in client.node.get_subscriptions_info_by_topic("/depth") if s.node_name == NODE_NAME]
        adapted = bool(subs) and all(s.qos_profile.reliability == want for s in subs)
        if adapted and all(p.get_subscription_count() > 0 for p in client.pubs.values()):
            return round(time.monotonic() - t0, 2)
        time.sleep(0.05)
    raise RuntimeError(f"the node's /depth subscription is not {reliability} after {timeout_s} s")


# ---------------------------------------------------------------------------------------------- one cell
def measure(cell: dict[str, Any], raw: dict[str, Any]) -> dict[str, Any]:
    """The figures of one cell from the driver's raw record."""
    before, after, outputs = raw["before"], raw["after"], sorted(raw["outputs"])
    received = int(after.get("received.depth", 0)) - int(before.get("received.depth", 0))
    lat = [(t - s) * 1e-6 for t, s in outputs]
    refine_ms = float(after.get("refine_ms_mean", 0) or 0)
    worker_ms = float(after.get("worker_ms_mean", 0) or 0)
    period_ms = 1000.0 / cell["rate"]
    frame_ms = max(period_ms, worker_ms)
    gaps = [(b[0] - a[0]) * 1e-6 for a, b in itertools.pairwise(outputs)]
    stalls = [g for g in gaps if g > 2 * frame_ms]
    share = received / raw["published"] if raw["published"] else 0.0
    p99 = soak.percentile(lat, 99)
    out = dict(
        cell,
        published=raw["published"],
        rate_hz=raw["rate_hz"],
        qos_matched=raw["matched"],
        qos_adapt_s=raw.get("qos_adapt_s"),
        received_share=round(share, 3),
        outputs=len(outputs),
        refined_share=round(len(outputs) / raw["published"], 3) if raw["published"] else 0.0,
        stamp_latency_ms_p50=round(soak.percentile(lat, 50), 1),
        stamp_latency_ms_p99=round(p99, 1),
        node_stamp_latency_ms_p50=after.get("stamp_latency_ms_p50", ""),
        node_stamp_latency_ms_p99=after.get("stamp_latency_ms_p99", ""),
        refine_ms_mean=refine_ms,
        worker_ms_mean=worker_ms,
        frame_ms=round(frame_ms, 1),
        stalls=len(stalls),
        max_gap_ms=round(max(gaps), 1) if gaps else None,
        qos_depth=after.get("qos.depth", ""),
        transport_lost_depth=int(after.get("transport_lost.depth", 0) or 0)
        - int(before.get("transport_lost.depth", 0) or 0),
        short_inputs_during=raw.get("during", {}).get("short_inputs", ""),
        rejected={
            k.split(".", 1)[1]: int(after[k]) - int(before.get(k, 0))
            for k in after
            if k.startswith("rejected.") and int(after[k]) != int(before.get(k, 0))
        },
    )
    idle = cell["backend"] == "init"
    out["target_received"] = (share >= 0.95) if idle and SETUPS[cell["setup"]][0] == "defaults" else None
    out["target_no_stalls"] = not stalls and bool(outputs)
    out["target_p99"] = bool(lat) and p99 <= 2 * worker_ms + period_ms
    return out


def node_args(setup: str, backend: str) -> list[str]:
    args = ["-p", f"refiner.backend:={backend}", "-p", "diagnostics.period_s:=0.5", "-p", "watchdog.timeout_s:=60.0"]
    return args + {"reliable_by_stamp": RELIABLE_BY_STAMP, "best_effort": BEST_EFFORT}.get(SETUPS[setup][0], [])


def run_cells(todo: list[dict[str, Any]], seconds: float, bag: Path, log_dir: Path) -> list[dict[str, Any]]:
    results: list[dict[str, Any]] = []
    node = None
    key = None
    try:
        for cell in todo:
            node_side, node_profile, driver_profile = SETUPS[cell["setup"]]
            if key != (node_side, node_profile, cell["backend"]):
                if node is not None:
                    soak.stop_node(node[0])
                    node[1].close()
                key = (node_side, node_profile, cell["backend"])
                domain = random.SystemRandom().randint(150, 230)
                log = log_dir / f"transport_{node_side}_{cell['backend']}.node.log"
                env = soak.graph_env(domain, soak.FASTDDS_PROFILE if node_profile else None)
                node = soak.start_node(node_args(cell["setup"], cell["backend"]), env, log)
                warmup = True
            cfg = dict(cell, seconds=seconds, domain=domain, bag=str(bag), warmup=warmup, auto=node_side == "defaults")
            warmup = False
            env = soak.graph_env(domain, soak.FASTDDS_PROFILE if driver_profile else None)
            proc = subprocess.run(
                [sys.executable, str(Path(__file__)), "--driver", json.dumps(cfg)],
                env=env,
                capture_output=True,
                text=True,
                timeout=seconds + 120,
            )
            lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
            if proc.returncode != 0 or not lines:
                raise RuntimeError(f"driver failed for {cell}:\n{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}")
            results.append(measure(cell, json.loads(lines[-1])))
            print(row(results[-1]), flush=True)
    finally:
        if node is not None:
            soak.stop_node(node[0])
            node[1].close()
    return results


# ---------------------------------------------------------------------------------------------- report
HEADER = (
    f"{'setup':<35}{'backend':<10}{'Hz':>4} {'QoS pub':<12}{'size':<9}{'':<6}{'recv %':>7}{'out':>5}"
    f"{'p50 ms':>8}{'p99 ms':>8}{'frame ms':>9}{'stalls':>7}{'max gap':>8}  targets"
)


def row(r: dict[str, Any]) -> str:
    marks = "".join(
        {True: "+", False: "-", None: "."}[r[k]] for k in ("target_received", "target_no_stalls", "target_p99")
    )
    return (
        f"{r['setup']:<35}{r['backend']:<10}{r['rate']:>4} {r['reliability']:<12}{r['size']:<9}"
        f"{r.get('encoding', ''):<6}"
        f"{100 * r['received_share']:>7.1f}{r['outputs']:>5}{r['stamp_latency_ms_p50']:>8}"
        f"{r['stamp_latency_ms_p99']:>8}{r['frame_ms']:>9}{r['stalls']:>7}{r['max_gap_ms']!s:>8}  {marks}"
    )


def middleware() -> str:
    """The Python and ROS stack the cells run on."""
    return f"Python {platform.python_version()}, rclpy 7.1 (Jazzy wheels), Fast DDS 2.14, rmw_fastrtps_cpp"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=6.0, help="publishing time per cell (default 6)")
    ap.add_argument("--cells", choices=("full", "quick", "qos"), default="full")
    ap.add_argument("--bag", type=Path, default=ROOT / "bags" / "demo.mcap")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "transport.json")
    ap.add_argument("--driver", help=argparse.SUPPRESS)  # internal: one cell's publisher process
    args = ap.parse_args(argv)
    if args.driver:
        raw = run_driver(json.loads(args.driver))
        print(json.dumps(raw))
        return 0
    load_start = os.getloadavg()
    print(f"{machine_description()}, load average {', '.join(f'{x:.2f}' for x in load_start)}; {middleware()}")
    print(HEADER)
    t0 = time.monotonic()
    import tempfile

    log_dir = Path(tempfile.mkdtemp(prefix="spore_transport_"))  # the nodes' logs, not results
    results = run_cells(cells(args.cells), args.seconds, args.bag, log_dir)
    took = time.monotonic() - t0

    def met(rows: list[dict[str, Any]], key: str) -> bool | None:  # None: not applicable to these cells
        marks = [r[key] for r in rows if r[key] is not None]
        return all(marks) if marks else None

    groups = dict.fromkeys((r["setup"], r["backend"]) for r in results)
    summary = {
        f"{s} / {b}": {
            k: met([r for r in results if (r["setup"], r["backend"]) == (s, b)], k)
            for k in ("target_received", "target_no_stalls", "target_p99")
        }
        for s, b in groups
    }
    result = {
        "load_average_start": load_start,
        "middleware": middleware(),
        "seconds_per_cell": args.seconds,
        "took_s": round(took, 1),
        "targets_met": summary,
        "cells": results,
    }
    write_result(args.out, result, __file__, argv)
    print("targets (+ met, - missed, . n/a): received >= 95 % when idle, no stalls, p99 <= 2 x frame + period")
    for name, met in summary.items():
        print(f"  {name:<42}{met}")
    print(f"{took:.0f} s; node logs in {log_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
