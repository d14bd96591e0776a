"""Atomic file writes: what every episode, checkpoint and run file is written with.

The bytes go to a temporary file in the target's directory, are flushed and fsynced, and the
file is renamed over the target (``os.replace``), then the directory is fsynced so the rename
itself survives a crash. A reader (or a process killed at any moment) sees the old file or the
new one, never a torn one; on failure the temporary file is removed and the error raised.
"""

from __future__ import annotations

import os
import re
import tempfile
from pathlib import Path

__all__ = ["atomic_write_bytes", "fsync_dir", "make_dirs", "remove_stale_temps"]


def fsync_dir(directory: str | os.PathLike) -> None:
    """Makes a rename in ``directory`` durable (best effort where directories can't be opened)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def make_dirs(directory: str | os.PathLike) -> Path:
    """``mkdir -p`` whose new directories survive a crash: each one created is fsynced into
    its parent (a file fsynced into a directory whose own entry was never made durable can
    vanish with it). Returns the path."""
    directory = Path(directory)
    missing = []
    d = directory
    while not d.is_dir():
        missing.append(d)
        if d.parent == d:
            break
        d = d.parent
    for d in reversed(missing):
        d.mkdir(exist_ok=True)
        fsync_dir(d.parent)
    return directory


def atomic_write_bytes(path: str | os.PathLike, data: bytes, *, mode: int = 0o644,
                       tmp_prefix: str | None = None, tmp_suffix: str = ".tmp") -> Path:
    """Writes ``data`` to ``path`` atomically (creating the directory); returns the path.

    ``mode`` is the file's permission bits (``mkstemp`` would leave 0600, which hides run files
    from other users of shared storage); ``tmp_prefix`` / ``tmp_suffix`` name the temporary
    file, so a directory scan can recognise (and clean up) what a killed writer left.
    """
    path = Path(path)
    make_dirs(path.parent)
    prefix = tmp_prefix if tmp_prefix is not None else f".{path.name}."
    fd, tmp = tempfile.mkstemp(prefix=prefix, suffix=tmp_suffix, dir=path.parent)
    try:
        f = os.fdopen(fd, "wb")  # owns fd from here: closed even if fchmod fails
    except BaseException:
        os.close(fd)
        os.unlink(tmp)
        raise
    try:
        with f:
            os.fchmod(fd, mode)
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    fsync_dir(path.parent)
    return path


def remove_stale_temps(directory: str | os.PathLike, names) -> int:
    """Deletes the temporary files that :func:`atomic_write_bytes` (default prefix) of
    ``names`` left in ``directory`` when killed before its rename, ``.<name>.<mkstemp's
    8 characters>.tmp``, regular files only; returns how many. Nothing else is touched: a
    glob of ``.*.tmp`` took a user's ``.notes.tmp`` too, and a directory of that name
    stopped the learner from starting."""
    pattern = re.compile("|".join(rf"\.{re.escape(n)}\.[a-z0-9_]{{8}}\.tmp" for n in names))
    removed = 0
    try:
        entries = list(os.scandir(directory))
    except FileNotFoundError:
        return 0
    for entry in entries:
        if pattern.fullmatch(entry.name) and entry.is_file(follow_symlinks=False):
            try:
                os.unlink(entry.path)
                removed += 1
            except FileNotFoundError:
                pass
    return removed
