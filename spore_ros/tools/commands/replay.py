"""`spore replay IN.mcap --out OUT.mcap` (or `--out DIR/`): run the refinement pipeline on every frame of a bag.

The output bag holds the inputs and every output the node would publish (same topics and types, stamped
with the input stamps, each with the QoS of the node's contract), so it can be inspected in Foxglove or played
with ``ros2 bag play``. With ground truth in the bag, ADD / AD / ADI AUC of the initial and the refined poses
are printed (objects pooled, YCB-V AD convention).

``--out`` names a file (one ``.mcap``), or, ending in ``/`` or naming an existing directory, a rosbag2 bag folder
(``DIR/DIR_0.mcap`` + ``metadata.yaml``). An existing folder is replaced only when it is empty or a previous bag
(holds ``metadata.yaml``), and never when the input bag or the parameter file lies inside it.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from spore_ros.tools.commands import add_pipeline_arguments, non_negative_int, tool_params, tool_registry

HELP = "refine every frame of an MCAP bag, write inputs + outputs to a new MCAP, print per-frame lines and AUCs"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bag", type=Path, help="input .mcap (as written by `spore make-bag` or recorded)")
    parser.add_argument(
        "--out",
        required=True,
        help="output .mcap, or a rosbag2 bag folder (a path ending in / or an existing directory: DIR/DIR_0.mcap + "
        "metadata.yaml, for `ros2 bag play DIR`)",
    )
    add_pipeline_arguments(parser)
    parser.add_argument("--max-frames", type=non_negative_int, default=0, help="stop after this many frames (0 = all)")


def _mean_ad_change_mm(frame: Any, poses: np.ndarray, registry: Any) -> float:
    """Mean AD between the initial and the returned poses of the objects whose class the registry knows, mm."""
    from spore_core.metrics import YCBV_AD_SYMMETRIC_IDS, ad

    changes = [
        ad(poses[i], frame.init_poses[i], registry[int(c)], symmetric=int(c) in YCBV_AD_SYMMETRIC_IDS)
        for i, c in enumerate(frame.model_ids)
        if int(c) in registry
    ]
    return float(np.mean(changes)) * 1000.0 if changes else 0.0


def run(args: argparse.Namespace) -> int:
    from msg_bridge.contract import NODE_NAME
    from msg_bridge.types import rosbags_types
    from spore_core.refine.backends import BackendError
    from spore_core.refine.hypotheses import method_name
    from spore_ros.pipeline import make_pipeline
    from spore_ros.tools.bag_io import BagError, read_metadata
    from spore_ros.tools.output_paths import (
        OutputError,
        OutputPathError,
        folder_target,
        is_folder_output,
        output_target,
        refuse_input,
    )

    args.folder = is_folder_output(args.out)  # before Path() drops a trailing separator
    args.out = Path(args.out)
    try:
        refuse_input(args.out, [args.bag, args.params], folder=args.folder)
        # a folder or a device where the bag should go, or a folder that is not a bag: said before any work
        if args.folder:
            folder_target(args.out)
        else:
            output_target(args.out)
    except OutputPathError as err:
        print(f"spore replay: {err}", file=sys.stderr)
        return 2
    except OutputError as err:
        print(f"spore replay: {err}", file=sys.stderr)
        return 1
    params = tool_params("replay", args)
    if params is None:
        return 2
    backend_name = method_name(params.backend, params.hypotheses)  # e.g. spore_icp_mh with --hypotheses 4
    try:
        metadata = read_metadata(args.bag)
    except BagError as err:
        print(f"spore replay: {err}", file=sys.stderr)
        return 1
    registry = tool_registry("replay", args)
    if registry is None:
        return 2
    try:
        pipeline = make_pipeline(params, NODE_NAME, registry=registry)
    except (BackendError, ValueError) as err:
        print(f"spore replay: {err}", file=sys.stderr)
        return 2
    types = rosbags_types()
    errors_init: list[Any] = []
    errors_ref: list[Any] = []
    t_start = time.perf_counter()
    interrupted = _interrupt_on_signals()
    try:
        errors, objects = (errors_init, errors_ref), params.objects_input
        what = (args, metadata, types, pipeline, registry, backend_name, errors, interrupted, objects)
        n_frames, n_ok, failure = _replay_into(*what)
    except BagError as err:  # the output cannot be written (the input's damage is ``failure``)
        print(f"spore replay: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:  # SIGINT / SIGTERM via _interrupt_on_signals: the BagWriter has finished the file
        print(
            f"spore replay: interrupted ({interrupted() or 'SIGINT'}); {args.out} holds the frames processed so far "
            "(its spore.replay record says complete: false)",
            file=sys.stderr,
        )
        # exit now: the bag is finished, and interpreter teardown with Open3D / torch loaded takes 1-2 s,
        # longer than a supervisor's stop timeout should have to wait
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(130)
    elapsed = time.perf_counter() - t_start
    return _summary(args, pipeline, backend_name, n_frames, n_ok, failure, elapsed, errors_init, errors_ref)


def _interrupt_on_signals() -> Any:
    """Turn SIGINT and SIGTERM into KeyboardInterrupt (so ``with`` blocks finish the output bag); returns a
    function that names the signal received ("" when none).

    The name is also recorded because a KeyboardInterrupt raised while the interpreter runs a finaliser or a
    callback from C (garbage collection, a library's hook) is printed as "Exception ignored" and lost: the frame
    loop checks the record, so such a signal still stops the replay at the next frame."""
    import signal

    got: list[str] = []

    def handler(signum: int, _frame: Any) -> None:
        got.append(signal.Signals(signum).name)
        raise KeyboardInterrupt

    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(ValueError):  # not the main thread (embedded use): keep the default
            signal.signal(sig, handler)
    return lambda: got[-1] if got else ""


def _replay_into(
    args: argparse.Namespace,
    metadata: Any,
    types: Any,
    pipeline: Any,
    registry: Any,
    backend_name: str,
    errors: tuple[list, list],
    interrupted: Any = lambda: "",
    objects: str = "initial_poses",
) -> tuple[int, int, Any]:
    """Process every frame of ``args.bag`` into ``args.out``, the objects read from the topic of the objects input
    ``objects`` (``inputs.objects``); returns (frames, refined, BagError or None)."""
    from spore_ros.pipeline import build_outputs
    from spore_ros.tools.bag_io import OUTPUT_TOPICS, BagError, BagWriteError, bag_topics, read_frames
    from spore_ros.tools.bag_writer import BagWriter

    n_frames = n_ok = 0
    failure: BagError | None = None
    stamps: set[int] = set()
    with BagWriter(args.out, types, keep_partial=True, folder=args.folder) as out:
        complete = False
        try:

            def copy_other(bm: Any) -> None:  # /tf_static and whatever else was recorded alongside
                out.write(bm.topic, bm.msg, bm.log_time_ns, bm.typename, recorded=bm.channel_metadata)

            topics = bag_topics(objects)
            for bf in read_frames(args.bag, types=types, on_other=copy_other, objects=objects):
                if interrupted():  # a signal whose KeyboardInterrupt was swallowed (see _interrupt_on_signals)
                    raise KeyboardInterrupt
                if args.max_frames and n_frames >= args.max_frames:
                    break
                n_frames += 1
                stamps.add(bf.stamp_ns)
                for role, msg in bf.messages():
                    out.write(topics[role], msg, bf.stamp_ns)
                res = pipeline.process(bf.depth, bf.camera_info, bf.masks, bf.initial_poses)
                for topic, msg in build_outputs(res, types).items():
                    out.write(OUTPUT_TOPICS[topic], msg, bf.stamp_ns)
                ms = res.timings_ms.get("total", 0.0)
                if not res.ok:
                    print(
                        f"{bf.stamp_ns}  objects {len(res.object_ids):2d}  REJECTED {res.reason}: {res.detail}"
                        f"  {ms:7.1f} ms"
                    )
                    continue
                n_ok += 1
                frame, poses = res.frame, res.result.poses
                passed = sum(f != "" for f in res.per_object_flags)
                print(
                    f"{bf.stamp_ns}  objects {len(frame.object_ids):2d}  ok"
                    f"{f' ({passed} passed through)' if passed else ''}  {ms:7.1f} ms"
                    f"  mean AD change {_mean_ad_change_mm(frame, poses, registry):6.2f} mm"
                )
                if bf.ground_truth_poses is not None:
                    _score(bf, frame, poses, registry, *errors)
            complete = True
        except BagWriteError:  # the output: not the input's damage
            raise
        except BagError as err:
            failure = err
        finally:  # also when interrupted: the records say how many frames the bag holds and whether that is all
            _write_replay_metadata(out, args, metadata, backend_name, stamps, complete and failure is None)
    return n_frames, n_ok, failure


def _score(bf: Any, frame: Any, poses: np.ndarray, registry: Any, errors_init: list, errors_ref: list) -> None:
    """The pose errors of the initial and returned ``poses`` of ``frame`` against the bag frame's ground truth (the
    objects both hold whose class the registry knows), appended to ``errors_init`` / ``errors_ref``."""
    from msg_bridge.poses import pose_array_to_matrices
    from spore_core.metrics import YCBV_AD_SYMMETRIC_IDS, pose_errors

    gt = pose_array_to_matrices(bf.ground_truth_poses)
    pick = _gt_order(bf.meta.get("object_ids", ""), frame.object_ids, len(gt))
    if pick is None:
        return
    known = np.array([int(frame.model_ids[i]) in registry for i in pick[0]], dtype=bool)
    if not known.any():  # objects of a class the registry does not know have no error
        return
    mine, theirs = pick[0][known], pick[1][known]  # tracking: the frame's objects are the tracks, matched by id
    ids = frame.model_ids[mine]  # the classes (of a detections input's instances)
    errors_init.append(pose_errors(frame.init_poses[mine], gt[theirs], ids, registry, YCBV_AD_SYMMETRIC_IDS))
    errors_ref.append(pose_errors(poses[mine], gt[theirs], ids, registry, YCBV_AD_SYMMETRIC_IDS))


def _write_replay_metadata(
    out: Any, args: argparse.Namespace, metadata: Any, backend_name: str, stamps: set[int], complete: bool
) -> None:
    """The input's metadata records for the frames written (``spore.bag``'s ``frames`` the count written, the
    input's as ``input_frames``) and ``spore.replay``: input, backend, params, frames, complete (true / false).
    The input's ``rosbag2`` record is not copied: the writer writes its own."""
    from spore_ros.tools.rosbag2_meta import ROSBAG2_RECORD

    for name, records in metadata.items():
        if name == ROSBAG2_RECORD[0]:
            continue
        for rec in records:
            if name == "spore.frame" and _stamp_of(rec) not in stamps:
                continue
            if name == "spore.bag":
                rec = {**rec, "frames": len(stamps), "input_frames": rec.get("frames", "")}
            out.add_metadata(name, rec)
    out.add_metadata(
        "spore.replay",
        {
            "input": str(args.bag),
            "backend": backend_name,
            "params": str(args.params),
            "frames": len(stamps),
            "complete": "true" if complete else "false",
        },
    )


