"""The generated blocks of docs/ros_interface.md: the parameter table and the reference tables (rejection reasons,
the synchroniser's discard reasons, the node status values), each written from the code that defines it; and the
node's default parameter file, config/refiner.yaml, written from the parameter table.

    python -m spore_ros.tools.reference_docs            rewrites the blocks in docs/ros_interface.md, and the file
    python -m spore_ros.tools.reference_docs --check    exits 1 when a block or the file is stale

A block lies between ``<!-- generated: NAME -->`` and ``<!-- end generated: NAME -->``; the text outside the
markers is left as it is.
"""

from __future__ import annotations

import argparse
import re
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

from spore_core.refine.backends import BACKENDS
from spore_core.refiner_api import RejectReason
from spore_ros.node.approx_sync import DISCARD_REASONS
from spore_ros.node.counters import NODE_VALUES
from spore_ros.param_specs import PARAM_SPECS, ParamSpec

#: the document the blocks are written into
DOC = Path(__file__).resolve().parents[2] / "docs" / "ros_interface.md"
#: the node's default parameter file (source tree), written whole
CONFIG = Path(__file__).resolve().parents[2] / "config" / "refiner.yaml"

#: why a message left the synchroniser without a set (``lost.<input>.<why>``), one line per
#: :data:`spore_ros.node.approx_sync.DISCARD_REASONS` code
DISCARD_DESCRIPTIONS: dict[str, str] = {
    "overflow": "stamped more than sync.queue_s before a newer message of its input, or its input's queue held "
    "sync.queue_max_messages (it arrived first)",
    "passed_over": "a set with newer messages was emitted: older queued messages can only match worse",
    "out_of_order": "its stamp is not newer than the last one its input gave to a set",
    "duplicate": "a message with the same stamp on the same input replaced it",
    "reset": "stamps jumped backwards and the synchroniser cleared its buffers (looped replay)",
    "no_static": "matched, but no camera_info has been received for its frame_id (sync.camera_info: latest)",
    "late_unpaired": "tracking on: a late mask or initial_poses went without its partner",
    "late_superseded": "tracking on: a late pair whose newer pair went to the tracker instead (one per frame)",
    "late_frame_lost": "tracking on: the worker died with the frame a late pair went with",
}


def _cell(text: str) -> str:
    """``text`` safe inside a Markdown table cell."""
    return text.replace("|", "\\|").replace("\n", " ")


def _value(value: bool | int | float | str) -> str:
    """A parameter value as it is written in a params file: ``true``, ``5``, ``0.05``, ``"ycbv"``."""
    if isinstance(value, bool):
        return f"`{str(value).lower()}`"
    if isinstance(value, str):
        return f'`"{value}"`'
    return f"`{value!r}`"


