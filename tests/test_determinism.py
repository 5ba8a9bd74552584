"""Replaying the same bag twice gives byte-identical refined poses (CDR bytes of every /refined_poses message).

The two replays run as separate processes with different hash seeds and thread counts, so that nothing that
varies between runs (dict order of hashed keys, thread scheduling in BLAS / torch reductions) can leak into
the poses. Parametrised over the backends available at collection time: icp always, spore_icp (the policy and
both ICPs) once its weights ship (a separate test insists on them as soon as the learned backend module exists).
With a YCB-Video models folder of points.xyz only, whose meshes each replay reconstructs itself, the whole output bag
is the same
but for the timings on /diagnostics.
"""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest
from mcap.reader import make_reader
from test_model_io import write_points_only_models

from spore_ros.tools.bag_io import OUTPUT_TOPICS, iter_messages

ROOT = Path(__file__).resolve().parents[1]
DEMO_BAG = ROOT / "bags" / "demo.mcap"
SPORE_MODULE = ROOT / "spore_core" / "agent" / "refiner.py"
MAX_FRAMES = 2
#: objects of the demo bag's first frame (the points-only replay refines that frame alone)
FIRST_FRAME_IDS = [4, 5, 7, 8, 11, 18]
DIAGNOSTICS = OUTPUT_TOPICS["/diagnostics"]


def _spore_weights() -> Path | None:
    if not SPORE_MODULE.exists():
        return None
    from spore_core.agent.refiner import DEFAULT_WEIGHTS

    return Path(DEFAULT_WEIGHTS)


def available_backends() -> list[str]:
    backends = ["init", "icp"]
    weights = _spore_weights()
    if weights is not None and weights.exists():
        backends.append("spore_icp")  # the default backend: the policy, its polish and the ICP from the inits
    return backends


def _start_replay(
    out: Path, backend: str, hash_seed: str, threads: str, *extra: str, frames: int = MAX_FRAMES
) -> subprocess.Popen:
    """``spore replay`` of the demo bag into ``out`` as a separate process with its own hash seed and thread count,
    started and not waited for (see :func:`_finish`): replays that are compared run side by side."""
    env = dict(os.environ, PYTHONHASHSEED=hash_seed, OMP_NUM_THREADS=threads, MKL_NUM_THREADS=threads)
    cmd = [
        sys.executable,
        "-c",
        "import sys; from spore_ros.tools.cli import main; sys.exit(main(sys.argv[1:]))",
        "replay",
        str(DEMO_BAG),
        "--out",
        str(out),
        "--backend",
        backend,
        "--max-frames",
        str(frames),
        *extra,
    ]
    return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _finish(*procs: subprocess.Popen) -> None:
    """Wait for replays started by :func:`_start_replay`; each must exit 0."""
    for proc in procs:
        try:
            output, _ = proc.communicate(timeout=300)
        except subprocess.TimeoutExpired:
            proc.kill()
            output, _ = proc.communicate()
        assert proc.returncode == 0, output


@pytest.fixture(scope="module")
def replays(tmp_path_factory: pytest.TempPathFactory) -> Callable[..., list[Path]]:
    """``replays((backend, hash_seed, threads), ...)`` -> the output bags of those replays of the demo bag
    (:data:`MAX_FRAMES` frames), the missing ones run side by side; each replay runs once per module, so that the
    test that the comparison can fail reuses the outputs that the equality tests compared."""
    root = tmp_path_factory.mktemp("replays")
    done: dict[tuple[str, str, str], Path] = {}

    def get(*runs: tuple[str, str, str]) -> list[Path]:
        missing = [r for r in dict.fromkeys(runs) if r not in done]
        procs = [_start_replay(root / f"{'_'.join(r)}.mcap", *r) for r in missing]
        _finish(*procs)
        done.update((r, root / f"{'_'.join(r)}.mcap") for r in missing)
        return [done[r] for r in runs]

    return get


def _refined_pose_bytes(path: Path) -> list[tuple[int, bytes]]:
    """(log time ns, raw CDR bytes) of every /refined_poses message, in file order."""
    with open(path, "rb") as fh:
        return [
            (m.log_time, bytes(m.data))
            for _, ch, m in make_reader(fh).iter_messages(topics=[OUTPUT_TOPICS["refined_poses"]], log_time_order=False)
        ]


@pytest.mark.slow
@pytest.mark.parametrize("backend", available_backends())
def test_replaying_twice_gives_byte_identical_refined_poses(replays, backend):
    a, b = replays((backend, "1", "1"), (backend, "12345", "2"))  # (backend, hash seed, threads)
    pa, pb = _refined_pose_bytes(a), _refined_pose_bytes(b)
    assert len(pa) == MAX_FRAMES, pa
    assert [t for t, _ in pa] == [t for t, _ in pb]
    for (t, x), (_, y) in zip(pa, pb):
        assert x == y, f"refined poses of frame {t} differ between two replays ({backend})"


def _output_bag(path: Path) -> list[tuple[str, int, object]]:
    """(topic, log time ns, content) of every message of ``path`` in file order: the raw CDR bytes, except on
    /diagnostics, whose statuses are taken without their wall-clock values (``ms_*`` keys)."""
    out: list[tuple[str, int, object]] = []
    with open(path, "rb") as fh:
        raw = [
            (ch.topic, m.log_time, bytes(m.data)) for _, ch, m in make_reader(fh).iter_messages(log_time_order=False)
        ]
    diagnostics = iter(iter_messages(path, [DIAGNOSTICS]))
    for topic, t, data in raw:
        if topic == DIAGNOSTICS:
            msg = next(diagnostics).msg
            data = [
                (
                    s.level,
                    s.name,
                    s.message,
                    s.hardware_id,
                    [(v.key, v.value) for v in s.values if not v.key.startswith("ms_")],
                )
                for s in msg.status
            ]
        out.append((topic, t, data))
    return out


@pytest.mark.slow
def test_replaying_twice_with_points_only_models_gives_the_same_bag(tmp_path):
    """Every replay meshes the points.xyz models itself (Poisson reconstruction): both must get the same
    meshes, hence the same refined poses, markers and detections."""
    models = write_points_only_models(tmp_path / "models", FIRST_FRAME_IDS)
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    _finish(
        _start_replay(a, "icp", "3", "1", "--objects", str(models), frames=1),
        _start_replay(b, "icp", "54321", "2", "--objects", str(models), frames=1),
    )
    ma, mb = _output_bag(a), _output_bag(b)
    assert {t for t, _, _ in ma} >= {OUTPUT_TOPICS[k] for k in ("refined_poses", "/diagnostics", "refined_markers")}
    assert [(t, s) for t, s, _ in ma] == [(t, s) for t, s, _ in mb]
    for (topic, t, x), (_, _, y) in zip(ma, mb):
        assert x == y, f"{topic} at {t} differs between two replays with points-only models"


@pytest.mark.slow
def test_refined_poses_bytes_change_when_the_poses_do(replays):
    """The comparison above can fail: different backends give different bytes for the same frames."""
    a, b = replays(("init", "1", "1"), ("icp", "1", "1"))
    assert [x for _, x in _refined_pose_bytes(a)] != [x for _, x in _refined_pose_bytes(b)]


def test_learned_backend_ships_its_weights():
    """Once spore_core/agent/refiner.py exists, the default weights must exist too, so that the spore
    determinism case above is collected rather than silently left out."""
    weights = _spore_weights()
    if weights is None:
        return  # the learned backend module is not in the tree: nothing to ship yet
    assert weights.exists(), f"{weights} is missing: the spore backend cannot run and is not determinism-tested"
