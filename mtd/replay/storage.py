"""On-disk episodes of a replay shard: one file per episode, written atomically.

A shard directory holds ``<episode id, 12 digits>.mtde`` files, each one record encoded with
:func:`mtd.records.encode` (msgpack, CRC32 of the body). A file is first written to a temporary
``.tmp-*.part`` name in the same directory, flushed and fsynced, then renamed over its final
name with :func:`os.replace` (atomic on POSIX), and the directory is fsynced. A reader
therefore sees either a whole episode or none. Temporary files left by a killed writer are
removed when a shard opens the directory. One shard (one process) writes a directory at a time.
"""

from __future__ import annotations

import os
import re
import warnings
from pathlib import Path

from mtd.atomic import atomic_write_bytes, make_dirs
from mtd.records import decode, encode, validate

__all__ = ["SUFFIX", "episode_path", "scan", "write_episode", "write_encoded", "read_episode",
           "delete_episode"]

SUFFIX = ".mtde"
_TMP_PREFIX = ".tmp-"
_TMP_SUFFIX = ".part"
_NAME = re.compile(r"^(\d{12,})\.mtde$")
# what write_encoded's mkstemp makes: .tmp-<id>-<mkstemp's random characters>.part (a looser
# .tmp-*.part match deleted any such file, e.g. a user's .tmp-notes.part)
_TMP_NAME = re.compile(r"^\.tmp-\d{12,}-[a-z0-9_]+\.part$")


def episode_path(directory: Path, episode_id: int) -> Path:
    """``directory / "000000000042.mtde"`` for episode 42."""
    return Path(directory) / f"{episode_id:012d}{SUFFIX}"


def scan(directory: Path, taken: list[int] | None = None) -> list[tuple[int, Path]]:
    """The episode files of ``directory`` as ``(id, path)`` sorted by id.

    Creates the directory if needed and deletes stray temporary files of killed writers.
    Files with other names are left alone and ignored. Entries with an episode's name that
    are not files (a directory ``000000000001.mtde``) are appended to ``taken`` when given:
    their ids must not be written to (every later insert failed on that rename).
    """
    directory = Path(directory)
    make_dirs(directory)
    found = []
    for entry in os.scandir(directory):
        name = entry.name
        if _TMP_NAME.match(name) and entry.is_file(follow_symlinks=False):
            try:
                os.unlink(entry.path)
            except OSError as exc:  # e.g. removed concurrently: nothing to clean
                warnings.warn(f"replay: could not remove stray temp file {entry.path}: {exc}",
                              RuntimeWarning, stacklevel=2)
            continue
        match = _NAME.match(name)
        if match and entry.is_file():
            found.append((int(match.group(1)), Path(entry.path)))
        elif match and taken is not None:
            taken.append(int(match.group(1)))
    found.sort()
    return found


def write_episode(directory: Path, episode_id: int, record) -> Path:
    """Encodes ``record`` and writes it atomically as episode ``episode_id``; returns the path.

    On failure (disk full, permissions) the temporary file is removed and the error raised;
    no partial episode file is ever visible under its final name.
    """
    return write_encoded(directory, episode_id, encode(record))


def write_encoded(directory: Path, episode_id: int, data: bytes) -> Path:
    """:func:`write_episode` for a record already encoded with :func:`mtd.records.encode`."""
    return atomic_write_bytes(episode_path(Path(directory), episode_id), data,
                              tmp_prefix=f"{_TMP_PREFIX}{episode_id:012d}-",
                              tmp_suffix=_TMP_SUFFIX)


def read_episode(path: Path) -> dict:
    """Decodes and validates one episode file.

    Arrays are read-only, one buffer each (:func:`mtd.records.decode`); the file's bytes are
    not kept.

    Raises:
        RecordError: truncated, corrupt (checksum) or invalid record.
        OSError: the file cannot be read.
    """
    data = Path(path).read_bytes()
    record = decode(data)
    validate(record)
    return record


def delete_episode(path: Path) -> None:
    """Removes an evicted episode's file; a file already gone is fine.

    Any other failure (permissions, I/O) is a ``RuntimeWarning``, not an error: the episode has
    already left the shard's memory, so raising would fail an insert that did store its
    episode, and a restart would meet the same file and fail to come back. The file stays, and
    the next reload evicts it again (it is the oldest)."""
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass
    except OSError as exc:
        warnings.warn(f"replay: could not delete evicted episode file {path}: {exc}; it stays "
                      f"on disk and is evicted again on reload", RuntimeWarning, stacklevel=2)
