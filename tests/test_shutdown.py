"""SIGINT / SIGTERM during refinement: the node and `spore replay` exit cleanly within 2 s, and the replay's
output MCAP is finalised (readable, with the frames written before the signal)."""

from __future__ import annotations

import itertools
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from spore_ros.tools.bag_io import OUTPUT_TOPICS, iter_messages

ROOT = Path(__file__).resolve().parents[1]
DEMO_BAG = ROOT / "bags" / "demo.mcap"
EXIT_WITHIN_S = 2.0


def _wait_exit(proc: subprocess.Popen, sig: int) -> tuple[int, float]:
    t0 = time.monotonic()
    proc.send_signal(sig)
    try:
        rc = proc.wait(EXIT_WITHIN_S + 8.0)  # generous cap so that a hang fails the assertion, not the harness
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5)
        return -9, time.monotonic() - t0
    return rc, time.monotonic() - t0


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_replay_interrupted_while_refining_finalises_its_output(tmp_path, sig):
    out = tmp_path / "out.mcap"
    cmd = [
        sys.executable,
        "-u",
        "-c",
        "import sys; from spore_ros.tools.cli import main; sys.exit(main(sys.argv[1:]))",
        "replay",
        str(DEMO_BAG),
        "--out",
        str(out),
        "--backend",
        "icp",
    ]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    first = proc.stdout.readline()  # the first frame is done: the second one is being refined now
    assert " objects " in first, first + proc.stderr.read()
    time.sleep(0.3)  # not a synchronisation: it puts the signal inside the second frame's ICP (about a second)
    rc, took = _wait_exit(proc, sig)
    err = proc.stderr.read()
    assert took < EXIT_WITHIN_S, f"replay took {took:.2f} s to exit after {sig!r}"
    assert rc == 130 and "interrupted" in err and str(out) in err, (rc, err)
    assert "Traceback" not in err, err
    n_written = sum(1 for _ in iter_messages(out, [OUTPUT_TOPICS["/diagnostics"]]))  # readable: finalised
    assert n_written >= 1


@pytest.mark.slow
def test_replay_stops_at_the_next_frame_when_the_interrupt_itself_was_lost(tmp_path):
    """A KeyboardInterrupt raised inside a finaliser or a C callback is printed and dropped by Python; the replay
    also records the signal and stops at the next frame boundary. Simulated: the record says SIGTERM from the
    start, no exception ever arrives, and the replay must still exit 130 with a finished, empty output bag."""
    out = tmp_path / "out.mcap"
    code = (
        "import sys; import spore_ros.tools.commands.replay as r; "
        "r._interrupt_on_signals = lambda: (lambda: 'SIGTERM'); "
        "from spore_ros.tools.cli import main; sys.exit(main(sys.argv[1:]))"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code, "replay", str(DEMO_BAG), "--out", str(out), "--backend", "init"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 130 and "interrupted (SIGTERM)" in proc.stderr, (proc.returncode, proc.stderr)
    assert sum(1 for _ in iter_messages(out, [OUTPUT_TOPICS["/diagnostics"]])) == 0  # readable, no frame refined


@pytest.mark.slow
@pytest.mark.ros
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_node_interrupted_while_refining_exits_cleanly(tmp_path, sig):
    from ros_harness import Harness, RefinerProcess, bag_frames, frame_msgs, pick_domain_id, ros_env, set_stamp

    domain = pick_domain_id()
    node = RefinerProcess(tmp_path / "node.log", ros_env(domain), ["-p", "refiner.backend:=icp"])
    harness = Harness(domain)
    try:
        harness.wait_connected(60.0)
        msgs = frame_msgs(bag_frames()[0])
        stamps = itertools.count(1_900_000_000_000_000_000, 100_000_000)

        def three_frames() -> None:  # the first frame refines (about a second); the others queue behind it
            for _ in range(3):
                harness.publish(set_stamp(msgs, next(stamps)))
                time.sleep(0.1)  # a 10 Hz camera's frame period, not a synchronisation

        # again until the node has one (its best-effort subscriptions may not have matched our publishers yet)
        harness.publish_until(three_frames, lambda: harness.counter("frames_in") >= 1, "a frame in", 5.0, 60.0)
        rc, took = _wait_exit(node.proc, sig)
        assert took < EXIT_WITHIN_S, f"node took {took:.2f} s to exit after {sig!r}:\n{node.log()}"
        assert rc == 0, f"exit code {rc}:\n{node.log()}"
        assert "Traceback" not in node.log(), node.log()
    finally:
        node.stop()
        harness.close()
