"""launch/refiner.launch.py without a ROS install.

ROS 2's ``launch`` and ``launch_ros`` have no wheels here (the ``launch`` on PyPI is an unrelated 2017 project,
Flowdas' application launcher, pinning PyYAML < 3.13), so the launch file is loaded against small stand-ins of
the part of their API it uses (actions, substitutions, launch_ros.actions.Node with launch_ros' command-line
rules), its description is "launched" by visiting its entities in order, and the command it would run is then
run for real: the installed ``refiner`` console script with the shipped params file and Fast DDS profile.
"""

from __future__ import annotations

import importlib.util
import re
import sys
import types
from pathlib import Path
from typing import Any

import pytest
from ros_harness import ROOT, RefinerProcess, pick_domain_id, ros_env

from msg_bridge.contract import INPUTS, OBJECT_INPUTS

LAUNCH_FILE = ROOT / "launch" / "refiner.launch.py"
PROFILE_VARS = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE", "FASTDDS_BUILTIN_TRANSPORTS")
TOPICS = tuple(dict.fromkeys((*INPUTS, *OBJECT_INPUTS)))  # every input a remap argument names


class Context:
    """launch.LaunchContext's part: launch configurations and the environment of the processes started."""

    def __init__(self, arguments: dict[str, str], environ: dict[str, str]) -> None:
        self.launch_configurations = dict(arguments)
        self.environment = dict(environ)


def perform(value: Any, context: Context) -> str:
    """A launch "SomeSubstitutionsType": text, a substitution, or a list of them (concatenated)."""
    if isinstance(value, str):
        return value
    if isinstance(value, (list, tuple)):
        return "".join(perform(v, context) for v in value)
    return value.perform(context)


class _Entity:
    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.args, self.kwargs = args, kwargs


class LaunchConfiguration(_Entity):
    def perform(self, context: Context) -> str:
        return context.launch_configurations[self.args[0]]


class PathJoinSubstitution(_Entity):
    def perform(self, context: Context) -> str:
        return str(Path(*(perform(p, context) for p in self.args[0])))


class FindPackageShare(_Entity):
    def perform(self, context: Context) -> str:
        assert self.args[0] == "spore_ros"
        return str(ROOT)  # the source tree is laid out as the share directory (spore_ros.params.share_dir)


class LaunchDescription(_Entity):
    pass


def _stub_modules() -> dict[str, types.ModuleType]:
    mods = {
        name: types.ModuleType(name)
        for name in (
            "launch",
            "launch.actions",
            "launch.substitutions",
            "launch_ros",
            "launch_ros.actions",
            "launch_ros.substitutions",
        )
    }
    mods["launch"].LaunchDescription = LaunchDescription
    for name in ("DeclareLaunchArgument", "OpaqueFunction", "SetEnvironmentVariable"):
        setattr(mods["launch.actions"], name, type(name, (_Entity,), {}))
    mods["launch.substitutions"].LaunchConfiguration = LaunchConfiguration
    mods["launch.substitutions"].PathJoinSubstitution = PathJoinSubstitution
    mods["launch_ros.actions"].Node = type("Node", (_Entity,), {})
    mods["launch_ros.actions"].LifecycleNode = type("LifecycleNode", (_Entity,), {})
    mods["launch_ros.substitutions"].FindPackageShare = FindPackageShare
    return mods


