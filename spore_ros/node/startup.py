"""What the ``refiner`` entry point sets up before ``rclpy.init``: the default parameter file, the check of the
``-p`` overrides, and the shipped Fast DDS profile (:func:`ros_args`); and the first thing the node starts, its
refinement worker (:func:`start_worker`).

Fast DDS reads its XML profiles (``FASTRTPS_DEFAULT_PROFILES_FILE``, the name this Fast DDS 2.14 build reads;
``FASTDDS_DEFAULT_PROFILES_FILE`` is Fast DDS 3's) once per process, when the first participant is created
(measured: the variable set after ``import rclpy``, and even after ``rclpy.init``, is still read at the first
node), so setting it at the top of ``main`` is early enough. The shipped profile (``config/fastdds.xml``) gives
the participant a shared-memory segment that holds several 1280 x 720 32FC1 depth + mask frames: with Fast DDS's
default (512 KiB) a large best-effort sample is lost whenever the segment is full (docs/ros_interface.md has the
measurements). The segment belongs to the *sending* participant, so the driver that publishes the images needs
the profile too (the launch file sets it for everything it starts).
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable, MutableMapping
from pathlib import Path
from typing import Any

from spore_ros import params as node_params
from spore_ros.node.worker import Worker, make_worker

#: environment variables that name a user's own Fast DDS configuration; any of them set: the node keeps out
PROFILE_VARS = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE", "FASTDDS_BUILTIN_TRANSPORTS")


def default_profile() -> Path:
    """``config/fastdds.xml`` of the package share directory."""
    return node_params.share_dir() / "config" / "fastdds.xml"


def use_fastdds_profile(env: MutableMapping[str, str] | None = None, profile: Path | None = None) -> str:
    """Point Fast DDS at the shipped profile unless the user chose their own; returns what was done (logged).

    - one of :data:`PROFILE_VARS` set to a value: left alone (the user's profile or builtin transports);
    - ``FASTRTPS_DEFAULT_PROFILES_FILE`` set but empty: no profile at all (removed, so that Fast DDS does not
      complain about an empty path): Fast DDS's defaults;
    - another RMW than Fast DDS (``RMW_IMPLEMENTATION``): nothing to do;
    - otherwise ``FASTRTPS_DEFAULT_PROFILES_FILE`` = ``profile`` (default :func:`default_profile`), if it exists.
    """
    env = os.environ if env is None else env
    for var in PROFILE_VARS:
        if env.get(var):
            return f"Fast DDS configuration from {var}={env[var]}"
    if "FASTRTPS_DEFAULT_PROFILES_FILE" in env or "FASTDDS_DEFAULT_PROFILES_FILE" in env:
        env.pop("FASTRTPS_DEFAULT_PROFILES_FILE", None)
        env.pop("FASTDDS_DEFAULT_PROFILES_FILE", None)
        return "Fast DDS defaults (FASTRTPS_DEFAULT_PROFILES_FILE set empty)"
    rmw = env.get("RMW_IMPLEMENTATION", "")
    if rmw and not rmw.startswith("rmw_fastrtps"):
        return f"no Fast DDS profile ({rmw})"
    path = default_profile() if profile is None else Path(profile)
    if not path.is_file():
        return f"Fast DDS defaults (no profile at {path})"
    env["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(path)
    return f"Fast DDS profile {path} (shipped; set FASTRTPS_DEFAULT_PROFILES_FILE to use another)"


def with_default_params(argv: list[str]) -> list[str]:
    """``argv`` with ``--ros-args --params-file <share>/config/refiner.yaml --`` inserted after the program
    name, unless ``argv`` already names a params file or the default file is missing. Later params files and
    ``-p`` overrides take precedence, so user arguments still win."""
    if "--params-file" in argv:
        return list(argv)
    default = node_params.default_params_file()
    if not default.is_file():
        return list(argv)
    return list(argv[:1]) + ["--ros-args", "--params-file", str(default), "--"] + list(argv[1:])


def ros_args(argv: list[str], prog: str = "refiner") -> tuple[list[str], str] | None:
    """The arguments for ``rclpy.init`` (:func:`with_default_params`) and the Fast DDS profile chosen
    (:func:`use_fastdds_profile`, to be logged), or None (reported on stderr, as ``prog``) when the command line has
    bad parameters: rcl itself drops some of them without a word."""
    problems = node_params.command_line_problems(argv)
    if problems:
        print(f"{prog}: cannot start: bad parameters: {'; '.join(problems)}", file=sys.stderr)
        return None
    profile = use_fastdds_profile()  # before the first participant: Fast DDS reads its profile there
    return with_default_params(argv), profile


def start_worker(p: Any, node_name: str, log: Any, *, registry: Any = None, backend: Any = None) -> Worker:
    """The refinement worker of ``refiner.worker`` for the node's parameters ``p``, started, with what it loaded
    logged (``log``: the node's logger). Raises ValueError for a registry or backend that cannot be loaded."""
    t0 = time.monotonic()
    worker = make_worker(p.worker, p, node_name, registry=registry, backend=backend, log=log.info)
    info = worker.start()  # ValueError (bad registry / backend) -> start-up error
    if info["registry"]:
        log.info(f"objects.registry {p.registry!r} -> {info['registry']}: {info['objects']} object models")
    log.info(f"backend {info['backend']!r} ready in {time.monotonic() - t0:.1f} s (worker: {worker.mode})")
    return worker


def run_node(make_node: Callable[[], Any], args: list[str] | None, prog: str) -> int:
    """Run the node ``make_node()`` makes until SIGINT / SIGTERM / shutdown, with :func:`ros_args` of ``args``
    (default ``sys.argv``); returns the exit status: 0, or 2 for a start-up failure (reported on stderr as ``prog``:
    any exception making the node is a configuration error to the user)."""
    import rclpy
    from rclpy.executors import ExternalShutdownException

    prepared = ros_args(list(sys.argv if args is None else args), prog)
    if prepared is None:
        return 2
    init_args, profile = prepared
    rclpy.init(args=init_args)
    node = None
    try:
        try:
            node = make_node()
        except Exception as err:  # noqa: BLE001 - any start-up failure is a configuration error to the user
            print(f"{prog}: cannot start: {type(err).__name__}: {err}", file=sys.stderr)
            return 2
        node.get_logger().info(profile)
        rclpy.spin(node)  # callbacks only queue work: refinement runs in the worker process (or thread)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0
