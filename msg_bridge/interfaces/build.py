"""Build the message packages of :mod:`msg_bridge.interfaces` into the venv when they do not import.

``python -m msg_bridge.interfaces.build [PACKAGE...]`` (``make install`` runs it with the venv's python) installs
into that python's prefix (the venv), for each package of :data:`~msg_bridge.interfaces.PACKAGES`

- that imports from outside the prefix (a ROS install's ``ros-jazzy-vision-msgs``): nothing is done, it is
  never shadowed;
- that imports from the prefix with the ``.msg`` files it was built from equal to ours: nothing is done;
- otherwise: a ``package.xml`` (ament_cmake, member of ``rosidl_interface_packages``) and a ``CMakeLists.txt``
  calling ``rosidl_generate_interfaces`` are written into a temporary folder with the ``.msg`` files, and CMake
  configures, builds and installs it into the prefix against the ROS wheels there (ament_cmake, the rosidl
  generators, geometry_msgs / std_msgs). The built package then must import (and load its type support) from the
  prefix's python in a clean environment, nothing sourced.

The wheels' CMake export files carry the include paths of the machine they were built on (its Python and numpy
headers); :func:`fix_export_paths` points them at this interpreter's first (idempotent). Output: nothing on
success, one line on failure naming the step and the log kept (exit status 1).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import sysconfig
import tempfile
from pathlib import Path

from msg_bridge.interfaces import PACKAGES, InterfacePackage

#: Longest one CMake step (configure, build, install) may run (s); a package builds in ~20-40 s on 2 cores.
STEP_TIMEOUT_S = 900
#: Longest the import probe may run (s)
PROBE_TIMEOUT_S = 120
#: environment variables a clean environment drops: what sourcing a ROS setup file or a workspace sets, and the
#: guard of the wheels' bootstrapper (``ros_wheels_bootstrapper.pth`` re-executes python with the venv's
#: library folders on ``LD_LIBRARY_PATH`` unless it is set)
SOURCED_VARS = (
    "AMENT_PREFIX_PATH",
    "CMAKE_PREFIX_PATH",
    "COLCON_PREFIX_PATH",
    "PYTHONPATH",
    "LD_LIBRARY_PATH",
    "_ROS_WHEELS_BOOTSTRAP_COMPLETE",
)

_PROBE = """\
import json, sys
from importlib import import_module
from rclpy.type_support import check_for_type_support
module = import_module(sys.argv[1] + ".msg")
for name in sys.argv[2:]:
    check_for_type_support(getattr(module, name))
print(json.dumps(module.__file__))
"""

_PACKAGE_XML = """\
<?xml version="1.0"?>
<package format="3">
  <name>{name}</name>
  <version>{version}</version>
  <description>{name} messages from msg_bridge/interfaces, built by spore's install.</description>
  <maintainer email="spore@example.com">spore developers</maintainer>
  <license>{license}</license>
  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>
{depends}
  <exec_depend>rosidl_default_runtime</exec_depend>
  <member_of_group>rosidl_interface_packages</member_of_group>
  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
"""

_CMAKELISTS = """\
cmake_minimum_required(VERSION 3.8)
project({name})
find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
{find_packages}
rosidl_generate_interfaces(${{PROJECT_NAME}}
{msgs}
  DEPENDENCIES {dependencies}
)
ament_export_dependencies(rosidl_default_runtime)
ament_package()
"""


class BuildError(RuntimeError):
    """A step of the message build failed; the message is the one line printed."""


def probe(pkg: InterfacePackage, env: dict[str, str]) -> Path | None:
    """Where ``<pkg>.msg`` imports from (its ``__init__.py``) with every message's type support loaded, run by
    this interpreter in ``env`` outside the source tree; None when it does not import."""
    names = [p.stem for p in pkg.msg_files()]
    with tempfile.TemporaryDirectory(prefix="spore-msgs-probe-") as cwd:
        r = subprocess.run(
            [sys.executable, "-c", _PROBE, pkg.name, *names],
            cwd=cwd,
            env=env,
            capture_output=True,
            text=True,
            timeout=PROBE_TIMEOUT_S,
        )
    if r.returncode != 0:
        return None
    return Path(json.loads(r.stdout.strip().splitlines()[-1]))


def clean_env(prefix: Path) -> dict[str, str]:
    """This environment without what sourcing ROS or a workspace sets, the prefix's ``bin`` first on PATH."""
    env = {k: v for k, v in os.environ.items() if k not in SOURCED_VARS and not k.startswith("ROS_")}
    env["PATH"] = f"{prefix / 'bin'}{os.pathsep}{os.environ.get('PATH', '/usr/bin:/bin')}"
    return env


def up_to_date(pkg: InterfacePackage, prefix: Path) -> bool:
    """Whether the ``.msg`` files installed in ``prefix/share/<pkg>/msg`` are exactly ours (same set, same text)."""
    installed = prefix / "share" / pkg.name / "msg"
    ours = {p.name: p.read_bytes() for p in pkg.msg_files()}
    theirs = {p.name: p.read_bytes() for p in installed.glob("*.msg")} if installed.is_dir() else {}
    return ours == theirs


def needs_build(pkg: InterfacePackage, prefix: Path) -> bool:
    """False when ``pkg`` imports from elsewhere (a ROS install: used as it is) or is our current build in
    ``prefix``; True when it does not import or our build in ``prefix`` is from other definitions."""
    found = probe(pkg, dict(os.environ))
    if found is None:
        return True
    if not found.resolve().is_relative_to(prefix.resolve()):
        return False
    return not up_to_date(pkg, prefix)


