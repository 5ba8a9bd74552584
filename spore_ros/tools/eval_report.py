"""The report of an evaluation run (:mod:`spore_ros.tools.evaluation`): the JSON numbers per method, the table
printed for a person, and each method's poses as a BOP results CSV. The numbers are explained in the
evaluation module's docstring."""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from spore_core.metrics import PoseErrors, ar_mspd, ar_mssd, auc, summarize
from spore_core.objects.registry import ObjectModel
from spore_ros.tools.evaluation import EvalRun, MethodRecord
from spore_ros.tools.output_paths import atomic_output


def _latency(values: Sequence[float]) -> dict[str, float]:
    if not values:
        return {"mean": float("nan"), "median": float("nan"), "p90": float("nan"), "max": float("nan")}
    v = np.asarray(values, dtype=np.float64)
    return {
        "mean": float(v.mean()),
        "median": float(np.median(v)),
        "p90": float(np.percentile(v, 90)),
        "max": float(v.max()),
    }


def _per_class(errors: PoseErrors, registry: Mapping[int, ObjectModel]) -> dict[str, dict[str, Any]]:
    out = {}
    for c in np.unique(errors.object_ids):
        sel = errors.object_ids == c
        out[str(int(c))] = {
            "name": registry[int(c)].name,
            "objects": int(sel.sum()),
            "add_auc": auc(errors.add[sel]),
            "ad_auc": auc(errors.ad[sel]),
            "adi_auc": auc(errors.adi[sel]),
        }
        if errors.mssd is not None and errors.mspd is not None and errors.image_widths is not None:
            out[str(int(c))].update(
                ar_mssd=ar_mssd(errors.mssd[sel], errors.diameters[sel]),
                ar_mspd=ar_mspd(errors.mspd[sel], errors.image_widths[sel]),
            )
    return out


def summarize_method(rec: MethodRecord, registry: Mapping[int, ObjectModel]) -> dict[str, Any]:
    """JSON-ready numbers of one method (see the module docstring)."""
    out: dict[str, Any] = {"frames": len(rec.total_ms), "rejected": dict(rec.rejected)}
    err = rec.all_errors()
    out["objects_with_gt"] = int(len(err.add))
    if len(err.add):
        out.update(summarize(err, per_class=True))
        pooled = summarize(err, per_class=False)
        out["pooled"] = {k: pooled[k] for k in ("add_auc", "ad_auc", "adi_auc", "ar_mssd", "ar_mspd") if k in pooled}
        out["per_class"] = _per_class(err, registry)
    counts = {s: rec.statuses.count(s) for s in sorted(set(rec.statuses))}
    known = sum(n for s, n in counts.items() if s != "unknown")
    out["plausibility"] = {
        "rate": 100.0 * counts.get("plausible", 0) / known if known else None,
        "known": known,
        "counts": counts,
    }
    out["latency_ms"] = {"total": _latency(rec.total_ms), "refine": _latency(rec.refine_ms)}
    return out


def write_results_csv(rec: MethodRecord, path: str | Path) -> Path:
    """Write ``rec``'s poses as a BOP results CSV (``scene_id,im_id,obj_id,score,R,t,time``, the format
    bop_toolkit's ``load_bop_results`` reads; R row-major, t in mm, time the image's pipeline seconds), one row per
    returned object pose of every refined frame; atomically (a temporary file in the same folder, renamed).

    Returns ``path``.
    """
    from spore_core.datasets.bop_io import write_bop_results_csv

    path = Path(path)
    with atomic_output(path) as tmp:
        write_bop_results_csv(tmp, [], 0)  # the header, also for a method without a refined frame
        for scene_id, group in itertools.groupby(rec.results, key=lambda r: r.scene_id):
            images = list(group)
            write_bop_results_csv(
                tmp,
                [(r.im_id, r.object_ids, r.poses, r.scores) for r in images],
                scene_id,
                [r.time_s for r in images],
                append=True,
            )
    return path


def report(run: EvalRun, registry: Mapping[int, ObjectModel]) -> dict[str, Any]:
    """The JSON report of a run: bags, frame counts and :func:`summarize_method` per method."""
    return {
        "bags": run.bags,
        "frames": run.n_frames,
        "frames_without_ground_truth": run.n_without_gt,
        "objects_without_init": run.n_without_init,
        "wall_s": run.wall_s,
        "methods": {n: summarize_method(r, registry) for n, r in run.methods.items()},
    }


def _fmt(value: Any) -> str:
    return f"{value:6.1f}" if isinstance(value, (int, float)) else f"{'-':>6}"


def format_table(rep: Mapping[str, Any]) -> str:
    """Human-readable summary of :func:`report` output (one row per method, then per-class AD AUC)."""
    lines = [
        f"{rep['frames']} frames from {len(rep['bags'])} bag(s), "
        f"{rep['frames_without_ground_truth']} without ground truth, "
        f"{rep.get('objects_without_init', 0)} objects without initial pose (not scored)"
    ]
    lines.append(
        f"{'method':<8} {'ADD':>6} {'AD':>6} {'ADI':>6} {'<0.1d':>6} {'<.05d':>6} {'<.02d':>6} "
        f"{'ARmssd':>6} {'ARmspd':>6} {'plaus%':>7} {'ms mean':>8} {'ms p90':>7}"
    )
    for name, m in rep["methods"].items():
        pr = m["plausibility"]["rate"]
        lat = m["latency_ms"]["total"]
        lines.append(
            f"{name:<8} {_fmt(m.get('add_auc'))} {_fmt(m.get('ad_auc'))} {_fmt(m.get('adi_auc'))} "
            f"{_fmt(m.get('ad_recall_01d'))} {_fmt(m.get('ad_recall_005d'))} {_fmt(m.get('ad_recall_002d'))} "
            f"{_fmt(m.get('ar_mssd'))} {_fmt(m.get('ar_mspd'))} "
            f"{(f'{pr:7.1f}' if pr is not None else '      -')} {lat['mean']:8.1f} {lat['p90']:7.1f}"
        )
    first = next(iter(rep["methods"].values()), {})
    if first.get("per_class"):
        names = list(rep["methods"])
        lines.append("per class AD AUC: " + "  ".join(names))
        for c, info in first["per_class"].items():
            vals = "  ".join(
                f"{rep['methods'][n].get('per_class', {}).get(c, {}).get('ad_auc', float('nan')):5.1f}" for n in names
            )
            lines.append(f"  {int(c):3d} {info['name']:<24} n={info['objects']:<4d} {vals}")
    return "\n".join(lines)
