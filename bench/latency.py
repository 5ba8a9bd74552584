"""Latency per frame of every backend, and where the time goes: wall and process CPU time per stage.

    python bench/latency.py [--frames 4] [--repeats 2] [--objects 6] [--backends init,icp,spore,spore_icp]
                            [--threads 1] [--hypotheses 1,2,4] [--configuration default]
                            [--out bench/results/latency.json]

Generated frames with exactly ``--objects`` YCB-V stand-ins, turned into the node's four input messages (rosbags
types) and run through the node's own path, per backend (``make_backend`` with ``config/backends.yaml``):

1. ``decode``: :func:`msg_bridge.frame.frame_from_messages` (checks and decoding);
2. the backend's stages (``RefineResult.timings_ms``): for ``spore`` / ``spore_icp`` observed normals, plane,
   targets (observation of the target clouds and the scene tensors), policy (forward passes, action decoding,
   source observation), surface_distance (the 7th channel after every step), scoring, icp_polish, plausibility;
   for ``icp`` its ``icp``; ``init`` none;
3. ``frame_plausibility``: what :func:`spore_core.refine.frame_refine.refine_frame` adds (the plausibility of
   backends that do not classify their poses themselves, and the merging);
   ``backend`` is the sum of the backend's stages (its whole ``refine`` call: what bench/refine.py times);
4. ``build_outputs``: :meth:`spore_ros.pipeline.RefinePipeline.build_outputs` (poses, diagnostics, markers, plane).

Each frame is run once per backend to warm up (ray-caster BVHs, allocator), then ``--repeats`` timed times.
Wall time (``perf_counter``) and process CPU time (``process_time``, all threads of this process) are recorded
side by side: on a shared machine the wall time includes waiting for a core, the CPU time does not (but it
counts both cores when torch runs two threads). The result is printed as a Markdown table and stored under
``runs[--configuration]`` of the JSON: the name of what the run's set-up is (``default`` for the shipped one,
``no_init_icp``, ``shared_observation``...). The other configurations of the file are kept, side by side.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from bench.results_io import write_result  # noqa: E402

TARGET_MS = {"spore": 100.0, "spore_icp": 250.0}  # per 6-object frame, on 2 CPU cores
BACKENDS = ("init", "icp", "spore", "spore_icp")
#: row order of the table (stages a backend does not have are left blank)
STAGES = (
    "decode",
    "observed_normals",
    "plane",
    "targets",
    "policy",
    "surface_distance",
    "scoring",
    "icp",
    "icp_polish",
    "init_icp",
    "plausibility",
    "backend",
    "frame_plausibility",
    "build_outputs",
    "total",
)


class _Clock:
    """Wall and process-CPU milliseconds since construction."""

    def __init__(self) -> None:
        self.wall, self.cpu = time.perf_counter(), time.process_time()

    def ms(self) -> tuple[float, float]:
        return 1e3 * (time.perf_counter() - self.wall), 1e3 * (time.process_time() - self.cpu)


def _capture_laps() -> list:
    """Make :func:`spore_core.agent.refiner.refine` keep its stage clocks (wall and CPU) in the returned list."""
    import spore_core.agent.refiner as refiner_mod

    seen: list = []
    base = refiner_mod._Laps

    class Recording(base):  # type: ignore[misc, valid-type]
        """The refiner's laps, plus the process CPU time of the same stages in ``cpu``."""

        def __init__(self) -> None:
            super().__init__()
            self.cpu: dict[str, float] = {}
            self.cpu_start = self.cpu_last = time.process_time()
            seen.append(self)

        def __call__(self, name: str) -> None:
            super().__call__(name)
            now = time.process_time()
            self.cpu[name] = self.cpu.get(name, 0.0) + 1e3 * (now - self.cpu_last)
            self.cpu_last = now

        def total(self) -> dict[str, float]:
            self.cpu["total"] = 1e3 * (time.process_time() - self.cpu_start)
            return super().total()

    refiner_mod._Laps = Recording
    return seen


