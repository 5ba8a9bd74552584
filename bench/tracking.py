"""Benchmark tracking between detections on generated sequences (a camera orbiting a settled scene at 15 Hz).

    nice -n 10 python bench/tracking.py [--sequences N] [--frames F] [--detect-every K] [--swap-every J] [--seed S]
        [--out FILE]

Sequences are generated at run time from ``--seed`` (spore_core.synthesis.sequence; never stored): a third each
with no event, one object moved, one object removed mid-sequence. Detector inits (the PoseCNN-like error model)
come every K-th frame; the other frames carry depth and camera_info only, as ``spore make-bag --sequence`` writes.
With ``--swap-every J`` every J-th detection (the J-th, 2J-th...) swaps the identities of the two objects in view
nearest each other of those at least :data:`SWAP_MIN_M` apart (their masks and poses:
:func:`spore_core.synthesis.sequence.swap_identities`), so that a swap taken puts both more than 10 cm off.
Every method runs the node's pipeline (spore_ros.pipeline.RefinePipeline) on the SAME messages:

- ``track``: tracking on (spore_core.tracking) with the node's tracking defaults (``--backend`` between
  detections too, with ``tracking.iterations`` / ``tracking.polish_iterations``);
- ``hold``: tracking off, ``--backend`` on detection frames only, each object's last refined pose held between;
- ``icp_track``: tracking on, ``--backend`` on detection frames, the tuned ``icp`` backend (its own iterations)
  from each last pose between;
- ``track_late``: ``track`` with every detection ``--detection-delay`` frames late, as a detector slower than
  ``tracking.sync_wait_s`` delivers it: its frame is tracked without it, and its mask and poses come with a
  later frame (the node's late-detection path, :meth:`spore_core.tracking.tracker.Tracker.late_detection`). Until the
  first detection arrives there is nothing to track (those frames count as misses).

ADD AUC (YCB-V VOCap to 10 cm, objects pooled) over every frame and every ground-truth object of it (an object a
method has no pose for yet counts as a miss). Loss detection (``track``): an event is flagged when the moved /
removed object is reported ``lost`` within 3 frames of it (recall); ``false_rate`` is the share of the other
objects' tracked frames reported lost; ``frames_to_flag_p90`` the 90th percentile of frames from the event to
the flag (events never flagged count as the frames left); ``trusted_wrong_rate`` the share of object-frames
reported tracking or reinitialised whose ADD is at least 10 % of the diameter (``trusted_wrong_adi_rate``: and
whose ADI is too, i.e. not a turn the shape maps onto itself); ``ok_off_100mm``: the object-frames in view
reported OK (diagnostics level OK: refined, plausible, not lost nor in doubt) whose ADD is 10 cm or more, of
``reported_ok`` (``ok_off_100mm_adi``: whose ADI is too, i.e. not a turn the shape maps onto itself).
``ms_per_tracked_frame``: mean pipeline time of the frames without detections (``track``; also its median and the
process CPU time, which a loaded machine inflates less).

Writes ``{"methods": {"track": {"add_auc": ...}, "hold": {...}, "icp_track": {...}}, "loss": {"recall": ...,
"false_rate": ..., "frames_to_flag_p90": ...}, "ms_per_tracked_frame": ...}`` (plus the run's settings).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script from a source checkout
    sys.path.insert(0, str(ROOT))

from bench.results_io import write_result  # noqa: E402
from spore_core.metrics import YCBV_AD_SYMMETRIC_IDS, auc, pose_errors  # noqa: E402
from spore_core.synthesis.sequence import (  # noqa: E402
    EVENTS,
    SequenceConfig,
    generate_sequence,
    nearest_pair,
    swap_identities,
)
from spore_core.tracking.state import LOST  # noqa: E402

DEFAULT_OUT = ROOT / "bench" / "results" / "tracking.json"
MISS_M = 1.0  #: ADD of an object a method has no pose for (beyond the AUC's 10 cm)
SWAP_MIN_M = 0.1  #: the objects a swap exchanges are at least this far apart, metres
FLAG_WITHIN = 3  #: an event counts as detected when flagged lost within this many frames (event frame included)


def sequence_messages(seq, types, swap_every: int = 0) -> list[tuple]:
    """(depth, camera_info, masks or None, initial_poses or None) per frame of ``seq``; every ``swap_every``-th
    detection (0: none) swaps the identities of its two nearest objects at least :data:`SWAP_MIN_M` apart."""
    from spore_ros.tools.bag_writer import frame_messages

    out, n_det = [], 0
    for f in seq.frames:
        det = bool(f.meta.get("detection", True))
        n_det += det
        pair = nearest_pair(f, SWAP_MIN_M) if det and swap_every > 0 and n_det % swap_every == 0 else None
        bf = frame_messages(types, f if pair is None else swap_identities(f, *pair))
        out.append((bf.depth, bf.camera_info, bf.masks if det else None, bf.initial_poses if det else None))
    return out


def late_messages(msgs: list[tuple], delay: int) -> list[tuple]:
    """``msgs`` with every detection ``delay`` frames late: each frame depth and camera_info only, plus the
    (masks, initial_poses) of the frame ``delay`` earlier when that one had a detection (else None, None)."""
    out = []
    for k, (depth, info, _, _) in enumerate(msgs):
        late = msgs[k - delay][2:] if k >= delay else (None, None)
        out.append((depth, info, None, None, *late))
    return out


def make_pipeline_for(registry, backend: str, tracking: bool, track_backend: str | None, **extra):
    """The node's pipeline (the node's parameter defaults) with ``backend``, tracking on or off, ``extra``
    parameter values (``tracking.iterations``...)."""
    from msg_bridge.contract import NODE_NAME
    from spore_ros.params import params_from_values
    from spore_ros.pipeline import make_pipeline

    values = {
        "refiner.backend": backend,
        "refiner.backend_config": str(ROOT / "config" / "backends.yaml"),
        "tracking.enabled": tracking,
        "outputs.marker_mode": "none",
    }
    if tracking and track_backend:
        values["tracking.backend"] = track_backend
    values.update({k.replace("__", "."): v for k, v in extra.items()})
    return make_pipeline(params_from_values(values), NODE_NAME, registry=registry)


def run_method(pipe, seq, msgs) -> dict:
    """Run ``pipe`` over one sequence -> per-frame estimates {id: pose}, states {id: state}, ms, tracked flag."""
    pipe.reset()
    held: dict[int, np.ndarray] = {}
    return {"frames": [step(pipe, m, held) for m in msgs]}


def step(pipe, m: tuple, held: dict[int, np.ndarray]) -> dict:
    """One frame's messages ``m`` through ``pipe`` -> its record in :func:`run_method`; ``held`` (id -> the last
    pose reported) is updated."""
    from msg_bridge.diagnostics import OK, object_level

    c0 = time.process_time()
    res = pipe.process(*m)
    cpu_ms = (time.process_time() - c0) * 1000.0
    states, ok_ids = {}, set()
    if res.ok:
        objs = pipe.outputs.object_diagnostics(res.frame_result, res.track_states)
        ok_ids = {o.obj_id for o in objs if object_level(o) == OK}
        # hold: a detection updates the objects it names, the others keep their last pose; track: the tracker
        # reports every object it tracks (lost ones at their last trusted pose, moved by the scene's motion)
        held.update({int(i): T for i, T in zip(res.object_ids, res.result.poses)})
        if res.track_states is not None:
            states = {int(i): s for i, s in zip(res.object_ids, res.track_states)}
    return {
        "poses": dict(held),
        "states": states,
        "ok_ids": ok_ids,
        "ms": res.timings_ms.get("total", 0.0),
        "cpu_ms": cpu_ms,
        "detection": m[3] is not None,
        "ok": res.ok,
        "objects": len(res.object_ids),
    }


def add_errors(seq, run, registry) -> np.ndarray:
    """ADD (metres) of every ground-truth object of every frame; :data:`MISS_M` where the method has no pose."""
    out = []
    for f, pf in zip(seq.frames, run["frames"]):
        ids = [int(i) for i in f.object_ids]
        est = np.stack([pf["poses"].get(i, np.full((4, 4), np.nan)) for i in ids]) if ids else np.zeros((0, 4, 4))
        have = ~np.isnan(est).any(axis=(1, 2))
        err = np.full(len(ids), MISS_M)
        if have.any():
            e = pose_errors(est[have], f.gt_poses[have], np.array(ids)[have], registry, YCBV_AD_SYMMETRIC_IDS)
            err[have] = np.minimum(e.add, MISS_M)
        out.append(err)
    return np.concatenate(out) if out else np.zeros(0)


def loss_events(seq, run, registry) -> tuple[int | None, int, int]:
    """(frames from the event to the first lost flag of its object (None = never), false losses, the object-frames
    they are counted over) of one sequence. A false loss: an object in view and unchanged (not the event object
    from its event on), tracked in a frame without detections from a pose that was right (ADD of the previous
    frame's pose below 10 % of the diameter), reported lost."""
    flag = None
    false_lost = n_other = 0
    for j, (f, pf) in enumerate(zip(seq.frames, run["frames"])):
        prev = run["frames"][j - 1] if j else None
        gt_prev = {int(i): T for i, T in zip(seq.frames[j - 1].object_ids, seq.frames[j - 1].gt_poses)} if j else {}
        visible = {int(i) for i in f.object_ids}
        for obj_id, state in pf["states"].items():
            if obj_id == seq.event_id and seq.event != "none" and j >= seq.event_frame:
                if state == LOST and flag is None:
                    flag = j - seq.event_frame
                continue
            if pf["detection"] or obj_id not in visible or prev is None or obj_id not in gt_prev:
                continue
            if prev["states"].get(obj_id) in (None, LOST) or obj_id not in prev["poses"]:
                continue
            e = pose_errors(
                prev["poses"][obj_id][None], gt_prev[obj_id][None], [obj_id], registry, YCBV_AD_SYMMETRIC_IDS
            )
            if e.add[0] < 0.1 * e.diameters[0]:
                n_other += 1
                false_lost += state == LOST
    return flag, false_lost, n_other


def trusted_wrong(seq, run, registry) -> tuple[int, int, int]:
    """(object-frames reported trusted whose pose is wrong by ADD, of them those wrong by ADI as well, object-frames
    reported trusted) of one sequence: trusted = in view and reported tracking or reinitialised (not lost); wrong =
    an error of at least 10 % of the diameter. What a grasping stack would act on wrongly: a wrong detector pose
    the refinement did not fix, or an event not flagged yet. Wrong by ADD only is a turn the shape maps onto itself
    (a can about its axis, a box by a half turn): depth cannot tell it from the true pose, the print on it can."""
    wrong = wrong_adi = trusted = 0
    for f, pf in zip(seq.frames, run["frames"]):
        ids = [int(i) for i in f.object_ids if pf["states"].get(int(i)) not in (None, LOST)]
        if not ids:
            continue
        e = _frame_errors(f, pf, ids, registry)
        off = e.add >= 0.1 * e.diameters
        wrong += int(np.sum(off))
        wrong_adi += int(np.sum(off & (e.adi >= 0.1 * e.diameters)))
        trusted += len(ids)
    return wrong, wrong_adi, trusted


def reported_ok_off(seq, run, registry, off_m: float = 0.1) -> tuple[int, int, int]:
    """(object-frames in view reported OK (``ok_ids``) whose ADD is ``off_m`` or more, those whose ADI is too,
    object-frames reported OK) of one sequence."""
    off = off_adi = ok = 0
    for f, pf in zip(seq.frames, run["frames"]):
        ids = [int(i) for i in f.object_ids if int(i) in pf.get("ok_ids", ())]
        if not ids:
            continue
        e = _frame_errors(f, pf, ids, registry)
        off += int(np.sum(e.add >= off_m))
        off_adi += int(np.sum((e.add >= off_m) & (e.adi >= off_m)))
        ok += len(ids)
    return off, off_adi, ok


def _frame_errors(f, pf: dict, ids: list[int], registry):
    """Pose errors (:func:`spore_core.metrics.pose_errors`) of the objects ``ids`` of frame ``f`` as the method's
    frame record ``pf`` reports them."""
    gt = {int(i): T for i, T in zip(f.object_ids, f.gt_poses)}
    poses = np.stack([pf["poses"][i] for i in ids])
    return pose_errors(poses, np.stack([gt[i] for i in ids]), ids, registry, YCBV_AD_SYMMETRIC_IDS)


class LossTally:
    """Loss detection over sequences: add each sequence's run, then :meth:`figures`."""

    def __init__(self) -> None:
        self.flags: list[int] = []  # frames from each event to its flag (the frames left when never flagged)
        self.false_lost = self.n_other = 0
        self.wrong = self.wrong_adi = self.trusted = 0
        self.ok_off = self.ok_off_adi = self.ok = 0

    def add(self, seq, run, registry) -> int | None:
        """Count one sequence's run (:func:`loss_events`, :func:`trusted_wrong`) -> frames from its event to the
        flag (None: never)."""
        flag, false_lost, n_other = loss_events(seq, run, registry)
        self.false_lost, self.n_other = self.false_lost + false_lost, self.n_other + n_other
        wrong, wrong_adi, trusted = trusted_wrong(seq, run, registry)
        self.wrong, self.wrong_adi = self.wrong + wrong, self.wrong_adi + wrong_adi
        self.trusted += trusted
        ok_off, ok_off_adi, ok = reported_ok_off(seq, run, registry)
        self.ok_off, self.ok_off_adi, self.ok = self.ok_off + ok_off, self.ok_off_adi + ok_off_adi, self.ok + ok
        if seq.event != "none":
            self.flags.append(flag if flag is not None else len(seq.frames) - seq.event_frame)
        return flag

    def figures(self) -> dict:
        """``{"recall", "false_rate", "frames_to_flag_p90", "events", "trusted_wrong_rate",
        "trusted_wrong_adi_rate", "ok_off_100mm", "ok_off_100mm_adi", "reported_ok"}`` (None where nothing was
        counted)."""
        f = np.array(self.flags, dtype=float)
        return {
            "recall": float(np.mean(f < FLAG_WITHIN)) if len(f) else None,
            "false_rate": self.false_lost / self.n_other if self.n_other else None,
            "frames_to_flag_p90": float(np.percentile(f, 90)) if len(f) else None,
            "events": len(f),
            "trusted_wrong_rate": self.wrong / self.trusted if self.trusted else None,
            "trusted_wrong_adi_rate": self.wrong_adi / self.trusted if self.trusted else None,
            "ok_off_100mm": self.ok_off,
            "ok_off_100mm_adi": self.ok_off_adi,
            "reported_ok": self.ok,
        }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sequences", type=int, default=6, help="sequences (a third each: none, move, remove)")
    ap.add_argument("--frames", type=int, default=30, help="frames per sequence (15 Hz)")
    ap.add_argument("--detect-every", type=int, default=10, help="detector inits every N-th frame")
    ap.add_argument("--objects", type=int, default=6, help="objects dropped per scene")
    ap.add_argument(
        "--swap-every", type=int, default=0, help="every N-th detection swaps two objects' identities (0: none)"
    )
    ap.add_argument("--seed", type=int, default=1600)
    ap.add_argument("--backend", default="spore_icp", help="backend of detection frames (the node's default)")
    ap.add_argument("--track-backend", default="", help="backend between detections ('' = --backend)")
    ap.add_argument("--methods", default="track,hold,icp_track,track_late")
    ap.add_argument(
        "--detection-delay",
        type=int,
        default=3,
        help="frames a detection comes late in track_late (3 = 200 ms at 15 Hz)",
    )
    ap.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch threads (1: on a shared 2-core machine a second thread waits for a busy core)",
    )
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = ap.parse_args(argv)

    import torch

    torch.set_num_threads(args.threads)
    from msg_bridge.types import rosbags_types
    from spore_core.objects.ycbv_models import ycbv_registry

    registry, types = ycbv_registry(), rosbags_types()
    methods = {
        "track": (args.backend, True, args.track_backend),
        "hold": (args.backend, False, None),
        "icp_track": (args.backend, True, "icp"),
        "track_late": (args.backend, True, args.track_backend),
    }
    chosen = [m for m in args.methods.split(",") if m]
    own = {"tracking__iterations": -1, "tracking__polish_iterations": 0}  # icp_track: the tuned icp as it is
    pipes = {m: make_pipeline_for(registry, *methods[m], **(own if m == "icp_track" else {})) for m in chosen}
    errors: dict[str, list] = {m: [] for m in chosen}
    losses, track_ms, track_cpu, objs = LossTally(), [], [], []
    t0 = time.perf_counter()
    for k in range(args.sequences):
        event = EVENTS[k % 3]
        cfg = SequenceConfig(
            n_frames=args.frames, detect_every=args.detect_every, event=event, n_objects=(args.objects, args.objects)
        )
        seq = generate_sequence(registry, args.seed + k, cfg)
        msgs = sequence_messages(seq, types, args.swap_every)
        line = [
            f"seq {k} ({event:6s} id {seq.event_id:2d} @ {seq.event_frame:3d}, "
            f"{np.mean([len(f.object_ids) for f in seq.frames]):.1f} obj)"
        ]
        for m in chosen:
            run = run_method(pipes[m], seq, late_messages(msgs, args.detection_delay) if m == "track_late" else msgs)
            e = add_errors(seq, run, registry)
            errors[m].append(e)
            line.append(f"{m} {auc(e):5.1f}")
            if m == "track":
                tracked = [pf for pf in run["frames"] if not pf["detection"] and pf["ok"]]
                track_ms += [pf["ms"] for pf in tracked]
                track_cpu += [pf["cpu_ms"] for pf in tracked]
                objs += [pf["objects"] for pf in tracked]
                fl = losses.add(seq, run, registry)
                if event != "none":
                    line.append(f"flag +{fl}")
        print("  ".join(line), f"[{time.perf_counter() - t0:.0f} s]", flush=True)
    result = {"methods": {m: {"add_auc": auc(np.concatenate(errors[m]))} for m in chosen}}
    if "track" in chosen:
        result["loss"] = losses.figures()
        result["ms_per_tracked_frame"] = float(np.mean(track_ms)) if track_ms else None
        result["cpu_ms_per_tracked_frame"] = float(np.mean(track_cpu)) if track_cpu else None
        result["ms_per_tracked_frame_p50"] = float(np.median(track_ms)) if track_ms else None
        result["objects_per_tracked_frame"] = float(np.mean(objs)) if objs else None
    result["settings"] = {
        "sequences": args.sequences,
        "frames": args.frames,
        "detect_every": args.detect_every,
        "objects": args.objects,
        "seed": args.seed,
        "backend": args.backend,
        "track_backend": args.track_backend,
        "rate_hz": 15.0,
        "threads": args.threads,
        "detection_delay": args.detection_delay,
        "swap_every": args.swap_every,
    }
    report(result, args.out, __file__, argv)
    return 0


def report(result: dict, out: Path, script: str | Path, argv: list[str] | None) -> None:
    """Print ``result`` and write it to ``out`` with the command (``script`` and ``argv``), the machine and the
    date (:func:`bench.results_io.write_result`)."""
    print(json.dumps(result, indent=1))
    write_result(out, result, script, argv)


if __name__ == "__main__":
    sys.exit(main())