def _range(spec: ParamSpec) -> str:
    """``[lo, hi]``, the choices, or empty."""
    if spec.choices is not None:
        return ", ".join(_value(c) for c in spec.choices)
    if spec.lo is not None:
        return f"[{spec.lo!r}, {spec.hi!r}]"
    return ""


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(_cell(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def parameters_table(specs: Sequence[ParamSpec] = PARAM_SPECS) -> str:
    """The parameter table: name, default, range or choices, dynamic (a running node takes a change), description,
    in declaration order."""
    rows = [(f"`{s.name}`", _value(s.default), _range(s), "yes" if s.dynamic else "", s.description) for s in specs]
    return _table(("name", "default", "range", "dynamic", "description"), rows)


CONFIG_HEADER = """\
# Parameters of the spore refiner node, at their defaults: written by python -m spore_ros.tools.reference_docs from
# the parameter table (spore_ros/param_specs.py, which holds their descriptions; `ros2 param describe` shows them).
# The node loads this file from its share directory unless another --params-file is given; `-p name:=value`
# overrides either. "dynamic": a running node takes a change (ros2 param set) from its next frame on.
/**:
  ros__parameters:
"""


def _yaml_scalar(value: bool | int | float | str) -> str:
    """``value`` as YAML reads it back with its type: ``true``, ``5``, ``0.05``, ``"ycbv"``."""
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    text = repr(value)
    return text.replace("e", ".0e") if isinstance(value, float) and "e" in text and "." not in text else text


def _yaml_note(spec: ParamSpec) -> str:
    """The comment after a parameter in config/refiner.yaml: its range or choices, and "dynamic"."""
    what = " | ".join(_yaml_scalar(c) for c in spec.choices) if spec.choices is not None else _range(spec)
    return ", ".join(x for x in (what, "dynamic" if spec.dynamic else "") if x)


def config_yaml(specs: Sequence[ParamSpec] = PARAM_SPECS) -> str:
    """config/refiner.yaml: every parameter at its default, nested by its dotted name (in table order, each group
    where its first parameter stands, its other parameters after it), commented by :func:`_yaml_note`."""
    first: dict[tuple[str, ...], int] = {}
    for i, s in enumerate(specs):
        parts = s.name.split(".")
        for k in range(1, len(parts) + 1):
            first.setdefault(tuple(parts[:k]), i)
    grouped = sorted(
        specs, key=lambda s: [first[tuple(s.name.split(".")[:k])] for k in range(1, s.name.count(".") + 2)]
    )
    lines, opened = [CONFIG_HEADER.rstrip("\n")], []
    for s in grouped:
        *groups, key = s.name.split(".")
        same = next((i for i, (a, b) in enumerate(zip(opened, groups)) if a != b), min(len(opened), len(groups)))
        lines += [f"{'  ' * (depth + 2)}{group}:" for depth, group in enumerate(groups[same:], start=same)]
        opened, note = groups, _yaml_note(s)
        lines.append(f"{'  ' * (len(groups) + 2)}{key}: {_yaml_scalar(s.default)}" + (f"  # {note}" if note else ""))
    return "\n".join(lines) + "\n"


def backends_table() -> str:
    """Every refinement backend (``refiner.backend``, ``tracking.backend``): name and what it is."""
    return _table(("backend", "what it is"), [(f"`{name}`", spec.summary) for name, spec in BACKENDS.items()])


def parameters() -> str:
    """The parameters block: the parameter table, then the backends."""
    return "\n\n".join((parameters_table(), "Backends (`refiner.backend`, `tracking.backend`):", backends_table()))


def reasons_table() -> str:
    """Every :class:`RejectReason`: code and meaning."""
    return _table(("reason", "meaning"), [(f"`{r.value}`", r.description) for r in RejectReason])


def discards_table(descriptions: Mapping[str, str] = DISCARD_DESCRIPTIONS) -> str:
    """Every synchroniser discard reason, in :data:`DISCARD_REASONS` order. Raises KeyError for a code without a
    description."""
    return _table(("why", "meaning"), [(f"`{why}`", descriptions[why]) for why in DISCARD_REASONS])


def node_values_table() -> str:
    """Every key of the node status (:data:`spore_ros.node.counters.NODE_VALUES`)."""
    return _table(("key", "meaning"), [(f"`{key}`", text) for key, text in NODE_VALUES.items()])


def reference() -> str:
    """The reference block: rejection reasons, discard reasons, node status values."""
    return "\n\n".join(
        (
            "### Rejection reasons (`rejected.<reason>`)",
            reasons_table(),
            "### Synchroniser discard reasons (`lost.<input>.<why>`)",
            discards_table(),
            "### Node status values",
            node_values_table(),
        )
    )


#: block name -> the function that writes it
BLOCKS: dict[str, Callable[[], str]] = {"parameters": parameters, "reference": reference}


def render(text: str, blocks: Mapping[str, str]) -> str:
    """``text`` with the body of each block ``name -> body`` replaced. Raises ValueError when a block's markers
    are missing or repeated."""
    for name, body in blocks.items():
        begin, end = f"<!-- generated: {name} -->", f"<!-- end generated: {name} -->"
        pattern = re.compile(re.escape(begin) + ".*?" + re.escape(end), re.S)
        if len(pattern.findall(text)) != 1:
            raise ValueError(f"need exactly one generated block {name!r} in the document")
        text = pattern.sub(lambda _, block=f"{begin}\n{body}\n{end}": block, text)
    return text


def current_blocks() -> dict[str, str]:
    """Every block as the code writes it now."""
    return {name: make() for name, make in BLOCKS.items()}


def main(argv: Sequence[str] | None = None) -> int:
    """Rewrite the blocks of ``--doc`` (0), or with ``--check`` say whether they are current (0) or stale (1)."""
    parser = argparse.ArgumentParser(prog="python -m spore_ros.tools.reference_docs", description=__doc__)
    parser.add_argument("--check", action="store_true", help="exit 1 when a generated block is stale")
    parser.add_argument("--doc", type=Path, default=DOC, help="the document (default: docs/ros_interface.md)")
    parser.add_argument("--config", type=Path, default=CONFIG, help="the parameter file (default: config/refiner.yaml)")
    args = parser.parse_args(argv)
    stale = 0
    for path, fresh_of in (
        (args.doc, lambda text: render(text, current_blocks())),
        (args.config, lambda _: config_yaml()),
    ):
        text = path.read_text(encoding="utf-8") if path.is_file() else ""
        fresh = fresh_of(text)
        if fresh == text:
            continue
        if args.check:
            print(f"{path}: generated text is stale; run python -m spore_ros.tools.reference_docs")
            stale = 1
        else:
            path.write_text(fresh, encoding="utf-8")
            print(f"{path}: generated text rewritten")
    return stale


if __name__ == "__main__":
    sys.exit(main())
