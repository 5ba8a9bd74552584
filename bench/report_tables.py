"""The Markdown of bench/report.py's tables: cells (numbers rounded, None empty) and the table kinds every section
builds on (methods of a bench/refine.py result, records, quantities per result, latency stages)."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

from report_sections import METHOD_LABELS, STAGE_ORDER

Results = dict[str, Any]  # result file stem -> its parsed JSON
Column = tuple[str, str | Callable[[dict[str, Any]], Any]]  # header, key or getter of one row


def fmt(value: Any, digits: int = 1) -> str:
    """A table cell: numbers rounded to ``digits`` decimals, None and NaN empty, booleans yes / no."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return ""
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def table(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> list[str]:
    """A Markdown table, cells through :func:`fmt` unless already strings."""
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(c if isinstance(c, str) else fmt(c) for c in row) + " |" for row in rows]
    return lines


def cell(row: dict[str, Any], getter: str | Callable[[dict[str, Any]], Any]) -> Any:
    return row.get(getter) if isinstance(getter, str) else getter(row)


def method_label(name: str) -> str:
    for suffix, words in (("_heldout_meshes", ", held-out meshes"), ("_rendered_masks", ", rendered masks")):
        if name.endswith(suffix):
            return name.removesuffix(suffix) + words
    return METHOD_LABELS.get(name, name)


def plausible(row: dict[str, Any]) -> str:
    return f"{fmt(row.get('plausible_rate'))} ({fmt(row.get('plausible_rate_gt'))})"


ACCURACY: list[Column] = [
    ("ADD", "add_auc"),
    ("AD", "ad_auc"),
    ("ADI", "adi_auc"),
    ("AD rec. 0.1d", "ad_recall_01d"),
    ("0.05d", "ad_recall_005d"),
    ("0.02d", "ad_recall_002d"),
    ("AD > 0.1d %", "share_ad_over_01d"),
    ("plausible % (GT plausible)", plausible),
    ("ms/frame", lambda r: round(r["ms_per_frame"])),
]
DETECTOR: list[Column] = [
    ("ADD AUC", "add_auc"),
    ("AD AUC", "ad_auc"),
    ("mean AD mm", "mean_ad_mm"),
    ("> 5 mm worse than init %", "share_worse_init_5mm"),
    ("> 5 mm worse than the better of init, icp_c2f %", "share_worse_best_5mm"),
    ("plausible %", "plausible_rate"),
    ("ms/frame", lambda r: round(r["ms_per_frame"])),
]


def methods_table(result: dict[str, Any], columns: list[Column]) -> list[str]:
    """One row per method of a bench/refine.py result (``methods``: name -> metrics)."""
    rows = [[method_label(name)] + [cell(m, g) for _, g in columns] for name, m in result["methods"].items()]
    return table(["method"] + [h for h, _ in columns], rows)


def records_table(records: Sequence[dict[str, Any]], columns: list[Column]) -> list[str]:
    """One row per record (a list of dicts), one column per (header, key or getter)."""
    return table([h for h, _ in columns], [[cell(r, g) for _, g in columns] for r in records])


def quantities_table(names: Sequence[str], results: Sequence[dict[str, Any]], rows: list[Column]) -> list[str]:
    """Quantities as rows, one column per result (``names`` head the columns)."""
    return table(["quantity", *names], [[label] + [cell(r, g) for r in results] for label, g in rows])


def stages_table(columns: Sequence[tuple[str, dict[str, Any]]]) -> list[str]:
    """Per-stage wall (process CPU) ms of bench/latency.py; ``columns``: (header, one backend's entry of a run)."""
    present = {s for _, entry in columns for s in entry["wall_ms"]}
    stages = [s for s in STAGE_ORDER if s in present] + sorted(present - set(STAGE_ORDER))
    rows = []
    for stage in stages:
        bold = "**" if stage in ("backend", "total") else ""
        cells = [
            f"{bold}{fmt(e['wall_ms'][stage])} ({fmt(e['cpu_ms'][stage])}){bold}" if stage in e["wall_ms"] else ""
            for _, e in columns
        ]
        rows.append([f"{bold}{stage}{bold}", *cells])
    return table(["stage, ms wall (CPU)"] + [h for h, _ in columns], rows)