@pytest.fixture
def description(monkeypatch):
    for name, mod in _stub_modules().items():
        monkeypatch.setitem(sys.modules, name, mod)
    spec = importlib.util.spec_from_file_location("refiner_launch", LAUNCH_FILE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.generate_launch_description()


def launch(description: LaunchDescription, arguments: dict[str, str], environ: dict[str, str]) -> tuple[list, dict]:
    """Visit the description as ``ros2 launch`` would: (the refiner's command line, its environment)."""
    ctx = Context(arguments, environ)
    commands = []
    pending = list(description.args[0])
    while pending:
        e = pending.pop(0)
        kind = type(e).__name__
        if kind == "DeclareLaunchArgument":
            ctx.launch_configurations.setdefault(e.args[0], perform(e.kwargs["default_value"], ctx))
        elif kind == "OpaqueFunction":
            pending[:0] = e.kwargs["function"](ctx) or []
        elif kind == "SetEnvironmentVariable":
            ctx.environment[e.args[0]] = perform(e.args[1], ctx)
        elif kind in ("Node", "LifecycleNode"):
            commands.append(_node_command(e.kwargs, ctx))
    assert len(commands) == 1
    return commands[0], ctx.environment


def _node_command(kw: dict[str, Any], ctx: Context) -> list[str]:
    """launch_ros.actions.Node's command: lib/<package>/<executable> (here the venv's console script of the same
    name), node name and namespace remaps, a params file per entry (a dict becomes a file; -p says the same)."""
    assert kw["package"] == "spore_ros"
    cmd = [str(Path(sys.executable).parent / kw["executable"]), "--ros-args", "-r", f"__node:={kw['name']}"]
    ns = perform(kw["namespace"], ctx)
    if ns:
        cmd += ["-r", f"__ns:=/{ns.lstrip('/')}"]
    for entry in kw["parameters"]:
        if isinstance(entry, dict):
            cmd += [a for k, v in entry.items() for a in ("-p", f"{k}:={perform(v, ctx)}")]
        else:
            cmd += ["--params-file", perform(entry, ctx)]
    return cmd + [a for src, dst in kw["remappings"] for a in ("-r", f"{src}:={perform(dst, ctx)}")]


def _clean_env() -> dict[str, str]:
    import os

    return {k: v for k, v in os.environ.items() if k not in PROFILE_VARS}


def test_launch_declares_its_arguments_with_defaults(description):
    declared = {e.args[0]: e.kwargs for e in description.args[0] if type(e).__name__ == "DeclareLaunchArgument"}
    assert list(declared) == ["params_file", "backend", "registry", "namespace", "fastdds_profile", "managed", *TOPICS]
    assert all(kw["description"] for kw in declared.values())
    ctx = Context({}, {})
    defaults = {name: perform(kw["default_value"], ctx) for name, kw in declared.items()}
    assert defaults["params_file"] == str(ROOT / "config" / "refiner.yaml")
    assert (defaults["backend"], defaults["registry"], defaults["namespace"], defaults["fastdds_profile"]) == (
        "spore_icp",
        "ycbv",
        "",
        "",
    )
    assert defaults["managed"] == "false"
    assert all(defaults[t] == t for t in TOPICS)  # remap with depth:=/camera/...


def test_the_command_is_the_installed_refiner_with_the_shipped_params_and_fastdds_profile(description, monkeypatch):
    for var in PROFILE_VARS:
        monkeypatch.delenv(var, raising=False)
    cmd, env = launch(description, {"depth": "/camera/depth/image_rect_raw"}, _clean_env())
    exe = Path(cmd[0])
    assert exe.name == "refiner" and exe.is_file()  # the console script pip installed
    assert "from spore_ros.node.refiner import main" in exe.read_text()
    assert cmd[cmd.index("--params-file") + 1] == str(ROOT / "config" / "refiner.yaml")
    assert "refiner.backend:=spore_icp" in cmd and "objects.registry:=ycbv" in cmd
    assert "depth:=/camera/depth/image_rect_raw" in cmd and "masks:=masks" in cmd
    assert env["FASTRTPS_DEFAULT_PROFILES_FILE"] == str(ROOT / "config" / "fastdds.xml")
    # both are installed where the share directory lookup finds them
    setup = (ROOT / "setup.py").read_text()
    assert 'glob("config/*.yaml")' in setup and 'glob("config/*.xml")' in setup
    assert re.search(r'"console_scripts".*"refiner = spore_ros\.node\.refiner:main"', setup, re.S)


def test_managed_launches_the_lifecycle_node_with_the_same_parameters_and_topics(description):
    plain, _ = launch(description, {}, _clean_env())
    managed, _ = launch(description, {"managed": "true", "detections": "/detector/detections"}, _clean_env())
    exe = Path(managed[0])
    assert exe.name == "refiner_lifecycle" and exe.is_file()
    assert "from spore_ros.node.lifecycle import main" in exe.read_text()
    assert managed[1:] == [*plain[1:-2], "-r", "detections:=/detector/detections"]  # the same arguments


@pytest.mark.parametrize(
    "environ,argument,want",
    [
        ({"FASTRTPS_DEFAULT_PROFILES_FILE": "/mine.xml"}, "", None),  # the user's own profile stays
        ({"FASTDDS_BUILTIN_TRANSPORTS": "LARGE_DATA"}, "", None),  # so do their builtin transports
        ({}, "/other.xml", "/other.xml"),  # the argument names another
        ({"FASTRTPS_DEFAULT_PROFILES_FILE": "/mine.xml"}, "none", ""),  # 'none': empty, Fast DDS's defaults
    ],
)
def test_fastdds_profile_argument_and_the_users_environment(description, monkeypatch, environ, argument, want):
    env = _clean_env()
    for var in PROFILE_VARS:
        monkeypatch.delenv(var, raising=False)
    for k, v in environ.items():
        monkeypatch.setenv(k, v)
    env.update(environ)
    _, got = launch(description, {"fastdds_profile": argument} if argument else {}, env)
    if want is None:
        assert {k: got.get(k) for k in PROFILE_VARS} == {k: environ.get(k) for k in PROFILE_VARS}
    else:
        assert got["FASTRTPS_DEFAULT_PROFILES_FILE"] == want


@pytest.mark.ros
@pytest.mark.slow
def test_the_launched_command_starts_the_node_with_the_profile(description, monkeypatch, tmp_path):
    for var in PROFILE_VARS:
        monkeypatch.delenv(var, raising=False)
    domain = pick_domain_id()
    cmd, env = launch(
        description, {"backend": "init"}, {k: v for k, v in ros_env(domain).items() if k not in PROFILE_VARS}
    )
    proc = RefinerProcess(tmp_path / "launched.log", env, [], cmd=cmd)
    try:
        proc.wait_log(r"subscribed /depth", 90)
        log = proc.log()
        assert f"Fast DDS configuration from FASTRTPS_DEFAULT_PROFILES_FILE={ROOT / 'config' / 'fastdds.xml'}" in log
        assert "backend 'init' ready" in log
    finally:
        code = proc.stop()
    assert code == 0, proc.log()
