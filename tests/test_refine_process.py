"""The spawned worker process: its numeric libraries run on the thread count the node asks for."""
from __future__ import annotations

import pytest

from spore_ros.node.worker import ProcessRefiner, WorkerConfig


@pytest.mark.slow
@pytest.mark.parametrize("threads", [1, 2])
def test_worker_threads_reach_the_child_libraries(threads):
    """1 differs from torch's default on this 2-core machine, so the parameter, not the default, is measured."""
    proc = ProcessRefiner(WorkerConfig("ycbv", "spore", threads=threads))
    try:
        info = proc.start()
    finally:
        proc.close()
    assert info["backend"] == "spore" and info["threads"] == threads
