"""Atomic file writes: the one copy of the rule every output file of the project follows.

A file is written to a temporary name in the target's own folder (so the rename cannot cross file systems),
flushed and fsynced, then moved over the target with ``os.replace``, and the folder is fsynced so the rename
survives a power cut. A crash, a full disk or a failing writer therefore never leaves a half-written file at the
target and never destroys the previous version; the temporary file is removed on failure.

- :func:`atomic_write_bytes`: write an iterable of byte chunks (PLY, checkpoints, JSON bytes).
- :func:`atomic_write_json`: write a JSON document (objects files, ``summary.json``).
- :func:`atomic_path`: a context manager yielding a temporary file name, for writers that insist on opening the
  file themselves (Open3D's ``write_triangle_mesh``).
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any


def target_folder(path: Path) -> Path:
    """The folder ``path`` will be written in; raise ``ValueError`` naming both when it does not exist."""
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise ValueError(f"{path}: folder {folder} does not exist")
    return folder


def fsync_folder(folder: Path) -> None:
    """Make a rename inside ``folder`` durable (best effort: some file systems refuse to fsync a folder)."""
    try:
        dfd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(dfd)
    except OSError:
        pass
    finally:
        os.close(dfd)


def _unlink_quietly(tmp: str) -> None:
    try:
        os.unlink(tmp)
    except OSError:
        pass


def atomic_write_bytes(path: str | os.PathLike, chunks: Iterable[bytes | bytearray | memoryview]) -> int:
    """Write ``chunks`` (written in order, e.g. a header then array buffers) to ``path`` atomically.

    Args:
        path: target file; its folder must exist.
        chunks: byte-like chunks; a generator is consumed lazily, so large outputs are never joined in memory.
    Returns:
        the number of bytes written.
    Raises:
        ValueError: the folder does not exist.
        OSError: the write, fsync or rename failed (the previous file at ``path`` is untouched, no temp file is
            left). Any exception raised by ``chunks`` propagates the same way.
    """
    path = Path(path)
    folder = target_folder(path)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{path.name}.", suffix=".tmp")
    written = 0
    try:
        with os.fdopen(fd, "wb") as f:
            for c in chunks:
                written += f.write(c)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        _unlink_quietly(tmp)
        raise
    fsync_folder(folder)
    return written


def atomic_write_json(
    path: str | os.PathLike, obj: Any, *, indent: int | None = 2, default: Callable[[Any], Any] | None = None
) -> int:
    """Write ``obj`` as UTF-8 JSON (plus a final newline) atomically; returns the bytes written.

    NaN and infinity are refused (``allow_nan=False``: they are not JSON), before anything is written.

    Args:
        path: target file; its folder must exist.
        obj: the document.
        indent: as for :func:`json.dumps` (default 2: files meant to be read by people).
        default: as for :func:`json.dumps` (e.g. ``str`` for paths in a run summary); ``None`` refuses other types.
    Raises:
        ValueError: ``obj`` is not JSON-serialisable, holds NaN/inf, or the folder does not exist.
        OSError: as for :func:`atomic_write_bytes`.
    """
    try:
        data = json.dumps(obj, indent=indent, allow_nan=False, default=default).encode("utf-8")
    except (TypeError, ValueError) as e:
        raise ValueError(f"{path}: cannot encode as JSON ({e})") from None
    return atomic_write_bytes(path, [data, b"\n"])


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, *, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary file name next to ``path``; on a clean exit move it over ``path`` atomically.

    The writer inside the ``with`` block opens and closes the file itself. If the block raises, or leaves no file,
    the temporary file is removed and ``path`` is untouched.

    Args:
        path: target file; its folder must exist.
        suffix: the temporary name's extension (default: ``path``'s, so writers that pick the format from the
            extension, like Open3D, still see it).
    Raises:
        ValueError: the folder does not exist, or the block wrote no file.
        OSError: the fsync or rename failed.
    """
    path = Path(path)
    folder = target_folder(path)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{path.stem}.", suffix=suffix or path.suffix or ".tmp")
    os.close(fd)
    try:
        yield Path(tmp)
        if not os.path.exists(tmp):
            raise ValueError(f"{path}: the writer left no file")
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            _unlink_quietly(tmp)
    fsync_folder(folder)