def _stamp_of(rec: dict[str, str]) -> int | None:
    try:
        return int(rec.get("stamp_ns", ""))
    except ValueError:
        return None


def _gt_order(meta_ids: str, ids: np.ndarray, n_gt: int) -> tuple[np.ndarray, np.ndarray] | None:
    """(indices into ``ids``, indices into the ground truth) of the objects both hold: the ground truth in the
    frame's own order when it has as many poses, else in the order of the frame record's ``object_ids``."""
    if n_gt == len(ids) and not meta_ids:
        return np.arange(n_gt), np.arange(n_gt)
    try:
        gt_ids = [int(x) for x in meta_ids.split(",") if x]
    except ValueError:
        return None
    if len(gt_ids) != n_gt:
        return (np.arange(n_gt), np.arange(n_gt)) if n_gt == len(ids) else None
    where = {g: k for k, g in enumerate(gt_ids)}
    mine = [i for i, o in enumerate(ids) if int(o) in where]
    if not mine:
        return None
    return np.array(mine, dtype=np.int64), np.array([where[int(ids[i])] for i in mine], dtype=np.int64)


def _summary(
    args: argparse.Namespace,
    pipeline: Any,
    backend_name: str,
    n_frames: int,
    n_ok: int,
    failure: Any,
    elapsed: float,
    errors_init: list,
    errors_ref: list,
) -> int:
    from spore_core.metrics import PoseErrors, summarize

    stats = pipeline.stats.as_dict()
    print(
        f"{n_frames} frames, {n_ok} refined, rejected {stats['rejected'] or 'none'}, backend {backend_name}, "
        f"{elapsed:.1f} s; wrote {args.out}"
    )
    if errors_ref:
        ei, er = PoseErrors.concatenate(errors_init), PoseErrors.concatenate(errors_ref)
        si, sr = summarize(ei, per_class=False), summarize(er, per_class=False)
        print(f"AUC (%, {len(er.add)} objects pooled)   ADD    AD     ADI")
        print(f"  init                       {si['add_auc']:5.1f}  {si['ad_auc']:5.1f}  {si['adi_auc']:5.1f}")
        print(f"  {backend_name:<26} {sr['add_auc']:5.1f}  {sr['ad_auc']:5.1f}  {sr['adi_auc']:5.1f}")
    if failure is not None:
        print(
            f"spore replay: {failure}; the {n_frames} frames before the damage were processed and written",
            file=sys.stderr,
        )
        return 1
    return 0