def run_frame(pipe, msgs, types, laps: list) -> dict[str, tuple[float, float]]:
    """One frame through :meth:`RefinePipeline.process` and ``build_outputs``: stage -> (wall, cpu) ms.

    ``decode`` is timed on a separate :func:`msg_bridge.frame.frame_from_messages` call of the same messages (the
    pipeline reports its wall time only); ``frame_plausibility`` is the rest of ``process`` after decoding and
    the backend (plausibility of backends that do not classify their poses, merging, counters).
    """
    from msg_bridge.frame import frame_from_messages

    out: dict[str, tuple[float, float]] = {}
    c = _Clock()
    frame_from_messages(msgs.depth, msgs.camera_info, msgs.masks, msgs.initial_poses)
    out["decode"] = decode = c.ms()
    n_laps = len(laps)
    pipe.reset()  # the same stamps again
    c = _Clock()
    res = pipe.process(msgs.depth, msgs.camera_info, msgs.masks, msgs.initial_poses)
    proc_wall, proc_cpu = c.ms()
    assert res.ok, res.detail
    backend_wall = dict(res.result.timings_ms)
    backend_cpu: dict[str, float] = {}
    for lap in laps[n_laps:]:  # one per refine call: K of them with K hypotheses
        for k, v in lap.cpu.items():
            backend_cpu[k] = backend_cpu.get(k, 0.0) + v
    b_wall = backend_wall.pop("total", sum(backend_wall.values()))
    b_cpu = backend_cpu.pop("total", None)
    call_wall, call_cpu = pipe.refiner.last_call_ms
    if len(laps) - n_laps > 1:  # several calls and the hypothesis choice: the whole call's CPU clock
        b_cpu = call_cpu
    if b_cpu is None:  # no CPU laps (icp, init): the backend call's own clocks
        b_wall, b_cpu = call_wall, call_cpu
    for k, v in backend_wall.items():
        out[k] = (v, backend_cpu.get(k, call_cpu if len(backend_wall) == 1 else float("nan")))
    out["backend"] = (b_wall, b_cpu)
    out["frame_plausibility"] = (proc_wall - decode[0] - b_wall, proc_cpu - decode[1] - b_cpu)
    c = _Clock()
    outputs = pipe.build_outputs(res, types)
    out["build_outputs"] = c.ms()
    assert outputs, "no outputs built"
    out["total"] = (proc_wall + out["build_outputs"][0], proc_cpu + out["build_outputs"][1])
    return out


def bench_backend(name: str, registry, messages, types, repeats: int, laps: list, hypotheses: int = 1) -> dict:
    """Mean (wall, cpu) ms per stage of backend ``name`` (``hypotheses`` starts per object) over the frames x
    repeats."""
    from spore_core.refine.backends import load_backend_settings, make_backend
    from spore_ros.pipeline import RefinePipeline

    settings = load_backend_settings(ROOT / "config" / "backends.yaml")[name]
    backend = make_backend(name, registry, settings=settings, hypotheses=hypotheses)
    plain_refine = backend.refine

    def timed_refine(*a, **kw):
        c = _Clock()
        r = plain_refine(*a, **kw)
        backend.last_call_ms = c.ms()
        return r

    backend.refine = timed_refine  # the backend call's wall and CPU time, for backends without stage laps
    pipe = RefinePipeline(registry, backend)
    samples: list[dict[str, tuple[float, float]]] = []
    for msgs in messages:
        run_frame(pipe, msgs, types, laps)  # warm-up
        for _ in range(repeats):
            samples.append(run_frame(pipe, msgs, types, laps))
    keys = [k for k in STAGES if any(k in s for s in samples)] + sorted({k for s in samples for k in s} - set(STAGES))
    wall = {k: float(np.mean([s[k][0] for s in samples if k in s])) for k in keys}
    cpu = {k: float(np.nanmean([s[k][1] for s in samples if k in s])) for k in keys}
    return {"wall_ms": wall, "cpu_ms": cpu, "total_wall_ms_per_frame_all": [s["total"][0] for s in samples]}


def network_ms(objects: int, threads: int) -> float:
    """The policy network alone: one batched forward (source embedding + heads) of all objects, milliseconds."""
    from spore_core.agent.refiner import default_policy

    policy = default_policy("cpu")
    with torch.inference_mode():
        x = torch.randn(objects, policy.config.n_points, 7)
        feat = policy.embed(x)
        for _ in range(3):
            policy.heads(policy.embed(x), feat)
        t = time.perf_counter()
        reps = 20
        for _ in range(reps):
            policy.heads(policy.embed(x), feat)
        return 1e3 * (time.perf_counter() - t) / reps


