"""Hostile outputs of the `spore` tools: names from input data that would leave --out, an output that is its own
input, a folder or a device where a file is expected, negative counts, an interrupted or killed replay, and a
converter resume given a zeroed bag of the right size."""

from __future__ import annotations

import json
import os
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from spore_ros.tools.bag_io import OUTPUT_TOPICS, iter_messages, read_metadata
from spore_ros.tools.cli import main
from spore_ros.tools.output_paths import OutputPathError, contained_name

ROOT = Path(__file__).resolve().parents[1]
DEMO_BAG = ROOT / "bags" / "demo.mcap"


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("line", ["../../evil/000001", "/abs/evil/000001"])
def test_keyframe_line_leaving_the_output_folder_stops_the_run(tmp_path, capsys, line):
    (tmp_path / "data" / "0001").mkdir(parents=True)
    evil = tmp_path / "evil.mcap"
    evil.write_bytes(b"previous")
    kf = tmp_path / "keyframes.txt"
    kf.write_text(f"0001/000001\n\n{line}\n")
    before = _files(tmp_path)
    out = tmp_path / "a" / "b" / "out"
    rc = main(["convert", "ycbv", str(tmp_path / "data"), "--out", str(out), "--keyframes", str(kf), "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert err == f"spore convert: {kf} line 3: {line!r} leaves the output folder", err
    assert _files(tmp_path) == before and not out.exists()  # nothing written anywhere


@pytest.mark.parametrize("name", ["..", ".", "", "a/b", "/etc", "x\0y"])
def test_a_name_must_stay_in_the_output_folder(name):
    with pytest.raises(OutputPathError, match="scenes.json: .* leaves the output folder"):
        contained_name(name, "scenes.json")
    assert contained_name("0048_part001.mcap", "scenes.json") == "0048_part001.mcap"


@pytest.mark.parametrize("link", ["same", "symlink", "hardlink"])
def test_replay_refuses_to_write_over_its_input(tmp_path, capsys, link):
    bag = tmp_path / "in.mcap"
    shutil.copyfile(DEMO_BAG, bag)
    out = {"same": bag, "symlink": tmp_path / "sym.mcap", "hardlink": tmp_path / "hard.mcap"}[link]
    if link == "symlink":
        out.symlink_to(bag)
    elif link == "hardlink":
        os.link(bag, out)
    rc = main(["replay", str(bag), "--out", str(out), "--backend", "init"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "is the input" in err and str(out) in err, err
    assert bag.read_bytes() == DEMO_BAG.read_bytes()
    assert not list(tmp_path.glob("*.tmp"))


def test_replay_output_that_cannot_be_a_file_is_one_line(tmp_path, capsys):
    a_file = tmp_path / "file"
    a_file.write_text("x")
    cases = [(tmp_path, "is a directory"), (Path("/dev/full"), "is not a regular file"), (a_file / "o.mcap", "")]
    for out, why in cases:
        rc = main(["replay", str(DEMO_BAG), "--out", str(out), "--backend", "init"])
        err = capsys.readouterr().err
        assert rc == 1 and err.count("\n") == 1 and str(out) in err and why in err, err
        assert "Traceback" not in err
    assert stat.S_ISCHR(os.stat("/dev/full").st_mode) and not Path("/dev/full.tmp").exists()
    assert a_file.read_text() == "x"


def test_eval_out_that_is_a_file_is_one_line(tmp_path, capsys):
    out = tmp_path / "eval_out"
    out.write_text("x")
    rc = main(["eval", str(DEMO_BAG), "--out", str(out), "--backend", "init", "--max-frames", "1", "--overlays", "0"])
    err = capsys.readouterr().err
    assert rc == 1 and err.strip().splitlines() == [f"spore eval: --out {out}: cannot write: is not a directory"]
    assert out.read_text() == "x"


@pytest.mark.parametrize(
    "argv",
    [
        ["replay", "in.mcap", "--out", "o.mcap", "--max-frames", "-1"],
        ["eval", "in.mcap", "--max-frames", "-3"],
        ["eval", "in.mcap", "--overlays", "x"],
        ["train", "--out", "t", "--epochs", "-1"],
        ["train", "--out", "t", "--epochs", "0"],
        ["make-bag", "--frames", "0"],
        ["generate", "--out", "g", "--scenes", "0"],
        ["convert", "ycbv", "d", "--out", "o", "--max-frames-per-bag", "0"],
        ["replay", "in.mcap", "--out", "o.mcap", "--hypotheses", "0"],
    ],
)
def test_numeric_options_are_range_checked(tmp_path, capsys, monkeypatch, argv):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exc:
        main(argv)
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "expected an integer" in err, err
    assert not list(tmp_path.iterdir())


def _replay_stopped_at(tmp_path: Path, out: Path, how: str) -> subprocess.CompletedProcess:
    """``spore replay`` of the demo bag that, at its 4th frame, gets a lost SIGTERM (``how`` "term": it stops at
    the frame boundary) or kills itself (``how`` "kill", SIGKILL)."""
    act = "'SIGTERM'" if how == "term" else "os.kill(os.getpid(), 9)"
    code = (
        "import os, sys; import spore_ros.tools.commands.replay as r; c = [0]\n"
        "def check():\n    c[0] += 1\n    return (" + act + ") if c[0] > 3 else ''\n"
        "r._interrupt_on_signals = lambda: check\n"
        "from spore_ros.tools.cli import main; sys.exit(main(sys.argv[1:]))"
    )
    cmd = [sys.executable, "-c", code, "replay", str(DEMO_BAG), "--out", str(out), "--backend", "init"]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=120, env=env)


def test_killed_replay_leaves_the_previous_output_and_an_interrupted_one_says_it_is_partial(tmp_path):
    out = tmp_path / "out.mcap"
    out.write_bytes(b"the previous output")
    proc = _replay_stopped_at(tmp_path, out, "kill")
    assert proc.returncode == -9, proc.stderr
    assert out.read_bytes() == b"the previous output"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.mcap", "out.mcap.tmp"]  # only a .tmp beside it
    proc = _replay_stopped_at(tmp_path, out, "term")
    assert proc.returncode == 130 and "complete: false" in proc.stderr and "Traceback" not in proc.stderr
    meta = read_metadata(out)
    (replay,) = meta["spore.replay"]
    assert replay["complete"] == "false" and replay["frames"] == "3"
    (info,) = meta["spore.bag"]
    total = read_metadata(DEMO_BAG)["spore.bag"][0]["frames"]
    assert info["frames"] == "3" and info["input_frames"] == total and int(total) > 3
    assert len(meta["spore.frame"]) == 3
    assert sum(1 for _ in iter_messages(out, [OUTPUT_TOPICS["refined_poses"]])) == 3
    assert [p.name for p in tmp_path.iterdir()] == ["out.mcap"]  # the killed run's .tmp written over and renamed


def test_a_complete_replay_says_so(tmp_path, capsys):
    out = tmp_path / "out.mcap"
    assert main(["replay", str(DEMO_BAG), "--out", str(out), "--backend", "init", "--max-frames", "2"]) == 0
    (replay,) = read_metadata(out)["spore.replay"]
    assert replay["complete"] == "true" and replay["frames"] == "2"
    assert [p.name for p in tmp_path.iterdir()] == ["out.mcap"]


def test_resume_converts_a_zeroed_bag_of_the_right_size_again(ycbv_frames, registry, tmp_path):
    from test_convert import _ycbv_folder

    from spore_ros.tools.convert_manifest import MANIFEST
    from spore_ros.tools.ycbv_convert import convert_ycbv

    data, posecnn = _ycbv_folder(tmp_path, ycbv_frames)
    out = tmp_path / "out"
    convert_ycbv(data, out, registry=registry, posecnn_dir=posecnn, progress=False)
    good = (out / "0002.mcap").read_bytes()
    (out / "0002.mcap").write_bytes(bytes(len(good)))
    rep = convert_ycbv(data, out, registry=registry, posecnn_dir=posecnn, progress=False)
    assert [s.resumed for s in rep.scenes] == [True, False]
    assert (out / "0002.mcap").read_bytes() == good
    entry = json.loads((out / MANIFEST).read_text())["scenes"]["0002"]
    assert len(entry["sha256"]) == 64 and not list(out.glob("*.tmp")) and not list(out.glob("*.part"))


def test_ctrl_c_in_any_command_exits_130_with_one_line(monkeypatch, capsys, tmp_path):
    import spore_ros.tools.commands.generate as generate
    from spore_ros.tools.cli import main

    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(generate, "run", interrupted)
    assert main(["generate", "--out", str(tmp_path / "g"), "--scenes", "1"]) == 130
    err = capsys.readouterr().err
    assert err.strip() == "spore generate: interrupted"
