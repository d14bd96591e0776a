"""Episode records (design section 4): the builder, validation and the msgpack codec.

A record is a dict of NumPy arrays for one finished episode with N = T + 1 entries for T env
steps; entry s holds observation x_s and what arrived with it (Dreamer's convention):

===================  ===================  =================================================
key                  shape, dtype         meaning at index s
===================  ===================  =================================================
``image``            (N, H, W, 3) uint8   observation x_s
``action``           (N,) int64           action taken at s - 1 that led to x_s (0 at s = 0)
``assigned``         (N,) int16           task assigned at s (``obs["task"]`` at s)
``task_reward``      (N, K) float32       reward vector received on arriving at x_s
``task_completed``   (N, K) bool          tasks completed on the transition into s
``is_first``         (N,) bool            episode start
``is_last``          (N,) bool            last entry
``is_terminal``      (N,) bool            death or all tasks done
===================  ===================  =================================================

Optional keys (() int64 each): ``policy_version``, the learner version that collected the
episode (the version the collector held when the episode finished: an episode that straddles
a weights update, or the end of the random prefill, carries the later one); ``episode_key``,
a random id the sender gives the episode so that a replay shard stores a retried send once
(:meth:`mtd.replay.ReplayShard.add`).

The codec is msgpack with NumPy arrays as an ext type (dtype, shape, raw bytes) and a CRC32 of
the body, so truncated or corrupt bytes are refused. There is no pickle anywhere. The two
sides read and write the same things: :func:`encode` refuses what :func:`decode` would not
read back as it was (non-string map keys, ext values, void, structured or masked arrays), and
:func:`decode` refuses what msgpack reads but our encoder never writes (msgpack timestamps,
bytes map keys, void arrays) as corrupt bytes.
"""

from __future__ import annotations

import struct
import zlib
from typing import Any, Mapping, Sequence

import msgpack
import numpy as np

__all__ = [
    "REQUIRED",
    "OPTIONAL",
    "RecordError",
    "EpisodeBuilder",
    "validate",
    "encode",
    "decode",
    "num_steps",
    "entry_nbytes",
]

# key -> (dtype, trailing shape) where "K" stands for the number of tasks and "I" for the
# image shape (H, W, 3).
REQUIRED: dict[str, tuple[np.dtype, str]] = {
    "image": (np.dtype(np.uint8), "I"),
    "action": (np.dtype(np.int64), ""),
    "assigned": (np.dtype(np.int16), ""),
    "task_reward": (np.dtype(np.float32), "K"),
    "task_completed": (np.dtype(np.bool_), "K"),
    "is_first": (np.dtype(np.bool_), ""),
    "is_last": (np.dtype(np.bool_), ""),
    "is_terminal": (np.dtype(np.bool_), ""),
}
OPTIONAL: dict[str, np.dtype] = {"policy_version": np.dtype(np.int64),
                                  "episode_key": np.dtype(np.int64)}


class RecordError(ValueError):
    """A record or its encoded bytes are malformed; the message names the field."""


def entry_nbytes(num_tasks: int, image_shape: Sequence[int]) -> int:
    """Bytes one entry (step) of a record takes in its arrays, for ``num_tasks`` tasks and
    images of ``image_shape``: what a replay shard holds in memory per stored step (12,411
    at Crafter's 64 x 64 x 3 and 22 tasks, 99 % of it the image)."""
    sizes = {"K": int(num_tasks), "I": int(np.prod(image_shape))}
    return sum(dtype.itemsize * sizes.get(tail, 1) for dtype, tail in REQUIRED.values())


def num_steps(record: Mapping[str, np.ndarray]) -> int:
    """Env steps T of a record: its N entries less the reset entry."""
    return int(len(record["is_first"])) - 1


