"""Where the ``spore`` tools write, and how.

- A name that comes from input data (a keyframe line's sequence, a scene name) and is joined onto an output folder
  must be one plain file name (:func:`contained_name`): no ``..``, no absolute part, no path separator.
- An output that is one of the inputs (the same file, also through a symlink or a hard link) is refused before
  anything is opened for writing (:func:`refuse_input`).
- Every output file is written as ``<name>.tmp`` beside its target and renamed over it when complete
  (:class:`AtomicFile`, :func:`atomic_output`, :func:`write_text_atomic`), so a killed run leaves the previous
  output intact. A target that exists and is not a regular file (a folder, ``/dev/full``) is refused.

:class:`OutputPathError` is a usage error (the tools exit 2); :class:`OutputError` is an output that cannot be
written (exit 1); both carry a one-line message naming the path.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import IO

TMP_SUFFIX = ".tmp"


class OutputPathError(ValueError):
    """An output path that must not be used: it leaves the output folder, or it is one of the inputs."""


class OutputError(OSError):
    """An output that cannot be written (a folder where a file is expected, no permission, no space): the message
    names the path and the reason."""


def contained_name(name: str, where: str, shown: str | None = None) -> str:
    """``name`` when it is one plain file name inside an output folder, else :class:`OutputPathError`
    ``"<where>: '<shown>' leaves the output folder"`` (``shown``: the input text it came from, default ``name``)."""
    seps = {"/", os.sep, os.altsep} - {None}
    if name in ("", ".", "..") or "\0" in name or any(s in name for s in seps) or os.path.isabs(name):
        text = name if shown is None else shown
        raise OutputPathError(f"{where}: {text!r} leaves the output folder")
    return name


def refuse_input(out: str | os.PathLike, inputs: Iterable[str | os.PathLike | None], what: str = "--out") -> None:
    """:class:`OutputPathError` when ``out`` is one of ``inputs`` (same resolved path, or the same file through a
    hard link); ``None`` inputs are ignored."""
    out_real = os.path.realpath(out)
    for src in inputs:
        if src is None:
            continue
        same = os.path.realpath(src) == out_real
        with contextlib.suppress(OSError):  # either may not exist: then they are not the same file
            same = same or os.path.samefile(src, out)
        if same:
            raise OutputPathError(f"{what} {out}: is the input {src}; write the output elsewhere")


def os_reason(err: OSError) -> str:
    """The OS's words for ``err`` (e.g. "No space left on device")."""
    return err.strerror or str(err)


def output_target(path: str | os.PathLike) -> Path:
    """The file an output at ``path`` replaces (symlinks followed), checked: absent or a regular file."""
    target = Path(os.path.realpath(path))
    if target.exists() and not target.is_file():
        why = "is a directory" if target.is_dir() else "is not a regular file"
        raise OutputError(f"{path}: cannot write: {why}")
    return target


class AtomicFile:
    """An output file written as ``<target>.tmp`` (binary, ``fh``), renamed over the target by :meth:`commit`;
    :meth:`discard` removes the temporary file and leaves the target as it was."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self.target = output_target(path)
        self.tmp = self.target.with_name(self.target.name + TMP_SUFFIX)
        try:
            self.target.parent.mkdir(parents=True, exist_ok=True)
            self.fh: IO[bytes] = open(self.tmp, "wb")  # noqa: SIM115 - closed by commit() / discard()
        except OSError as err:
            raise OutputError(f"{self.path}: cannot write: {os_reason(err)}") from err

    def commit(self) -> None:
        """Flush, close and rename over the target; :class:`OutputError` (the temporary file removed) on failure."""
        try:
            self.fh.flush()
            os.fsync(self.fh.fileno())
            self.fh.close()
            os.replace(self.tmp, self.target)
        except OSError as err:
            self.discard()
            raise OutputError(f"{self.path}: cannot write: {os_reason(err)}") from err

    def discard(self) -> None:
        with contextlib.suppress(OSError):
            self.fh.close()
        with contextlib.suppress(OSError):
            self.tmp.unlink(missing_ok=True)


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike) -> Iterator[Path]:
    """The temporary path to write ``path``'s content to (by name, e.g. a CSV writer that appends); renamed over
    the target when the block ends without an exception, removed otherwise."""
    out = AtomicFile(path)
    out.fh.close()
    try:
        yield out.tmp
        try:
            os.replace(out.tmp, out.target)
        except OSError as err:
            raise OutputError(f"{out.path}: cannot write: {os_reason(err)}") from err
    finally:
        with contextlib.suppress(OSError):
            out.tmp.unlink(missing_ok=True)


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically; returns ``path``."""
    out = AtomicFile(path)
    try:
        out.fh.write(text.encode())
    except OSError as err:
        out.discard()
        raise OutputError(f"{path}: cannot write: {os_reason(err)}") from err
    out.commit()
    return Path(path)
