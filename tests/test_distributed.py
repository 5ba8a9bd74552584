"""`--ray`: convert, eval and generate as Ray tasks give the serial run's output (bags byte for byte, eval.json but
for timings), also when a worker is killed mid-run; a real Ray runtime (``ray.init(num_cpus=2)``) and a real
``ray start --head`` cluster reached by its address, never a mock."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from spore_core.distributed import RayTarget, map_units
from spore_ros.tools.bop_convert import _bop_scene_dirs, _load_bop_frame, convert_bop
from spore_ros.tools.cli import main
from spore_ros.tools.eval_report import report
from spore_ros.tools.evaluation import (
    EvalJob,
    EvalRun,
    MethodRecord,
    evaluate_bag,
    evaluate_bags,
    merge_bag_records,
    without_timings,
)

ROOT = Path(__file__).resolve().parents[1]
RAY_ENV = {"RAY_DISABLE_USAGE_STATS": "1", "PYTHONPATH": f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
#: backend of the equality checks: generalized ICP, whose Open3D fits follow thread scheduling unless Open3D runs
#: on one thread, and which in a worker hands the registry's read-only arrays to Open3D (an object seen too small
#: takes its whole model as source)
BACKEND = "icp"


@pytest.fixture(scope="module")
def ray_runtime():
    """One local Ray runtime for the module (2 CPUs, no dashboard, 200 MB object store), shut down even on failure."""
    os.environ.update({k: v for k, v in RAY_ENV.items() if k != "PYTHONPATH"})
    import ray

    ray.init(address="local", num_cpus=2, include_dashboard=False, object_store_memory=200 << 20, log_to_driver=False)
    try:
        yield RayTarget("local", num_cpus=2)
    finally:
        ray.shutdown()


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """3 generated BOP scenes of 2 views each (`spore generate`, serial)."""
    out = tmp_path_factory.mktemp("dist") / "gen"
    assert main(["generate", "--out", str(out), "--scenes", "3", "--seed", "5", "--frames-per-scene", "2"]) == 0
    return out


@pytest.fixture(scope="module")
def bags(dataset: Path, registry) -> list[Path]:
    """The scenes converted serially: one bag per scene."""
    rep = convert_bop(dataset, dataset.parent / "bags", registry=registry, progress=False)
    return [Path(s.bag) for s in rep.scenes]


def dies_once(fn, state: Path, index_of, victim: int):
    """``fn`` whose call for unit ``victim`` SIGKILLs its own process the first time (a worker killed mid-run);
    attempts are counted in files under ``state``, so the retry (another worker process) goes through."""

    def wrapped(*args):
        k = index_of(*args)
        marker = state / f"attempt_{k}"
        with open(marker, "a") as fh:
            fh.write(f"{os.getpid()}\n")
        if k == victim and len(marker.read_text().split()) == 1:
            os.kill(os.getpid(), signal.SIGKILL)
        return fn(*args)

    return wrapped


def sha256s(folder: Path) -> dict[str, str]:
    """Relative path -> SHA-256 of every file under ``folder``."""
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


@pytest.mark.slow
def test_eval_on_ray_with_a_killed_worker_equals_serial(ray_runtime, bags, registry, tmp_path) -> None:
    serial = evaluate_bags(bags, registry, BACKEND, keep_frames=1)
    job = EvalJob(registry, serial_params(), ("init", BACKEND), 0, 1)
    unit = dies_once(evaluate_bag, tmp_path, lambda job, unit: unit[0], victim=1)
    run = EvalRun({n: MethodRecord(n) for n in job.methods}, [], [str(b) for b in bags])
    merge_bag_records(run, map_units(unit, enumerate(run.bags), job, ray_runtime), keep_frames=1)
    attempts = {p.name: len(p.read_text().split()) for p in tmp_path.iterdir()}
    assert attempts == {"attempt_0": 1, "attempt_1": 2, "attempt_2": 1}  # the killed unit ran again, once
    assert run.n_frames == serial.n_frames == 6  # no frame lost or counted twice
    for name in job.methods:
        assert len(run.methods[name].total_ms) == len(serial.methods[name].total_ms) == 6
        assert len(run.methods[name].statuses) == len(serial.methods[name].statuses)
    assert without_timings(report(run, registry)) == without_timings(report(serial, registry))
    assert run.frames[0].meta == serial.frames[0].meta and list(run.methods[BACKEND].poses) == [0]


def serial_params():
    from spore_ros.params import tool_params

    return tool_params(None, BACKEND)


@pytest.mark.slow
def test_convert_on_ray_with_a_killed_worker_is_byte_identical(ray_runtime, dataset, bags, registry, tmp_path) -> None:
    """The second frame of scene 1 kills its worker on the first attempt: the bag part is converted again and
    every bag and the manifest equal the serial run's, byte for byte."""
    from spore_ros.tools import bop_convert as conv

    state = tmp_path / "state"
    state.mkdir()
    load = dies_once(_load_bop_frame, state, lambda d, i: 10 * int(d.name) + i, victim=11)
    scenes = []
    for d in _bop_scene_dirs(dataset):
        ids = sorted(int(k) for k in json.loads((d / "scene_camera.json").read_text()))
        scenes.append((d.name, [(f"{d}/depth/{i:06d}.png", lambda d=d, i=i: load(d, i)) for i in ids]))
    out = tmp_path / "bags"
    real = conv.convert_scenes
    try:  # the conversion of convert_bop, with the scenes' loaders wrapped
        conv.convert_scenes = lambda dataset_, _scenes, *a: real(dataset_, scenes, *a)
        rep = convert_bop(dataset, out, registry=registry, progress=False, ray=ray_runtime)
    finally:
        conv.convert_scenes = real
    assert len(list(state.glob("attempt_*"))) == 6 and len((state / "attempt_11").read_text().split()) == 2
    assert rep.frames == 6 and [s.frames for s in rep.scenes] == [2, 2, 2]
    assert sha256s(out) == sha256s(bags[0].parent)