class EpisodeBuilder:
    """Turns env steps into an episode record.

    >>> b = EpisodeBuilder()
    >>> b.reset(obs, info)                      # doctest: +SKIP
    >>> b.step(action, obs, info, terminated)   # doctest: +SKIP
    >>> record = b.finish()                     # doctest: +SKIP

    ``obs`` is the env's observation dict (``image`` and one-hot ``task``); ``info`` carries
    ``task_rewards`` and ``task_completed`` (the step's info of :class:`MultiTaskCrafter`).
    ``reset`` and ``step`` raise :class:`RecordError` for a ``task`` that is not a one-hot of
    the episode's K tasks and for per-task vectors of another length; the step is not added.
    """

    def __init__(self):
        self._rows: dict[str, list] | None = None
        self._k = 0  # tasks of the episode begun by reset()

    def __len__(self) -> int:
        return 0 if self._rows is None else len(self._rows["action"])

    def reset(self, obs: Mapping[str, Any], info: Mapping[str, Any] | None = None) -> None:
        task = np.asarray(obs["task"])
        k = int(task.shape[-1]) if task.ndim else 0
        self._k = k
        self._rows = {key: [] for key in REQUIRED}
        try:
            self._append(obs, 0, np.zeros(k, np.float32), np.zeros(k, bool), True, False)
        except RecordError:
            self._rows = None  # no episode begun: step() refuses until a good reset
            raise

    def step(self, action: int, obs: Mapping[str, Any], info: Mapping[str, Any],
             terminated: bool) -> None:
        if self._rows is None:
            raise RuntimeError("EpisodeBuilder.step() before reset()")
        self._append(obs, int(action), info["task_rewards"], info["task_completed"], False,
                     bool(terminated))

    def finish(self, policy_version: int | None = None) -> dict[str, np.ndarray]:
        """The finished record (marks the last entry) and a clear builder."""
        if self._rows is None:
            raise RuntimeError("EpisodeBuilder.finish() before reset()")
        rows, self._rows = self._rows, None
        rec = {key: np.asarray(rows[key], dtype=REQUIRED[key][0]) for key in REQUIRED}
        rec["is_last"][-1] = True
        if policy_version is not None:
            rec["policy_version"] = np.asarray(policy_version, np.int64)
        return rec

    def _append(self, obs, action, reward, completed, first, terminal):
        rows = self._rows
        k = self._k
        task = np.asarray(obs["task"])
        j = int(task.argmax()) if task.size else 0
        if task.shape != (k,) or k == 0 or task[j] != 1 or np.count_nonzero(task) != 1:
            # argmax made an all-zero or multi-hot task a silent task 0 (or the first hot one)
            raise RecordError(f"obs['task'] must be a one-hot vector of the episode's K={k} "
                              f"tasks, got shape {task.shape} with {np.count_nonzero(task)} "
                              "nonzero entries")
        for name, value in (("task_rewards", reward), ("task_completed", completed)):
            if np.shape(value) != (k,):  # else finish() failed, naming no field, on the whole
                raise RecordError(f"info[{name!r}] must have shape ({k},), one entry per task, "
                                  f"got {np.shape(value)}")
        rows["image"].append(obs["image"])
        rows["action"].append(action)
        rows["assigned"].append(j)
        rows["task_reward"].append(reward)
        rows["task_completed"].append(completed)
        rows["is_first"].append(first)
        rows["is_last"].append(False)
        rows["is_terminal"].append(terminal)


