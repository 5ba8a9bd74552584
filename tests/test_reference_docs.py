"""docs/ros_interface.md's generated blocks match the code, and a change to the code shows up in them."""

from __future__ import annotations

import re
import types

import pytest

from msg_bridge.contract import CAMERA_INFO, DEPTH, INITIAL_POSES, MASKS
from spore_core.refiner_api import FrameError, RejectReason
from spore_ros.node.approx_sync import DISCARD_REASONS
from spore_ros.node.counters import NODE_VALUES, NodeCounters
from spore_ros.param_specs import PARAM_SPECS, ParamSpec
from spore_ros.tools import reference_docs as rd


def test_the_generated_blocks_are_current():
    text = rd.DOC.read_text(encoding="utf-8")
    assert rd.render(text, rd.current_blocks()) == text, "run: python -m spore_ros.tools.reference_docs"
    assert rd.main(["--check"]) == 0


def test_a_parameter_added_to_the_table_makes_the_doc_stale(tmp_path, monkeypatch):
    knob = ParamSpec("tracking.new_knob", 3, "a knob | with a pipe", 0, 9, dynamic=True)
    table = rd.parameters_table((*PARAM_SPECS, knob))
    assert table.splitlines()[-1] == "| `tracking.new_knob` | `3` | [0, 9] | yes | a knob \\| with a pipe |"
    doc = tmp_path / "ros_interface.md"
    doc.write_text(rd.DOC.read_text(encoding="utf-8"), encoding="utf-8")
    monkeypatch.setitem(rd.BLOCKS, "parameters", lambda: table)
    assert rd.main(["--check", "--doc", str(doc)]) == 1
    assert rd.main(["--doc", str(doc)]) == 0  # rewritten
    assert "`tracking.new_knob`" in doc.read_text(encoding="utf-8")
    assert rd.main(["--check", "--doc", str(doc)]) == 0


def test_every_parameter_is_a_row_with_its_default_and_range():
    rows = rd.parameters_table().splitlines()[2:]
    assert [r.split(" | ")[0] for r in rows] == [f"| `{s.name}`" for s in PARAM_SPECS]
    slop = next(r for r in rows if r.startswith("| `sync.slop_s`"))
    assert slop.startswith("| `sync.slop_s` | `0.0` | [0.0, 10.0] | ")
    camera_info = next(r for r in rows if r.startswith("| `sync.camera_info`"))
    assert '| `"latest"` | `"latest"`, `"stamp"` |' in camera_info


def test_the_parameter_file_is_the_table_at_its_defaults_and_a_new_entry_makes_it_stale(tmp_path):
    """config/refiner.yaml is written from the table (tests/test_node.py reads it back: exactly the defaults)."""
    assert rd.CONFIG.read_text(encoding="utf-8") == rd.config_yaml()
    text = rd.config_yaml((*PARAM_SPECS, ParamSpec("outputs.new_knob", 0.5, "a knob", 0.0, 1.0, dynamic=True)))
    assert (
        "      qos_depth: 5  # [1, 1000]\n      new_knob: 0.5  # [0.0, 1.0], dynamic\n    tracking:" in text
    )  # its group
    assert '      marker_mode: "mesh"  # "mesh" | "points" | "none", dynamic\n' in text
    config = tmp_path / "refiner.yaml"
    config.write_text(text, encoding="utf-8")
    assert rd.main(["--check", "--config", str(config)]) == 1
    assert rd.main(["--config", str(config)]) == 0 and config.read_text(encoding="utf-8") == rd.config_yaml()


def test_a_block_without_its_markers_is_an_error():
    with pytest.raises(ValueError, match="parameters"):
        rd.render("no markers here\n", {"parameters": "x"})


def test_every_rejection_and_discard_reason_is_described():
    reference = rd.reference()
    for reason in RejectReason:
        assert reason.description and "\n" not in reason.description
        assert f"| `{reason}` | {reason.description} |" in reference
    assert set(rd.DISCARD_DESCRIPTIONS) == set(DISCARD_REASONS)
    with pytest.raises(ValueError):
        FrameError("no_such_reason", "a reason outside the enum")


def _pattern(key: str) -> re.Pattern[str]:
    """A NODE_VALUES key with its ``<...>`` placeholders as one or more dotted parts."""
    parts = [r"[^.]+(\.[^.]+)*" if p.startswith("<") else re.escape(p) for p in re.split(r"(<[^>]+>)", key) if p]
    return re.compile("".join(parts))


def test_node_values_describe_every_key_of_the_node_status():
    clock = [100.0]
    c = NodeCounters(clock=lambda: clock[0])
    for index in (DEPTH, CAMERA_INFO, MASKS, INITIAL_POSES):
        c.received(index)
    c.refined(12.0, 30.0, 15.0)
    c.published(40.0)
    c.rejected(RejectReason.BAD_ENCODING, "rgb8", 3)
    c.lost(MASKS, "overflow", (DEPTH,))
    sync = types.SimpleNamespace(matched=1, resets=0, dropped=[0, 0, 0, 0])
    transport = {"qos.depth": "reliable (auto)", "transport_lost.depth": 0}
    _, _, values = c.summary(
        sync, {"depth": (1, "RELIABILITY")}, ["masks"], worker_starts=1, worker_pid=7, transport=transport
    )
    patterns = {key: _pattern(key) for key in NODE_VALUES}
    for key in values:
        assert any(p.fullmatch(key) for p in patterns.values()), f"{key} has no entry in NODE_VALUES"
    for key, p in patterns.items():
        assert any(p.fullmatch(k) for k in values), f"NODE_VALUES entry {key} is not a key of the node status"
