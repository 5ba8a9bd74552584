"""The ROS packaging is real: colcon builds the package in a temporary workspace, and the installed
``lib/spore_ros/refiner`` (what ``ros2 run spore_ros refiner`` starts) comes up after sourcing
``install/setup.bash`` with its default parameters and finds files through the installed share directory."""

from __future__ import annotations

import ast
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import rclpy
import yaml
from rclpy.parameter_client import AsyncParameterClient
from ros_harness import NODE_NAME, ROOT, Harness, RefinerProcess, pick_domain_id, ros_env

from msg_bridge.interfaces import PACKAGES

pytestmark = [pytest.mark.ros, pytest.mark.slow]

SOURCES = (
    "spore_core",
    "msg_bridge",
    "spore_ros",
    "config",
    "launch",
    "resource",
    "bags",
    "setup.py",
    "setup.cfg",
    "package.xml",
    "LICENSE",
)


@pytest.fixture(scope="module")
def workspace(tmp_path_factory) -> Path:
    ws = tmp_path_factory.mktemp("colcon_ws")
    src = ws / "src" / "spore_ros"
    src.mkdir(parents=True)
    skip = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info")
    for name in SOURCES:
        p = ROOT / name
        if p.is_dir():
            shutil.copytree(p, src / name, ignore=skip)
        elif p.is_file():
            shutil.copy2(p, src / name)
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}:{os.environ.get('PATH', '')}")
    for var in ("AMENT_PREFIX_PATH", "COLCON_PREFIX_PATH", "PYTHONPATH"):
        env.pop(var, None)
    colcon = Path(sys.executable).parent / "colcon"
    r = subprocess.run(
        [str(colcon), "build", "--base-paths", "src"], cwd=ws, env=env, capture_output=True, text=True, timeout=600
    )
    assert r.returncode == 0, f"colcon build failed:\n{r.stdout}\n{r.stderr}"
    return ws


def test_install_layout(workspace):
    prefix = workspace / "install" / "spore_ros"
    exe = prefix / "lib" / "spore_ros" / "refiner"
    assert exe.is_file() and os.access(exe, os.X_OK)
    share = prefix / "share" / "spore_ros"
    assert (share / "package.xml").is_file()
    assert (prefix / "share" / "ament_index" / "resource_index" / "packages" / "spore_ros").is_file()
    assert (share / "config" / "refiner.yaml").read_text() == (ROOT / "config" / "refiner.yaml").read_text()
    objects = yaml.safe_load((share / "config" / "objects_example.yaml").read_text())["objects"]
    for entry in objects:  # the example object set's meshes travel with it
        assert (share / "config" / entry["mesh"]).is_file(), entry["mesh"]
    launch = share / "launch" / "refiner.launch.py"
    tree = ast.parse(launch.read_text())
    calls = {  # the node action's constant keywords (a launch_ros Node or, managed, a LifecycleNode)
        kw.arg: kw.value.value
        for node in ast.walk(tree)
        if isinstance(node, ast.Call) and any(kw.arg == "executable" for kw in node.keywords)
        for kw in node.keywords
        if isinstance(kw.value, ast.Constant)
    }
    constants = {c.value for c in ast.walk(tree) if isinstance(c, ast.Constant)}
    assert calls["package"] == "spore_ros" and {"refiner", "refiner_lifecycle"} <= constants
    assert launch.read_text() == (ROOT / "launch" / "refiner.launch.py").read_text()
    site = next(prefix.glob("lib/python3*/site-packages"))  # the message definitions ship as package data
    for pkg in PACKAGES.values():
        installed = site / "msg_bridge" / "interfaces" / pkg.name / "msg"
        assert sorted(p.name for p in installed.glob("*.msg")) == [p.name for p in pkg.msg_files()], pkg.name


def _start(workspace: Path, tmp_path: Path, domain: int, name: str, ros_args: list[str]) -> RefinerProcess:
    env = ros_env(domain)
    for var in ("AMENT_PREFIX_PATH", "COLCON_PREFIX_PATH", "PYTHONPATH"):
        env.pop(var, None)
    return RefinerProcess(
        tmp_path / f"{name}.log",
        env,
        ros_args,
        cmd=[str(workspace / "install" / "spore_ros" / "lib" / "spore_ros" / "refiner")],
        shell_prefix="source install/setup.bash &&",
        cwd=workspace,
    )


def test_installed_node_comes_up_with_default_parameters(workspace, tmp_path):
    domain = pick_domain_id()
    harness = Harness(domain)
    proc = _start(workspace, tmp_path, domain, "default", [])
    try:
        proc.wait_log(r"subscribed /depth", 120)
        log = proc.log()
        share = workspace / "install" / "spore_ros" / "share" / "spore_ros"
        assert f"share dir {share}" in log  # found through the ament index of the install
        assert f"module {workspace / 'install'}" in log  # the installed code runs, not the source tree
        assert "objects.registry 'ycbv'" in log
        client = AsyncParameterClient(harness.node, NODE_NAME)
        assert client.wait_for_services(timeout_sec=30)
        names = ["objects.registry", "refiner.backend", "sync.slop_s", "sync.queue_s", "qos.depth.reliability"]
        future = client.get_parameters(names)
        harness.wait(future.done, 30, "get_parameters")
        got = [rclpy.parameter.parameter_value_to_python(v) for v in future.result().values]
        doc = yaml.safe_load((share / "config" / "refiner.yaml").read_text())["/**"]["ros__parameters"]
        want = [
            doc["objects"]["registry"],
            doc["refiner"]["backend"],
            doc["sync"]["slop_s"],
            doc["sync"]["queue_s"],
            doc["qos"]["depth"]["reliability"],
        ]
        assert got == want
    finally:
        harness.close()
        code = proc.stop()
    assert code == 0, proc.log()


def test_installed_node_finds_object_models_in_share(workspace, tmp_path):
    domain = pick_domain_id()
    proc = _start(
        workspace,
        tmp_path,
        domain,
        "objects",
        ["-p", "objects.registry:=config/objects_example.yaml", "-p", "refiner.backend:=init"],
    )
    try:
        m = proc.wait_log(r"objects.registry 'config/objects_example.yaml' -> (\S+): (\d+) object models", 120)
        share = workspace / "install" / "spore_ros" / "share" / "spore_ros"
        assert m.group(1) == str(share / "config" / "objects_example.yaml")
        assert int(m.group(2)) == 2
        proc.wait_log(r"subscribed /depth", 60)
    finally:
        code = proc.stop()
    assert code == 0, proc.log()


def test_bad_parameter_fails_start_with_a_clear_message(workspace, tmp_path):
    proc = _start(workspace, tmp_path, pick_domain_id(), "bad", ["-p", "refiner.backend:=magic"])
    proc.proc.wait(120)
    assert proc.stop() == 2
    assert "refiner.backend must be one of" in proc.log()
