"""Benchmark refinement backends on a held-out synthetic set: accuracy, plausibility and latency per method.

    python bench/refine.py [--frames N] [--seed S] [--methods init,icp,...] [--out FILE] [--objects ycbv]
                           [--tail heavy] [--hypotheses K]

The frames are generated at run time from ``--seed`` (never stored), and every method runs on the SAME frames in
one run. Columns: ADD / AD / ADI AUC (YCB-V toolbox VOCap to 10 cm, mean over object classes), AD recall at
0.1d / 0.05d / 0.02d, rate of physically plausible objects (when ``spore_core.assessment.plausibility`` exists), mean
latency per frame and per object, and ``share_ad_over_01d`` (objects with AD above 0.1 d: the tail). All accuracy
and plausibility columns are percent; ``plausible_rate_gt`` counts only the objects whose ground-truth pose is
plausible (a scene's piles and overhangs can make a correct pose unstable or floating).

``--tail heavy`` redraws the initial poses of the same frames from the heavy-tail profile
(:func:`spore_core.synthesis.init_error.heavy_init_pose`: flips the geometry can tell, 45-75 degree rotations,
detector-like misses) and writes ``bench/results/refine_heavy.json``. Rows ``<backend>_mh`` refine
``--hypotheses`` starting poses per object (:mod:`spore_core.refine.hypotheses`); the default method list of
``--tail heavy`` holds every backend with and without them.

``--tail detector`` replaces the initial poses, masks and depth of the same scenes by what current RGB pose
estimators and real sensors hand over (:mod:`spore_core.synthesis.detector`: 1-4 cm mostly along the viewing ray,
0.5-5 degrees, rare flips, missed objects left in the scene as clutter; flying pixels, dark patches without depth,
disparity steps), once with the noisy ground-truth masks and once with masks rendered at the initial poses (rows
``<method>_rendered_masks``), and writes ``bench/results/refine_detector.json``. Its baseline is ``icp_c2f``, the
plain coarse-to-fine point-to-plane ICP; every row then also reports ``share_worse_init_5mm`` (objects whose AD
ends more than 5 mm above their init's) and ``share_worse_best_5mm`` (more than 5 mm above the better of their
init's and ``icp_c2f``'s), and ``mean_ad_mm``.

A new row is a new entry of :data:`METHODS` (name -> zero-argument factory returning a ``Refiner``).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script from a source checkout
    sys.path.insert(0, str(ROOT))

from bench.results_io import write_result  # noqa: E402
from spore_core.frame import Frame  # noqa: E402
from spore_core.metrics import YCBV_AD_SYMMETRIC_IDS, PoseErrors, pose_errors, share_above, summarize  # noqa: E402
from spore_core.objects.registry import ObjectRegistry  # noqa: E402
from spore_core.refine.backends import load_backend_settings, make_backend  # noqa: E402
from spore_core.refine.hypotheses import DEFAULT_HYPOTHESES, method_name  # noqa: E402
from spore_core.refiner_api import Refiner  # noqa: E402

#: the benchmark's defaults: 50 frames, at least 250 objects, a seed no tuning script uses
DEFAULT_FRAMES = 50
DEFAULT_SEED = 2022
MIN_OBJECTS_PER_FRAME = 5
DEFAULT_OUT = ROOT / "bench" / "results" / "refine.json"
DEFAULT_HEAVY_OUT = ROOT / "bench" / "results" / "refine_heavy.json"
DEFAULT_DETECTOR_OUT = ROOT / "bench" / "results" / "refine_detector.json"
#: seed offset of the heavy-tail initial poses (drawn per frame from (seed + offset, i), scenes unchanged)
HEAVY_SEED_OFFSET = 1
#: seed offset of the detector-like poses, misses and sensor artefacts (frame i draws from (seed + offset, i))
DETECTOR_SEED_OFFSET = 2
TAILS = ("default", "heavy", "detector")
#: a refined object "worse" than a reference ends more than this above its AD (metres)
WORSE_M = 0.005

#: the backends' settings: the file the node and the tools read (spore_core.refine.backends)
BACKEND_CONFIG = ROOT / "config" / "backends.yaml"


def backend(name: str, multi: bool = False, **overrides) -> Callable[..., Refiner]:
    """Factory of backend ``name`` of the registry with the settings of :data:`BACKEND_CONFIG` and ``overrides``
    (ablations switch a part off); built lazily (torch, weights). With ``multi`` the factory's ``hypotheses``
    argument is the number of starting poses per object (``<backend>_mh`` rows), else it is ignored."""

    def make(hypotheses: int = DEFAULT_HYPOTHESES) -> Refiner:
        from spore_core.objects.ycbv_models import ycbv_registry

        settings = load_backend_settings(BACKEND_CONFIG)[name]
        return make_backend(
            name, ycbv_registry(), settings=settings, hypotheses=hypotheses if multi else 1, **overrides
        )

    return make


#: method name -> factory: every backend of the registry, and ablations of the learned one (same weights)
METHODS: dict[str, Callable[[], Refiner]] = {
    "init": backend("init"),
    "icp": backend("icp"),  # the tuned setting (bench/tune_icp.py)
    "icp_p2pl": backend("icp_p2pl"),  # the paper's P2Pl-ICP row
    "icp_c2f": backend("icp_c2f"),  # the plain coarse-to-fine point-to-plane ICP, the detector set's baseline
    "spore": backend("spore"),
    "spore_no_plausibility": backend("spore", use_plausibility_channel=False),
    "spore_no_scoring": backend("spore", use_scoring=False),
    "spore_it1": backend("spore", iterations=1),
    "spore_it2": backend("spore", iterations=2),
    "spore_it5": backend("spore", iterations=5),
    "spore_icp": backend("spore_icp"),
}

#: the backends that refine, each with ``--hypotheses`` starting poses per object
MH_METHODS: dict[str, Callable[..., Refiner]] = {
    method_name(name, DEFAULT_HYPOTHESES): backend(name, multi=True)
    for name in ("icp", "icp_p2pl", "spore", "spore_icp")
}
#: the default rows of ``--tail heavy``: every backend with and without hypotheses
HEAVY_METHODS = ("init", "icp", "icp_p2pl", "spore", "spore_icp", *MH_METHODS)
#: the default rows of ``--tail detector`` (each on both mask kinds); the baseline of its "worse" columns
DETECTOR_METHODS = ("init", "icp_c2f", "icp", "icp_p2pl", "spore", "spore_icp")
DETECTOR_BASELINE = "icp_c2f"

#: rows on frames of meshes no method was trained or tuned on (pybullet's held-out random meshes)
HELDOUT_METHODS: dict[str, Callable[[], Refiner]] = {
    "init_heldout_meshes": backend("init"),
    "icp_heldout_meshes": backend("icp"),
    "spore_heldout_meshes": backend("spore"),
}
DEFAULT_HELDOUT_FRAMES = 20

COLUMNS = (
    "add_auc",
    "ad_auc",
    "adi_auc",
    "ad_recall_01d",
    "ad_recall_005d",
    "ad_recall_002d",
    "plausible_rate",
    "plausible_rate_gt",
    "ms_per_frame",
    "ms_per_object",
    "share_ad_over_01d",
)
DETECTOR_COLUMNS = ("mean_ad_mm", "share_worse_init_5mm", "share_worse_best_5mm")


def benchmark_frames(objects: str, n_frames: int, seed: int) -> tuple[ObjectRegistry, list[Frame]]:
    """The held-out frames: ``n_frames`` generated scenes of the ``objects`` set with PoseCNN-like inits."""
    from spore_core.synthesis.scene_gen import generate_frames, registry_for

    registry = registry_for(objects, seed)
    frames = generate_frames(registry, n_frames, seed, n_objects=(MIN_OBJECTS_PER_FRAME, MIN_OBJECTS_PER_FRAME + 3))
    return registry, frames


def heavy_tail(frames: list[Frame], registry: ObjectRegistry, seed: int) -> list[Frame]:
    """The same frames with heavy-tail initial poses (``--tail heavy``)."""
    from spore_core.synthesis.init_error import with_init_profile

    return with_init_profile(
        frames, lambda f: [registry[int(i)] for i in f.object_ids], "heavy", seed + HEAVY_SEED_OFFSET
    )


def detector_tail(frames: list[Frame], registry: ObjectRegistry, seed: int) -> dict[str, list[Frame]]:
    """The same scenes as an RGB detector on a real sensor hands them over, per mask kind (``--tail detector``):
    {"noisy": ..., "rendered": ...}, both with the same poses, misses and artefacts."""
    from spore_core.synthesis.detector import MASK_MODES, detector_frames

    return {m: detector_frames(frames, registry, seed + DETECTOR_SEED_OFFSET, m) for m in MASK_MODES}


def worse_shares(ad: np.ndarray, init_ad: np.ndarray, baseline_ad: np.ndarray | None) -> dict[str, float | None]:
    """Percent of objects whose AD (metres, (N,)) ends more than :data:`WORSE_M` above their init's, and above the
    better of their init's and the baseline's (None without a baseline); the mean AD in millimetres."""
    pct = lambda x: float(100.0 * np.mean(x)) if len(x) else None  # noqa: E731
    best = init_ad if baseline_ad is None else np.minimum(init_ad, baseline_ad)
    return {
        "mean_ad_mm": float(1e3 * np.mean(ad)) if len(ad) else None,
        "share_worse_init_5mm": pct(ad > init_ad + WORSE_M),
        "share_worse_best_5mm": None if baseline_ad is None else pct(ad > best + WORSE_M),
    }


def heldout_mesh_frames(n_frames: int, seed: int) -> tuple[ObjectRegistry, list[Frame]]:
    """Frames of 21 meshes of the held-out split of the pybullet random meshes (ids 101...)."""
    from spore_core.objects.random_meshes import random_mesh_registry
    from spore_core.synthesis.scene_gen import generate_frames

    registry = random_mesh_registry("held_out", 21, seed, 101)
    frames = generate_frames(registry, n_frames, seed, n_objects=(MIN_OBJECTS_PER_FRAME, MIN_OBJECTS_PER_FRAME + 3))
    return registry, frames


def _plausibility_rates(
    frames: list[Frame], registry: ObjectRegistry, poses: list[np.ndarray]
) -> tuple[float | None, float | None]:
    """Percent of objects whose pose is physically plausible: of all objects, and of those whose ground-truth pose
    is plausible (the others cannot be made plausible by a correct pose)."""
    from spore_core.assessment.plausibility import evaluate_frame

    flags, gt_flags = [], []
    for frame, P in zip(frames, poses):
        flags += [rec.plausible is True for rec in evaluate_frame(frame, registry, P)]
        gt_flags += [rec.plausible is True for rec in evaluate_frame(frame, registry, frame.gt_poses)]
    flags, gt_flags = np.array(flags, bool), np.array(gt_flags, bool)
    pct = lambda x: float(100.0 * np.mean(x)) if len(x) else None  # noqa: E731
    return pct(flags), pct(flags[gt_flags])


def evaluate_method(
    refiner: Refiner,
    frames: list[Frame],
    registry: ObjectRegistry,
    ad_symmetric_ids: frozenset[int] | None,
    plausibility: bool = True,
) -> tuple[dict[str, float | None], PoseErrors]:
    """One row of the table: accuracy (percent), plausible rate (percent or None) and latency (ms), and the
    per-object errors it summarises."""
    errors: list[PoseErrors] = []
    poses: list[np.ndarray] = []
    total_s = 0.0
    for frame in frames:
        t0 = time.perf_counter()
        result = refiner.refine(frame, registry)
        total_s += time.perf_counter() - t0
        poses.append(result.poses)
        errors.append(pose_errors(result.poses, frame.gt_poses, frame.object_ids, registry, ad_symmetric_ids))
    all_errors = PoseErrors.concatenate(errors)
    row: dict[str, float | None] = dict(summarize(all_errors))
    row["plausible_rate"], row["plausible_rate_gt"] = (
        _plausibility_rates(frames, registry, poses) if plausibility else (None, None)
    )
    row["ms_per_frame"] = 1e3 * total_s / max(len(frames), 1)
    row["ms_per_object"] = 1e3 * total_s / max(len(all_errors.add), 1)
    row["share_ad_over_01d"] = share_above(all_errors.ad, all_errors.diameters, 0.1)
    return row, all_errors


def format_table(methods: dict[str, dict[str, float | None]]) -> str:
    """Markdown table of the rows (with the detector columns where the rows have them)."""
    columns = COLUMNS + tuple(c for c in DETECTOR_COLUMNS if any(c in row for row in methods.values()))
    head = "| method | " + " | ".join(columns) + " |"
    lines = [head, "|" + "---|" * (len(columns) + 1)]
    for name, row in methods.items():
        cells = ["n/a" if row.get(c) is None else f"{row[c]:.1f}" for c in columns]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _parse(argv: list[str] | None) -> tuple[argparse.Namespace, list[str], list[str]]:
    """The arguments, the rows of the benchmark frames and the rows of the held-out-mesh frames."""
    rows = {**METHODS, **MH_METHODS}
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=DEFAULT_FRAMES, help="number of generated frames")
    parser.add_argument("--seed", type=int, default=DEFAULT_SEED, help="generation seed of the held-out set")
    parser.add_argument(
        "--methods",
        default=None,
        help=f"comma-separated, from {sorted(rows) + sorted(HELDOUT_METHODS)} (default: "
        f"{','.join(METHODS)} and the held-out-mesh rows; with --tail heavy {','.join(HEAVY_METHODS)};"
        f" with --tail detector {','.join(DETECTOR_METHODS)})",
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help=f"JSON result file (default {DEFAULT_OUT.name}; {DEFAULT_HEAVY_OUT.name} with --tail heavy, "
        f"{DEFAULT_DETECTOR_OUT.name} with --tail detector)",
    )
    parser.add_argument("--objects", default="ycbv", help="object set: ycbv | random | mixed")
    parser.add_argument("--no-plausibility", action="store_true", help="skip the plausible-rate column")
    parser.add_argument(
        "--heldout-frames",
        type=int,
        default=DEFAULT_HELDOUT_FRAMES,
        help="frames of held-out meshes for the *_heldout_meshes rows (0 = skip them)",
    )
    parser.add_argument(
        "--tail",
        choices=TAILS,
        default="default",
        help="initial errors: the PoseCNN-like profile of the generated frames, 'heavy' (the same "
        "frames with heavy-tail initial poses) or 'detector' (current RGB estimators on a real "
        "sensor, both mask kinds)",
    )
    parser.add_argument(
        "--hypotheses", type=int, default=DEFAULT_HYPOTHESES, help="starting poses per object of the *_mh rows"
    )
    args = parser.parse_args(argv)
    if args.frames < 1:
        parser.error("--frames must be >= 1")
    if args.hypotheses < 2:
        parser.error("--hypotheses must be >= 2 (the rows without _mh are the single-hypothesis ones)")
    default_run = args.methods is None
    if default_run:
        args.methods = ",".join({"heavy": HEAVY_METHODS, "detector": DETECTOR_METHODS}.get(args.tail, METHODS))
    if args.out is None:
        args.out = {"heavy": DEFAULT_HEAVY_OUT, "detector": DEFAULT_DETECTOR_OUT}.get(args.tail, DEFAULT_OUT)
    names = [m.strip() for m in args.methods.split(",") if m.strip()]
    unknown = [m for m in names if m not in rows and m not in HELDOUT_METHODS]
    if unknown or not names:
        parser.error(f"unknown methods {unknown}; choose from {sorted(rows) + sorted(HELDOUT_METHODS)}")
    heldout_names = [m for m in names if m in HELDOUT_METHODS]
    if default_run and args.tail == "default" and args.heldout_frames > 0:  # the default run includes them
        heldout_names = list(HELDOUT_METHODS)
    return args, [m for m in names if m in rows], heldout_names


def main(argv: list[str] | None = None) -> int:
    args, names, heldout_names = _parse(argv)
    rows_of = {**METHODS, **MH_METHODS}
    t0 = time.perf_counter()
    registry, frames = benchmark_frames(args.objects, args.frames, args.seed)
    sets = {"": frames}
    if args.tail == "heavy":
        sets = {"": heavy_tail(frames, registry, args.seed)}
    elif args.tail == "detector":
        detector = detector_tail(frames, registry, args.seed)
        sets = {"": detector["noisy"], "_rendered_masks": detector["rendered"]}
    frames = sets[""]
    n_objects = int(sum(len(f.object_ids) for f in frames))
    print(
        f"{len(frames)} frames, {n_objects} objects ({args.objects}, seed {args.seed}, {args.tail} tail) "
        f"generated in {time.perf_counter() - t0:.1f} s"
    )
    sym_ids = YCBV_AD_SYMMETRIC_IDS if args.objects == "ycbv" else None
    rows = {}
    for suffix, set_frames in sets.items():
        errors: dict[str, PoseErrors] = {}
        for name in names:
            rows[name + suffix], errors[name] = evaluate_method(
                rows_of[name](args.hypotheses), set_frames, registry, sym_ids, not args.no_plausibility
            )
            print(
                f"  {name + suffix}: ADD AUC {rows[name + suffix]['add_auc']:.1f}, "
                f"{rows[name + suffix]['ms_per_object']:.1f} ms/object"
            )
        if args.tail == "detector" and "init" in errors:
            base = errors.get(DETECTOR_BASELINE)
            for name in names:
                rows[name + suffix].update(
                    worse_shares(errors[name].ad, errors["init"].ad, None if base is None else base.ad)
                )
    result_extra = {}
    if heldout_names and args.heldout_frames > 0:
        h_registry, h_frames = heldout_mesh_frames(args.heldout_frames, args.seed)
        if args.tail == "heavy":
            h_frames = heavy_tail(h_frames, h_registry, args.seed)
        result_extra = {
            "heldout_frames": len(h_frames),
            "heldout_objects": int(sum(len(f.object_ids) for f in h_frames)),
        }
        for name in heldout_names:
            rows[name] = evaluate_method(HELDOUT_METHODS[name](), h_frames, h_registry, None, not args.no_plausibility)[
                0
            ]
            print(f"  {name}: ADD AUC {rows[name]['add_auc']:.1f}, {rows[name]['ms_per_object']:.1f} ms/object")
    print(format_table(rows))
    if args.tail == "detector":
        result_extra["missed_objects"] = int(sum(len(f.meta["missed_ids"]) for f in frames))
    result = {
        "frames": len(frames),
        "objects": n_objects,
        **result_extra,
        "tail": args.tail,
        "hypotheses": args.hypotheses,
        "methods": rows,
    }
    write_result(args.out, result, __file__, argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
