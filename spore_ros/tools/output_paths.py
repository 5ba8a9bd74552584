"""Where the ``spore`` tools write, and how.

- A name that comes from input data (a keyframe line's sequence, a scene name) and is joined onto an output folder
  must be one plain file name (:func:`contained_name`): no ``..``, no absolute part, no path separator.
- An output that is one of the inputs (the same file, also through a symlink or a hard link) is refused before
  anything is opened for writing (:func:`refuse_input`).
- Every output file is written as ``<name>.tmp`` beside its target and renamed over it when complete
  (:class:`AtomicFile`, :func:`atomic_output`, :func:`write_text_atomic`), so a killed run leaves the previous
  output intact. A target that exists and is not a regular file (a folder, ``/dev/full``) is refused.
- An output folder (a rosbag2 bag folder: :func:`is_folder_output`) is written as ``<name>.tmp/`` beside it and
  renamed into place when complete (:class:`AtomicFolder`); an existing folder is replaced only when it is empty
  or holds a ``metadata.yaml`` (a previous bag), and never when an input lies inside it.

:class:`OutputPathError` is a usage error (the tools exit 2); :class:`OutputError` is an output that cannot be
written (exit 1); both carry a one-line message naming the path.
"""

from __future__ import annotations

import contextlib
import os
import shutil
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import IO

TMP_SUFFIX = ".tmp"
#: the suffix of an output folder moved aside while its replacement is renamed in (removed right after)
OLD_SUFFIX = ".old"
#: the file that marks a folder as a rosbag2 bag (one :class:`AtomicFolder` may replace)
BAG_FOLDER_MARK = "metadata.yaml"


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


def refuse_input(
    out: str | os.PathLike, inputs: Iterable[str | os.PathLike | None], what: str = "--out", folder: bool = False
) -> None:
    """:class:`OutputPathError` when ``out`` is one of ``inputs`` (same resolved path, or the same file through a
    hard link), or, for an output ``folder``, when an input lies inside it; ``None`` inputs are ignored."""
    out_real = os.path.realpath(out)
    for src in inputs:
        if src is None:
            continue
        src_real = os.path.realpath(src)
        same = src_real == out_real or (folder and src_real.startswith(out_real.rstrip(os.sep) + os.sep))
        with contextlib.suppress(OSError):  # either may not exist: then they are not the same file
            same = same or os.path.samefile(src, out)
        if same:
            raise OutputPathError(f"{what} {out}: is the input {src}; write the output elsewhere")


def cannot_write(path: str | os.PathLike, err: OSError) -> str:
    """The one-line error of an output ``path`` the OS refused: ``<path>: cannot write: <the OS's words>``."""
    return f"{path}: cannot write: {err.strerror or err}"


def output_target(path: str | os.PathLike) -> Path:
    """The file an output at ``path`` replaces (symlinks followed), checked: absent or a regular file."""
    target = Path(os.path.realpath(path))
    if target.exists() and not target.is_file():
        why = "is a directory" if target.is_dir() else "is not a regular file"
        raise OutputError(f"{path}: cannot write: {why}")
    return target


def is_folder_output(path: str | os.PathLike) -> bool:
    """Whether an output named ``path`` is a folder: the name ends with a path separator, or it is a directory."""
    text = os.fspath(path)
    return text.endswith(tuple({os.sep, os.altsep} - {None})) or os.path.isdir(text)


def folder_target(path: str | os.PathLike) -> Path:
    """The folder an output folder at ``path`` replaces (symlinks followed), checked: absent, empty, or a previous
    bag (holds :data:`BAG_FOLDER_MARK`); else :class:`OutputError` naming ``path``."""
    target = Path(os.path.realpath(path))
    if target.exists() and not target.is_dir():
        raise OutputError(f"{path}: cannot write a bag folder: is not a directory")
    if target.is_dir() and any(target.iterdir()) and not (target / BAG_FOLDER_MARK).is_file():
        raise OutputError(
            f"{path}: cannot write a bag folder: is a directory that holds other files and no {BAG_FOLDER_MARK} "
            "(not a rosbag2 bag); name a new or empty folder"
        )
    return target


def _remove_leftover(folder: Path, path: Path) -> None:
    """Remove ``folder``, the temporary or moved-aside folder of an earlier run, when it holds plain files only;
    :class:`OutputError` naming ``path`` when it is something else (a file, a link, a tree of folders)."""
    if not os.path.lexists(folder):
        return
    if folder.is_symlink() or not folder.is_dir() or any(not p.is_file() or p.is_symlink() for p in folder.iterdir()):
        raise OutputError(f"{path}: cannot write: {folder} exists and is not a folder this tool left; move it away")
    shutil.rmtree(folder)


class AtomicFolder:
    """An output folder written as ``<target>.tmp/`` (:attr:`tmp`, created empty), renamed to the target by
    :meth:`commit` (a previous one moved aside to ``<target>.old`` first and removed after); :meth:`discard`
    removes the temporary folder and leaves the target as it was."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self.target = folder_target(path)
        self.tmp = self.target.with_name(self.target.name + TMP_SUFFIX)
        try:
            self.target.parent.mkdir(parents=True, exist_ok=True)
            _remove_leftover(self.tmp, self.path)  # a killed run's: written over, as AtomicFile does
            self.tmp.mkdir()
        except OutputError:
            raise
        except OSError as err:
            raise OutputError(cannot_write(self.path, err)) from err

    def commit(self) -> None:
        """Rename the temporary folder to the target; :class:`OutputError` (the temporary folder removed) on
        failure."""
        old = self.target.with_name(self.target.name + OLD_SUFFIX)
        try:
            if self.target.is_dir() and any(self.target.iterdir()):  # a previous bag (folder_target checked)
                _remove_leftover(old, self.path)
                os.replace(self.target, old)
            os.replace(self.tmp, self.target)  # onto an absent or empty folder
        except OutputError:
            self.discard()
            raise
        except OSError as err:
            self.discard()
            raise OutputError(cannot_write(self.path, err)) from err
        with contextlib.suppress(OSError):
            shutil.rmtree(old)

    def discard(self) -> None:
        with contextlib.suppress(OSError):
            shutil.rmtree(self.tmp)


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
            raise OutputError(cannot_write(self.path, err)) from err

    def commit(self) -> None:
        """Flush, close and rename over the target; :class:`OutputError` (the temporary file removed) on failure."""
        try:
            self.fh.flush()
            os.fsync(self.fh.fileno())
            self.fh.close()
            os.replace(self.tmp, self.target)
        except OSError as err:
            self.discard()
            raise OutputError(cannot_write(self.path, err)) from err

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
            raise OutputError(cannot_write(out.path, err)) from err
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
        raise OutputError(cannot_write(path, err)) from err
    out.commit()
    return Path(path)