def table(per_backend: dict[str, dict]) -> str:
    """Markdown: one row per stage, per backend "wall (cpu)" ms per frame."""
    names = list(per_backend)
    lines = ["| stage | " + " | ".join(f"{n} wall (cpu) ms" for n in names) + " |", "|---|" + "---|" * len(names)]
    keys = [k for k in STAGES if any(k in r["wall_ms"] for r in per_backend.values())]
    for k in keys:
        cells = []
        for n in names:
            r = per_backend[n]
            if k in r["wall_ms"]:
                w, c = r["wall_ms"][k], r["cpu_ms"][k]
                cell = f"{w:.1f} ({c:.1f})"
                cells.append(f"**{cell}**" if k in ("backend", "total") else cell)
            else:
                cells.append("")
        lines.append(f"| {f'**{k}**' if k in ('backend', 'total') else k} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=4, help="frames generated (those with --objects are kept)")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--objects", type=int, default=6)
    parser.add_argument("--backends", default=",".join(BACKENDS))
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch intra-op threads (1: on a shared 2-core machine a second thread waits)",
    )
    parser.add_argument(
        "--hypotheses",
        default="1",
        help="comma-separated starting poses per object (spore_core/refine/hypotheses.py); rows "
        "of K > 1 are named <backend>_mh<K>",
    )
    parser.add_argument("--seed", type=int, default=77)
    parser.add_argument(
        "--configuration",
        default="default",
        help="name of the configuration this run measures (default: the shipped one), its key under 'runs' in the JSON",
    )
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "latency.json")
    args = parser.parse_args(argv)
    if args.frames < 1 or args.repeats < 1 or args.objects < 1:
        parser.error("--frames, --repeats and --objects must be >= 1")
    torch.set_num_threads(args.threads)

    from msg_bridge.types import rosbags_types
    from spore_core.synthesis.scene_gen import generate_frames, registry_for
    from spore_ros.tools.bag_writer import frame_messages

    registry = registry_for("ycbv", 0)
    frames = generate_frames(registry, args.frames, args.seed, n_objects=(args.objects, args.objects))
    frames = [f for f in frames if len(f.object_ids) == args.objects] or frames
    types = rosbags_types()
    messages = [frame_messages(types, f) for f in frames]
    laps = _capture_laps()
    load_before = os.getloadavg()
    per_backend = {}
    for name in [b.strip() for b in args.backends.split(",") if b.strip()]:
        for k in [int(h) for h in args.hypotheses.split(",")]:
            row = name if k == 1 else f"{name}_mh{k}"
            per_backend[row] = bench_backend(name, registry, messages, types, args.repeats, laps, k)
    load_after = os.getloadavg()
    net = network_ms(args.objects, args.threads)

    print(
        f"{len(frames)} frames x {args.repeats}, {args.objects} objects, {args.threads} torch threads; "
        f"load average {load_before[0]:.2f} -> {load_after[0]:.2f}"
    )
    print(table(per_backend))
    print(f"network alone: {net:.2f} ms per batched iteration ({net / args.objects:.2f} ms per object-step)")
    run = {
        "load_average_1min": [load_before[0], load_after[0]],
        "objects": args.objects,
        "threads": args.threads,
        "frames": len(frames),
        "repeats": args.repeats,
        "seed": args.seed,
        "backends": per_backend,
        "network_ms_per_iteration": net,
        "target_ms": TARGET_MS,
    }
    data = {}
    if args.out.exists():
        try:
            data = json.loads(args.out.read_text())
        except json.JSONDecodeError:
            data = {}
    if "runs" not in data:  # a single-run file: not comparable (other stages), replaced
        data = {"runs": {}}
    data["runs"][args.configuration] = run
    data["table_" + args.configuration] = table(per_backend).splitlines()
    write_result(args.out, data, __file__, argv, record=run)
    print(f"runs in {args.out}: {', '.join(data['runs'])}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
