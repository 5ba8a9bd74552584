"""Writing a benchmark's result JSON under bench/results/, with what produced it: the command, the machine, the date.

Every bench script that writes a result calls :func:`write_result`, which records in the result (or in the part of it
that one run produced, ``record``):

- ``command``: the command line as run, ``python bench/<script>.py <args>``;
- ``machine``: :func:`machine_description`, the CPU model, its core count and torch's thread count (when the script
  uses torch);
- ``date``: the UTC time of writing, ISO 8601 to the second.
"""

from __future__ import annotations

import json
import os
import platform
import shlex
import sys
from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


def cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo (the platform's processor name where there is none)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_description() -> str:
    """CPU model, core count and, when this process has imported torch, its intra-op thread count:
    ``"Intel(R) Xeon(R) Processor (2 cores), torch 1 threads"``."""
    torch = sys.modules.get("torch")
    threads = f", torch {torch.get_num_threads()} threads" if torch is not None else ""
    return f"{cpu_model()} ({os.cpu_count()} cores){threads}"


def command_line(script: str | Path, argv: Sequence[str] | None = None) -> str:
    """``python bench/<script>.py <args>``: ``script`` (a file of the repository, named relative to it) with
    ``argv`` (default the process's own arguments, ``sys.argv[1:]``), quoted as a shell would need them."""
    path = Path(script).resolve()
    name = path.relative_to(ROOT).as_posix() if path.is_relative_to(ROOT) else str(script)
    args = list(sys.argv[1:] if argv is None else argv)
    return shlex.join(["python", name, *args])


def utc_now() -> str:
    """The current UTC time, ISO 8601 to the second: ``"2026-12-25T06:40:00+00:00"``."""
    return datetime.now(UTC).isoformat(timespec="seconds")


def write_result(
    path: Path,
    data: dict[str, Any],
    script: str | Path,
    argv: Sequence[str] | None = None,
    record: dict[str, Any] | None = None,
) -> None:
    """Write ``data`` to ``path`` as indented JSON (the folder made) and say where.

    ``command`` (:func:`command_line` of ``script`` and ``argv``), ``machine`` and ``date`` are set in ``record``, the
    part of ``data`` this run produced (default ``data`` itself: a file of one run).
    """
    target = data if record is None else record
    target.update(command=command_line(script, argv), machine=machine_description(), date=utc_now())
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2) + "\n")
    print(f"wrote {path}")


def recorded(data: Any, key: str) -> list[str]:
    """Every value of ``key`` a result records (top level, ``settings``, ``validation``, each of ``runs``), distinct;
    a ``{"platform": ..., "cpus": ...}`` machine as ``"<platform>, <cpus> CPUs"``."""
    places = [data, data.get("settings", {}), data.get("validation", {}), *data.get("runs", {}).values()]
    found: list[str] = []
    for place in places:
        value = place.get(key) if isinstance(place, dict) else None
        if isinstance(value, dict):
            value = f"{value.get('platform', '?')}, {value.get('cpus', '?')} CPUs"
        if value and str(value) not in found:
            found.append(str(value))
    return found