def validate(record: Mapping[str, Any]) -> int:
    """Checks a record against design section 4 and returns K, its number of tasks.

    Raises :class:`RecordError` naming the first offending field: a missing or unknown key, a
    wrong dtype or shape, a task completed twice, a non-finite reward, ``assigned`` out of
    ``[0, K)``, a negative ``action`` (a :class:`~mtd.replay.ReplayShard` made with
    ``num_actions`` also refuses those beyond it), inconsistent ``is_first`` / ``is_last``
    flags, or a reset entry (index 0) with an action, a reward or a completion.
    """
    if not isinstance(record, Mapping):
        raise RecordError(f"record must be a dict of arrays, got {type(record).__name__}")
    odd = [key for key in record if not isinstance(key, str)]
    if odd:  # decode() keeps bytes keys; sorting them with str ones raised a TypeError
        raise RecordError(f"record has non-string field name(s) {odd!r}; valid: "
                          f"{list(REQUIRED) + list(OPTIONAL)}")
    missing = [key for key in REQUIRED if key not in record]
    if missing:
        raise RecordError(f"record is missing field(s) {missing}; required: {list(REQUIRED)}")
    unknown = sorted(set(record) - set(REQUIRED) - set(OPTIONAL))
    if unknown:
        raise RecordError(
            f"record has unknown field(s) {unknown}; valid: {list(REQUIRED) + list(OPTIONAL)}")
    for key in record:
        if not isinstance(record[key], np.ndarray):
            raise RecordError(f"field {key!r} must be a numpy array, got "
                              f"{type(record[key]).__name__}")
    # N is the entry count most fields agree on, so a field of another length is the one named
    lengths = [record[key].shape[0] if record[key].ndim else 0 for key in REQUIRED]
    n = max(set(lengths), key=lambda m: (lengths.count(m), m))
    if n < 1:
        raise RecordError("field 'is_first' must have at least one entry, shape (N,)")
    k = record["task_reward"].shape[-1] if record["task_reward"].ndim == 2 else 0
    if k < 1:
        raise RecordError(f"field 'task_reward' must have shape (N, K) with K >= 1, got "
                          f"{record['task_reward'].shape}")
    if record["task_completed"].ndim == 2 and record["task_completed"].shape[1] != k:
        raise RecordError(f"fields 'task_reward' and 'task_completed' disagree on the number of "
                          f"tasks K: {k} and {record['task_completed'].shape[1]}")
    for key, (dtype, tail) in REQUIRED.items():
        arr = record[key]
        if arr.dtype != dtype:
            raise RecordError(f"field {key!r} must have dtype {dtype}, got {arr.dtype}")
        if tail == "I":
            ok = arr.ndim == 4 and arr.shape[0] == n and arr.shape[3] == 3
            want = f"({n}, H, W, 3)"
        elif tail == "K":
            ok = arr.shape == (n, k)
            want = f"({n}, {k})"
        else:
            ok = arr.shape == (n,)
            want = f"({n},)"
        if not ok:
            raise RecordError(f"field {key!r} must have shape {want}, got {arr.shape}")
    for key, dtype in OPTIONAL.items():
        if key in record and (record[key].dtype != dtype or record[key].shape != ()):
            raise RecordError(f"field {key!r} must be a {dtype} scalar array, got "
                              f"{record[key].dtype} {record[key].shape}")
    if not np.all(np.isfinite(record["task_reward"])):
        bad = np.argwhere(~np.isfinite(record["task_reward"]))[0]
        raise RecordError(f"field 'task_reward' has a non-finite value at index {tuple(bad)}")
    twice = np.flatnonzero(record["task_completed"].sum(0) > 1)
    if twice.size:
        raise RecordError(f"field 'task_completed' completes task(s) {twice.tolist()} more "
                          "than once; a task completes at most once per episode")
    assigned = record["assigned"]
    if assigned.min() < 0 or assigned.max() >= k:
        bad = int(assigned[(assigned < 0) | (assigned >= k)][0])
        raise RecordError(f"field 'assigned' has task {bad} out of range [0, {k})")
    actions = record["action"]
    if actions.min() < 0:
        i = int(np.argmax(actions < 0))
        raise RecordError(f"field 'action' has action {int(actions[i])} at index {i}; actions "
                          "are 0 or more")
    first = np.zeros(n, bool)
    first[0] = True
    if not np.array_equal(record["is_first"], first):
        raise RecordError("field 'is_first' must be True at index 0 only")
    if not np.array_equal(record["is_last"], first[::-1]):
        raise RecordError("field 'is_last' must be True at the last index only")
    if record["is_terminal"][:-1].any():
        raise RecordError("field 'is_terminal' may be True only at the last index")
    if record["task_completed"][0].any():
        raise RecordError("field 'task_completed' must be all False at index 0 (reset)")
    if record["action"][0] != 0:
        raise RecordError(f"field 'action' must be 0 at index 0 (no action led to the reset "
                          f"observation), got {int(record['action'][0])}")
    if record["task_reward"][0].any():
        raise RecordError("field 'task_reward' must be all 0 at index 0 (nothing is received "
                          "on reset)")
    return int(k)


# -- codec -------------------------------------------------------------------------------------

_MAGIC = b"MTDE"  # MT-Dreamer episode
_VERSION = 1
_HEADER = struct.Struct("<4sBI")  # magic, format version, crc32 of the body
_EXT_ARRAY = 1


def _default(obj):
    if isinstance(obj, np.ndarray):
        if isinstance(obj, np.ma.MaskedArray):  # tobytes() drops the mask
            raise TypeError("masked arrays cannot be encoded (their mask would be lost)")
        arr = obj if obj.flags.c_contiguous else obj.copy(order="C")  # keeps 0-d arrays 0-d
        if arr.dtype.hasobject:
            raise TypeError("object arrays cannot be encoded")
        if arr.dtype.names is not None:  # dtype.str drops the field names: |V12 comes back
            raise TypeError(f"structured arrays cannot be encoded (fields {arr.dtype.names})")
        if arr.dtype.kind == "V":  # opaque bytes: decode refuses them as corrupt
            raise TypeError(f"void arrays ({arr.dtype.str}) cannot be encoded")
        meta = msgpack.packb([arr.dtype.str, list(arr.shape)])
        return msgpack.ExtType(_EXT_ARRAY, meta + arr.tobytes())
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot encode {type(obj).__name__}")


_META_MAX = 4096  # an array's [dtype, shape] header: a few dozen bytes in practice