@pytest.mark.slow
def test_a_unit_error_is_raised_as_itself_and_not_retried(ray_runtime, tmp_path) -> None:
    def bad(_shared, k):
        (tmp_path / f"ran_{k}").touch()
        if k == 1:
            raise ValueError(f"unit {k} is bad input")
        return k

    with pytest.raises(ValueError, match="unit 1 is bad input"):
        list(map_units(bad, range(3), ray=ray_runtime))
    assert list(map_units(lambda s, k: (s, k * k), range(4), shared="x", ray=ray_runtime)) == [
        ("x", 0),
        ("x", 1),
        ("x", 4),
        ("x", 9),
    ]


@pytest.mark.slow
def test_train_with_ray_rollout_actors_equals_the_serial_trainer(ray_runtime, tmp_path) -> None:
    """Same seed, "scene" seeding: the first epoch (several updates, so the actors get new weights in between) gives
    the same losses and the same weights with 2 Ray rollout actors as with the serial trainer."""
    from safetensors.torch import load_file

    from spore_core.training.config import TrainArgs
    from spore_core.training.ray_rollouts import RayRollouts
    from spore_core.training.train import train

    def args(name: str) -> TrainArgs:
        return TrainArgs(
            out=str(tmp_path / name),
            cache_dir=str(tmp_path / "cache"),
            dataset="ycbv",
            seed=3,
            train_frames=4,
            views_per_scene=2,
            val_frames=1,
            epochs=1,
            scenes_per_epoch=4,
            replay_objects=6,
            n_points=64,
            widths=(16, 32),
            head_hidden=(32,),
            iterations=3,
            rollout_seeds="scene",
        )

    serial = train(args("serial"), progress=False)
    with RayRollouts(ray_runtime, n_workers=2) as collect:
        assert train(args("ray"), progress=False, collect=collect)["objects"] == serial["objects"] >= 2 * 6
    logs = [(tmp_path / n / "log.csv").read_text().splitlines() for n in ("serial", "ray")]
    drop_minutes = [[",".join(c for k, c in enumerate(row.split(",")) if k != 2) for row in log] for log in logs]
    assert len(logs[0]) == 3 and drop_minutes[0] == drop_minutes[1]
    a, b = (load_file(str(tmp_path / n / "last.safetensors")) for n in ("serial", "ray"))
    assert a.keys() == b.keys() and all(bool((a[k] == b[k]).all()) for k in a)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def ray_cluster():
    """A head node of 2 CPUs started by ``ray start --head --block`` (own session folder, so that no driver here
    joins it by accident), stopped at the end even on failure (``ray stop`` would stop every Ray instance of the
    machine): SIGTERM to the ``ray start`` process alone, which drains the node through its GCS and stops the
    processes it started (a SIGTERM to the whole group stops the GCS first, and the drain then waits 30 s for it),
    then SIGKILL to whatever of its process group is left; yields its address once it accepts drivers."""
    import tempfile

    port = _free_port()
    temp = tempfile.mkdtemp(prefix="ray", dir="/tmp")  # short: Ray's socket paths must fit 107 characters
    cmd = [
        str(Path(sys.executable).with_name("ray")),
        "start",
        "--head",
        f"--port={port}",
        "--num-cpus=2",
        "--include-dashboard=false",
        f"--object-store-memory={200 << 20}",
        "--disable-usage-stats",
        "--block",
        f"--temp-dir={temp}",
    ]
    head = subprocess.Popen(
        cmd, env={**os.environ, **RAY_ENV}, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True
    )
    try:
        address = f"127.0.0.1:{port}"
        deadline = time.monotonic() + 120
        while not _accepts(address):
            assert head.poll() is None and time.monotonic() < deadline, "ray start --head did not come up"
            time.sleep(0.5)
        yield address
    finally:
        head.terminate()
        try:
            head.wait(timeout=60)
        finally:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(head.pid, signal.SIGKILL)
            head.wait(timeout=30)
        shutil.rmtree(temp, ignore_errors=True)


