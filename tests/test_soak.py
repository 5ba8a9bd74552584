"""A short soak of the real node (bench/soak.py, ~20 s at 10 Hz with frames heavier than it can refine): every
frame the node received is accounted for (refined + rejected, replaced frames among the rejections) and its
resident memory does not grow after warm-up."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
@pytest.mark.ros
def test_short_soak_counts_every_drop_and_keeps_memory_flat(tmp_path):
    out = tmp_path / "soak.json"
    proc = subprocess.run(
        [sys.executable, str(ROOT / "bench" / "soak.py"), "--seconds", "20", "--warmup", "8", "--out", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert out.exists(), proc.stdout + proc.stderr
    r = json.loads(out.read_text())
    assert r["frames_published"] >= 150, r  # 10 Hz for 20 s, give or take a loaded machine
    assert r["node_frames_in"] > 0 and r["node_frames_refined"] > 0, r
    # frames are heavier than the node can refine: it must drop, and count what it drops
    assert r["node_frames_replaced"] > 0, r
    assert r["node_frames_in"] == r["node_frames_refined"] + r["node_frames_rejected"], r
    assert r["node_frames_rejected"] == sum(r["rejected_by_reason"].values()), r
    assert r["node_frames_replaced"] == r["rejected_by_reason"].get("replaced", 0), r
    assert r["refined_poses_received"] == r["node_frames_refined"], r
    # transport: every depth image the node counts as a frame is one its depth subscription delivered, and no
    # input delivered more messages than were published (lost ones are reported per input)
    assert r["worker"] == "process" and r["worker_deaths"] == 0, r
    assert r["received_by_input"]["depth"] == r["node_frames_in"], r
    assert all(
        0 <= r["lost_in_transport_by_input"][k] == r["frames_published"] - n for k, n in r["received_by_input"].items()
    ), r
    assert r["rss_growth_after_warmup_mb"] < 50.0, r["rss_mb"]
    assert r["node_exit_code"] == 0 and proc.returncode == 0, proc.stdout + proc.stderr