def fix_export_paths(prefix: Path) -> list[Path]:
    """Point the Python and numpy include paths of the wheels' ``export_*__rosidl_generator_pyExport.cmake``
    files under ``prefix/share`` at this interpreter's; files already right are left untouched. Returns the
    files rewritten."""
    import numpy

    python_include = sysconfig.get_paths()["include"]
    numpy_include = numpy.get_include()
    patterns = (
        (re.compile(r'[^";]*/include/python3\.\d+(?=[";])'), python_include),
        (re.compile(r'[^";]*/numpy/(?:_core|core)/include(?=[";])'), numpy_include),
    )
    fixed = []
    for path in sorted(prefix.glob("share/*/cmake/export_*__rosidl_generator_pyExport.cmake")):
        text = path.read_text()
        new = text
        for pattern, right in patterns:
            new = pattern.sub(lambda _m, right=right: right, new)
        if new != text:
            tmp = path.with_name(path.name + ".tmp")
            tmp.write_text(new)
            tmp.replace(path)  # a new file: a hard-linked copy of the venv keeps its own
            fixed.append(path)
    return fixed


def write_sources(pkg: InterfacePackage, src: Path) -> None:
    """``package.xml``, ``CMakeLists.txt`` and ``msg/*.msg`` of ``pkg`` in the (new) folder ``src``."""
    (src / "msg").mkdir(parents=True)
    for p in pkg.msg_files():
        shutil.copyfile(p, src / "msg" / p.name)
    depends = "\n".join(f"  <depend>{d}</depend>" for d in pkg.dependencies)
    (src / "package.xml").write_text(
        _PACKAGE_XML.format(name=pkg.name, version=pkg.version, license=pkg.license, depends=depends)
    )
    (src / "CMakeLists.txt").write_text(
        _CMAKELISTS.format(
            name=pkg.name,
            find_packages="\n".join(f"find_package({d} REQUIRED)" for d in pkg.dependencies),
            msgs="\n".join(f'  "msg/{p.name}"' for p in pkg.msg_files()),
            dependencies=" ".join(pkg.dependencies),
        )
    )


def _run(step: str, cmd: list[str], env: dict[str, str], log: Path) -> None:
    """Run one build step, appending its output to ``log``; :class:`BuildError` naming it when it fails."""
    with log.open("a") as fh:
        fh.write(f"$ {' '.join(cmd)}\n")
        fh.flush()
        try:
            r = subprocess.run(cmd, env=env, stdout=fh, stderr=subprocess.STDOUT, timeout=STEP_TIMEOUT_S)
        except (OSError, subprocess.TimeoutExpired) as err:
            raise BuildError(f"{step}: {err}") from None
    if r.returncode != 0:
        raise BuildError(f"{step} exited with status {r.returncode}")


def build(pkg: InterfacePackage, prefix: Path, work: Path) -> None:
    """Generate, compile and install ``pkg`` into ``prefix`` (sources, build tree and log under ``work``)."""
    cmake = shutil.which("cmake")
    if cmake is None:
        raise BuildError("cmake not found (Debian: apt-get install cmake g++)")
    src, tree, log = work / pkg.name / "src", work / pkg.name / "build", work / f"{pkg.name}.log"
    write_sources(pkg, src)
    env = clean_env(prefix)
    env["AMENT_PREFIX_PATH"] = env["CMAKE_PREFIX_PATH"] = str(prefix)
    configure = [cmake, "-S", str(src), "-B", str(tree), f"-DCMAKE_INSTALL_PREFIX={prefix}"]
    configure += [f"-DCMAKE_PREFIX_PATH={prefix}", f"-DPython3_EXECUTABLE={sys.executable}"]
    configure += ["-DCMAKE_BUILD_TYPE=Release", "-DBUILD_TESTING=OFF"]
    _run(f"{pkg.name}: cmake configure", configure, env, log)
    _run(f"{pkg.name}: cmake build", [cmake, "--build", str(tree), "-j", str(os.cpu_count() or 1)], env, log)
    _run(f"{pkg.name}: cmake install", [cmake, "--install", str(tree)], env, log)
    found = probe(pkg, clean_env(prefix))
    if found is None or not found.resolve().is_relative_to(prefix.resolve()):
        raise BuildError(f"{pkg.name}: built, but {pkg.name}.msg does not import from {prefix} in a clean environment")


def build_missing(prefix: Path, names: list[str]) -> list[str]:
    """Build each package of ``names`` that :func:`needs_build` into ``prefix``; the names built. The temporary
    folder is removed on success and kept (its log named in the :class:`BuildError`) on failure."""
    todo = [PACKAGES[n] for n in names if needs_build(PACKAGES[n], prefix)]
    if not todo:
        return []
    fix_export_paths(prefix)
    work = Path(tempfile.mkdtemp(prefix="spore-msgs-build-"))
    for pkg in todo:
        try:
            build(pkg, prefix, work)
        except BuildError as err:
            raise BuildError(f"message build failed: {err} (log: {work / f'{pkg.name}.log'})") from None
    shutil.rmtree(work, ignore_errors=True)
    return [p.name for p in todo]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m msg_bridge.interfaces.build", description=__doc__.split("\n")[0])
    every = ", ".join(PACKAGES)
    ap.add_argument("packages", nargs="*", help=f"packages to build when needed (default: all of {every})")
    args = ap.parse_args(argv)
    unknown = sorted(set(args.packages) - set(PACKAGES))
    if unknown:
        ap.error(f"unknown package(s) {', '.join(unknown)}; defined here: {every}")
    try:
        build_missing(Path(sys.prefix), args.packages or list(PACKAGES))
    except BuildError as err:
        print(err, file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