def _accepts(address: str) -> bool:
    host, port = address.split(":")
    with socket.socket() as s:
        return s.connect_ex((host, int(port))) == 0


@pytest.mark.slow
def test_cli_on_a_ray_cluster_by_address_equals_serial(dataset, bags, tmp_path) -> None:
    """`spore convert | eval | generate --ray ADDRESS` (separate driver processes) against a `ray start` cluster."""
    env = {**os.environ, **RAY_ENV}

    def spore(*args: str) -> None:
        done = subprocess.run(
            [sys.executable, "-m", "spore_ros.tools.cli", *args], env=env, capture_output=True, text=True, timeout=300
        )
        assert done.returncode == 0, done.stderr[-3000:]

    with ray_cluster() as address:
        spore(
            "generate",
            "--out",
            str(tmp_path / "gen"),
            "--scenes",
            "3",
            "--seed",
            "5",
            "--frames-per-scene",
            "2",
            "--ray",
            address,
        )
        spore("convert", "bop", str(dataset), "--out", str(tmp_path / "bags"), "--no-progress", "--ray", address)
        spore(
            "eval",
            str(tmp_path / "bags"),
            "--backend",
            BACKEND,
            "--out",
            str(tmp_path / "ev_ray"),
            "--overlays",
            "0",
            "--ray",
            address,
        )
    assert sha256s(tmp_path / "gen") == sha256s(dataset)
    assert sha256s(tmp_path / "bags") == sha256s(bags[0].parent)
    assert (
        main(["eval", str(bags[0].parent), "--backend", BACKEND, "--out", str(tmp_path / "ev"), "--overlays", "0"]) == 0
    )
    a, b = (json.loads((tmp_path / d / "eval.json").read_text()) for d in ("ev", "ev_ray"))
    b["bags"] = [s.replace(str(tmp_path / "bags"), str(bags[0].parent)) for s in b["bags"]]
    assert a["frames"] == 6 and a.pop("plots") and b.pop("plots")  # the plots of each run's own --out
    csv_a, csv_b = a.pop("results_csv"), b.pop("results_csv")  # the same, as files of each run's own --out
    assert csv_a.keys() == csv_b.keys() == {"init", BACKEND}
    for name in csv_a:
        rows = [[r.rsplit(",", 1)[0] for r in Path(c[name]).read_text().splitlines()] for c in (csv_a, csv_b)]
        assert len(rows[0]) > 6 and rows[0] == rows[1], name  # every pose, without the time column
    assert without_timings(a) == without_timings(b)


@pytest.mark.slow
def test_without_ray_the_cli_does_not_import_ray_nor_without_a_learned_backend_torch(bags, tmp_path) -> None:
    """Ray is imported only for --ray, torch only for the learned backends (about 2 s of every start otherwise)."""
    code = (
        "import sys; from spore_ros.tools.cli import main; "
        f"rc = main(['eval', {str(bags[0])!r}, '--backend', 'icp', '--out', {str(tmp_path)!r}, '--overlays', '0']); "
        "assert rc == 0, rc; assert 'ray' not in sys.modules, 'ray imported'; "
        "assert 'torch' not in sys.modules, 'torch imported'"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], env={**os.environ, **RAY_ENV}, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr[-2000:]


def test_bad_ray_arguments(tmp_path, capsys) -> None:
    with pytest.raises(SystemExit) as exit_:  # refused by the option's type, before anything runs
        main(["generate", "--out", str(tmp_path), "--ray", "local", "--ray-cpus", "0"])
    assert exit_.value.code == 2
    assert "argument --ray-cpus: expected an integer >= 1, got '0'" in capsys.readouterr().err
    with pytest.raises(ValueError):
        RayTarget("local", cpus_per_unit=0)