def _ext_hook(code: int, data: bytes):
    if code != _EXT_ARRAY:
        raise RecordError(f"corrupt record bytes: unknown ext type {code}")
    # Only the header goes through an Unpacker: fed whole, an array over msgpack's default
    # 100 MiB buffer (an episode of 8534 or more 64x64x3 images) raised BufferFull.
    unpacker = msgpack.Unpacker(raw=False, max_buffer_size=_META_MAX)
    unpacker.feed(data[:_META_MAX])
    try:
        dtype_str, shape = unpacker.unpack()
    except msgpack.OutOfData:
        raise RecordError(f"corrupt record bytes: an array's header is cut off or longer than "
                          f"{_META_MAX} bytes") from None
    offset = unpacker.tell()
    dtype = np.dtype(dtype_str)
    if dtype.hasobject or dtype.kind == "V":  # encode writes neither (nor structured ones)
        raise RecordError(f"corrupt record bytes: {dtype.str} dtype")
    count = int(np.prod(shape, dtype=np.int64))
    if len(data) - offset != count * dtype.itemsize:
        raise RecordError(f"corrupt record bytes: array of shape {shape} and dtype {dtype} "
                          f"needs {count * dtype.itemsize} bytes, has {len(data) - offset}")
    return np.frombuffer(data, dtype=dtype, count=count, offset=offset).reshape(shape)


def _array_bytes(obj) -> int:
    """Bytes of the NumPy arrays in ``obj`` (nested dicts, lists and tuples)."""
    if isinstance(obj, np.ndarray):
        return obj.nbytes
    if isinstance(obj, Mapping):
        return sum(_array_bytes(v) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return sum(_array_bytes(v) for v in obj)
    return 0


def _unreadable(obj, where: str) -> str | None:
    """What in ``obj`` :func:`decode` does not read back: map keys other than strings, msgpack
    ext values of another's making (msgpack packs an ``ExtType`` as it is, and reads its own
    timestamp ext as a ``Timestamp``); None when there is none."""
    if isinstance(obj, (msgpack.ExtType, msgpack.Timestamp)):
        what = (f"ExtType (code {obj.code})" if isinstance(obj, msgpack.ExtType)
                else "Timestamp")
        return f"{where}: a msgpack {what}; only NumPy arrays become ext values"
    if isinstance(obj, Mapping):
        for key, value in obj.items():
            if not isinstance(key, str):
                return (f"{where}: map key {key!r} is a {type(key).__name__}; keys must be "
                        "strings")
            problem = _unreadable(value, f"{where}[{key!r}]")
            if problem:
                return problem
    elif isinstance(obj, (list, tuple)):
        for i, value in enumerate(obj):
            problem = _unreadable(value, f"{where}[{i}]")
            if problem:
                return problem
    return None


def encode(record: Mapping[str, Any]) -> bytes:
    """Record (any dict with string keys of arrays, numbers, strings, lists and such dicts)
    -> bytes; anything :func:`decode` would not read back is a ``TypeError``.

    The packer's buffer starts at the arrays' size: grown by doubling from msgpack's default,
    a 9.9 MB batch took 19 ms to encode against 11 ms pre-sized (same bytes; docs/runtime.md)."""
    if not isinstance(record, Mapping):
        raise TypeError(f"cannot encode a {type(record).__name__}: a record is a dict with "
                        "string keys")
    problem = _unreadable(record, "record")
    if problem:
        raise TypeError(f"cannot encode {problem}")
    packer = msgpack.Packer(default=_default, use_bin_type=True,
                            buf_size=_array_bytes(record) + 65536)
    body = packer.pack(dict(record))
    return _HEADER.pack(_MAGIC, _VERSION, zlib.crc32(body)) + body


def decode(data: bytes) -> dict[str, Any]:
    """bytes -> record; raises :class:`RecordError` on truncated or corrupt bytes.

    Each array is a read-only view of the bytes msgpack hands over for it (msgpack copies
    every ext payload out of ``data``: one copy per array, and ``data`` is not kept).
    """
    data = memoryview(data)
    if len(data) < _HEADER.size:
        raise RecordError(f"truncated record bytes: {len(data)} bytes, header needs "
                          f"{_HEADER.size}")
    magic, version, crc = _HEADER.unpack(data[: _HEADER.size])
    if magic != _MAGIC:
        raise RecordError(f"not an mtd record (an episode, checkpoint or batch): magic "
                          f"{bytes(magic)!r}, expected {_MAGIC!r}")
    if version != _VERSION:
        raise RecordError(f"unsupported record format version {version}; this code reads "
                          f"version {_VERSION}")
    body = data[_HEADER.size:]
    if zlib.crc32(body) != crc:
        raise RecordError("corrupt or truncated record bytes: checksum mismatch")
    try:
        obj = msgpack.unpackb(body, ext_hook=_ext_hook, raw=False, strict_map_key=True)
    except RecordError:
        raise
    except Exception as exc:  # msgpack raises several types on bad input
        raise RecordError(f"corrupt record bytes: {type(exc).__name__}: {exc}") from exc
    if not isinstance(obj, dict):
        raise RecordError(f"corrupt record bytes: top level is {type(obj).__name__}, not a map")
    problem = _unreadable(obj, "record")  # what msgpack reads but encode never writes
    if problem:
        raise RecordError(f"corrupt record bytes: {problem}")
    return obj
