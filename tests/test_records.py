"""Episode records: builder, validation errors naming the field, and the msgpack codec."""

import struct
import zlib

import msgpack
import numpy as np
import pytest

from mtd.envs import MultiTaskCrafter
from mtd.records import (EpisodeBuilder, RecordError, decode, encode, entry_nbytes, num_steps,
                         validate)


def random_record(n=12, k=5, seed=0, size=8):
    rng = np.random.default_rng(seed)
    completed = np.zeros((n, k), bool)
    for j in rng.choice(k, size=min(k, 3), replace=False):
        completed[rng.integers(1, n), j] = True
    rec = {
        "image": rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8),
        "action": rng.integers(0, 17, n).astype(np.int64),
        "assigned": rng.integers(0, k, n).astype(np.int16),
        "task_reward": rng.normal(size=(n, k)).astype(np.float32),
        "task_completed": completed,
        "is_first": np.eye(1, n, 0, dtype=bool)[0],
        "is_last": np.eye(1, n, n - 1, dtype=bool)[0],
        "is_terminal": np.eye(1, n, n - 1, dtype=bool)[0],
    }
    rec["action"][0] = 0
    rec["task_reward"][0] = 0
    return rec


def test_builder_from_env_episode():
    env = MultiTaskCrafter(length=60)
    b = EpisodeBuilder()
    obs, info = env.reset(seed=1)
    b.reset(obs, info)
    rng = np.random.default_rng(0)
    tasks, rewards, done = [int(np.argmax(obs["task"]))], [], False
    while not done:
        a = int(rng.integers(17))
        obs, r, term, trunc, info = env.step(a)
        b.step(a, obs, info, term)
        tasks.append(int(np.argmax(obs["task"])))
        rewards.append(info["task_rewards"])
        done = term or trunc
    assert len(b) == len(tasks)
    rec = b.finish(policy_version=3)
    assert validate(rec) == 22
    n = len(rec["is_first"])
    assert n == len(tasks) == num_steps(rec) + 1 and rec["image"].shape == (n, 64, 64, 3)
    assert rec["assigned"].tolist() == tasks
    np.testing.assert_array_equal(rec["task_reward"][1:], np.stack(rewards))
    assert rec["is_first"][0] and rec["is_last"][-1] and rec["is_terminal"][-1] == term
    assert rec["action"][0] == 0 and int(rec["policy_version"]) == 3
    # what the driver's memory warning counts per stored step
    per_entry = sum(arr.nbytes for arr in rec.values() if arr.ndim) / n
    assert per_entry == entry_nbytes(22, (64, 64, 3)) == 12411


def test_codec_exact_round_trip():
    rec = random_record(n=30, k=7)
    rec["policy_version"] = np.asarray(5, np.int64)
    out = decode(encode(rec))
    assert set(out) == set(rec)
    for key in rec:
        assert out[key].dtype == rec[key].dtype and out[key].shape == rec[key].shape
        np.testing.assert_array_equal(out[key], rec[key])
    assert validate(out) == 7


def test_codec_nested_and_scalars():
    obj = {"a": {"b": np.arange(6, dtype=np.float16).reshape(2, 3)}, "n": 3, "s": "x",
           "l": [1, 2], "z": np.zeros((0, 4), np.int32), "g": np.float32(1.5)}
    out = decode(encode(obj))
    np.testing.assert_array_equal(out["a"]["b"], obj["a"]["b"])
    assert out["n"] == 3 and out["s"] == "x" and out["l"] == [1, 2] and out["g"] == 1.5
    assert out["z"].shape == (0, 4)


def test_codec_bytes_are_the_documented_layout():
    """The pre-sized packer writes what plain msgpack writes: header (magic, version, CRC32 of
    the body) + the msgpack map with arrays as ext type 1 (dtype, shape, raw bytes)."""
    import struct
    import zlib

    import msgpack

    rec = {"a": np.arange(6, dtype=np.float32).reshape(2, 3), "n": {"b": np.zeros(0, np.int64)},
           "s": "text", "x": [1, np.ones(3, np.uint8)]}

    def ext(arr):
        meta = msgpack.packb([arr.dtype.str, list(arr.shape)])
        return msgpack.ExtType(1, meta + arr.tobytes())

    plain = {"a": ext(rec["a"]), "n": {"b": ext(rec["n"]["b"])}, "s": "text",
             "x": [1, ext(rec["x"][1])]}
    body = msgpack.packb(plain, use_bin_type=True)
    assert encode(rec) == struct.pack("<4sBI", b"MTDE", 1, zlib.crc32(body)) + body


def test_codec_arrays_over_msgpack_default_buffer():
    """An array over msgpack's default 100 MiB buffer (an episode of 8534 or more 64x64x3
    images; the paper's time limit is 10,000 steps) decodes: it was 'corrupt' (BufferFull)."""
    big = np.zeros(101 * 2**20 + 3, np.uint8)
    big[-1] = 7
    out = decode(encode({"image": big, "n": np.arange(3)}))
    assert out["image"].shape == big.shape and out["image"][-1] == 7 and not out["image"][:-1].any()
    np.testing.assert_array_equal(out["n"], np.arange(3))


def test_an_array_header_cut_off_is_corrupt():
    import msgpack

    # the [dtype, shape] header of ext type 1 needs more bytes than the payload has
    body = msgpack.packb({"x": msgpack.ExtType(1, msgpack.packb(["<f4", [2, 3]])[:-2])},
                         use_bin_type=True)
    import struct
    import zlib

    data = struct.pack("<4sBI", b"MTDE", 1, zlib.crc32(body)) + body
    with pytest.raises(RecordError, match="array's header is cut off or longer than 4096"):
        decode(data)


def test_codec_refuses_object_arrays():
    with pytest.raises(TypeError):
        encode({"x": np.array([object()])})


@pytest.mark.parametrize("bad, match", [
    ({"a": {0: 1}}, r"record\['a'\]: map key 0 is a int"),
    ({"a": [1, {b"k": 2}]}, r"record\['a'\]\[1\]: map key b'k'"),
    ({1.5: 2}, "map key 1.5 is a float"),
    ([np.zeros(2)], "cannot encode a list"),
    # encoded, but came back otherwise (a review's round trips): the fields' names and the
    # mask were lost, and decode refused its own encoding of an ExtType
    ({"a": np.zeros(2, [("x", "<i4"), ("y", "<f8")])}, r"structured arrays .*\('x', 'y'\)"),
    ({"a": np.ma.masked_array([1, 2], mask=[0, 1])}, "masked arrays cannot be encoded"),
    ({"a": np.zeros(3, "V4")}, r"void arrays \(\|V4\) cannot be encoded"),
    ({"a": [msgpack.ExtType(5, b"x")]}, r"record\['a'\]\[0\]: a msgpack ExtType \(code 5\)"),
])
def test_codec_refuses_what_decode_would_not_read(bad, match):
    """Only dicts with string keys are encoded: decode's strict map keys would call any other
    bytes corrupt."""
    with pytest.raises(TypeError, match=match):
        encode(bad)


@pytest.mark.parametrize("cut", [0, 3, 9, 100, -1])
def test_truncated_bytes(cut):
    data = encode(random_record())
    with pytest.raises(RecordError, match="truncated|corrupt"):
        decode(data[:cut])


def test_corrupt_bytes():
    data = bytearray(encode(random_record()))
    data[len(data) // 2] ^= 0xFF
    with pytest.raises(RecordError, match="checksum"):
        decode(bytes(data))
    with pytest.raises(RecordError, match="not an mtd record"):
        decode(b"XXXX" + bytes(data[4:]))
    bad_version = bytearray(data)
    bad_version[4] = 99
    with pytest.raises(RecordError, match="version 99"):
        decode(bytes(bad_version))


def test_validate_ok_and_k_from_record():
    assert validate(random_record(k=3)) == 3
    assert validate(random_record(k=22)) == 22


def _broken(**changes):
    rec = random_record()
    for key, value in changes.items():
        if value is None:
            del rec[key]
        else:
            rec[key] = value(rec) if callable(value) else value
    return rec


@pytest.mark.parametrize("changes,field", [
    ({"image": None}, "image"),
    ({"extra": np.zeros(3)}, "extra"),
    ({"action": lambda r: r["action"].astype(np.int32)}, "action"),
    ({"image": lambda r: r["image"][:, :, :, :2]}, "image"),
    ({"image": lambda r: r["image"].astype(np.float32)}, "image"),
    ({"assigned": lambda r: r["assigned"][:-1]}, "assigned"),
    ({"task_reward": lambda r: r["task_reward"][:, :3]}, "task_reward"),
    ({"task_completed": lambda r: r["task_completed"][:, :3]}, "task_completed"),
    ({"is_terminal": lambda r: r["is_terminal"].astype(np.int8)}, "is_terminal"),
    ({"policy_version": np.zeros(2, np.int64)}, "policy_version"),
    ({"action": [0] * 12}, "action"),
    ({"action": lambda r: np.where(np.arange(12) == 5, -1, r["action"])}, "action"),
    # N is what most fields agree on: a short is_first is named, not the image after it
    ({"is_first": lambda r: r["is_first"][:-1]}, "is_first"),
    ({"is_last": lambda r: r["is_last"][:-2]}, "is_last"),
])
def test_validate_names_the_field(changes, field):
    with pytest.raises(RecordError, match=repr(field)):
        validate(_broken(**changes))


def test_validate_refuses_negative_actions_naming_the_index():
    rec = random_record()
    rec["action"][7] = -3
    with pytest.raises(RecordError, match=r"'action' has action -3 at index 7; actions are 0 "
                                          r"or more"):
        validate(rec)
    rec["action"][7] = 17
    assert validate(rec) == 5  # the upper bound is the shard's (ReplayShard(num_actions=))


def test_validate_refuses_non_string_field_names():
    # decode() keeps bytes keys; sorting them beside str keys raised a TypeError
    for key in (b"x", 3):
        rec = random_record()
        rec[key] = np.zeros(1)
        with pytest.raises(RecordError, match="non-string field name"):
            validate(rec)


def test_validate_semantic_errors():
    rec = random_record()
    rec["task_completed"][[2, 5], 1] = True
    with pytest.raises(RecordError, match="task_completed.*more than once"):
        validate(rec)
    rec = random_record()
    rec["task_reward"][3, 2] = np.nan
    with pytest.raises(RecordError, match="task_reward.*non-finite"):
        validate(rec)
    rec = random_record()
    rec["task_reward"][3, 2] = np.inf
    with pytest.raises(RecordError, match="non-finite"):
        validate(rec)
    for bad in (-1, 5):
        rec = random_record(k=5)
        rec["assigned"][4] = bad
        with pytest.raises(RecordError, match=rf"assigned.*{bad} out of range \[0, 5\)"):
            validate(rec)
    rec = random_record()
    rec["is_first"][3] = True
    with pytest.raises(RecordError, match="is_first"):
        validate(rec)
    rec = random_record()
    rec["is_last"][-1] = False
    with pytest.raises(RecordError, match="is_last"):
        validate(rec)
    rec = random_record()
    rec["is_terminal"][2] = True
    with pytest.raises(RecordError, match="is_terminal"):
        validate(rec)
    with pytest.raises(RecordError, match="dict"):
        validate([1, 2])


@pytest.mark.parametrize("field,value,match", [
    ("action", 3, r"'action' must be 0 at index 0 .*got 3"),
    ("task_reward", 0.5, r"'task_reward' must be all 0 at index 0"),
    ("task_completed", True, r"'task_completed' must be all False at index 0"),
])
def test_the_reset_entry_carries_no_action_reward_or_completion(field, value, match):
    rec = random_record()
    validate(rec)
    rec[field][(0,) if field == "action" else (0, 1)] = value
    with pytest.raises(RecordError, match=match):
        validate(rec)


def test_builder_errors():
    b = EpisodeBuilder()
    with pytest.raises(RuntimeError, match="reset"):
        b.finish()


@pytest.mark.parametrize("key", ["policy_version", "episode_key"])
def test_validate_refuses_an_optional_field_of_the_wrong_dtype(key):  # mutant D10
    rec = random_record(n=3, k=2)
    rec[key] = np.asarray(3, np.int64)
    validate(rec)
    rec[key] = np.asarray(3, np.int32)
    with pytest.raises(RecordError, match=key):
        validate(rec)


def test_decode_refuses_an_array_payload_with_extra_bytes():  # mutant D7
    good = encode({"x": np.arange(3, dtype=np.int16)})
    meta = msgpack.packb(["<i2", [3]])

    def framed(payload):  # magic and version of a real encoding, then a valid CRC
        body = msgpack.packb({"x": msgpack.ExtType(1, meta + payload)}, use_bin_type=True)
        return good[:5] + struct.pack("<I", zlib.crc32(body)) + body

    raw = np.arange(3, dtype=np.int16).tobytes()
    assert framed(raw) == good  # the hand-made framing is the codec's
    np.testing.assert_array_equal(decode(framed(raw))["x"], np.arange(3))
    data = framed(raw + b"\x00")
    with pytest.raises(RecordError, match="needs 6 bytes, has 7"):
        decode(data)


@pytest.mark.parametrize("body, match", [
    (msgpack.packb({"t": msgpack.Timestamp(5)}), r"record\['t'\]: a msgpack Timestamp"),
    (msgpack.packb({"a": {b"k": 1}}, use_bin_type=True), r"record\['a'\]: map key b'k'"),
    (msgpack.packb({"v": msgpack.ExtType(1, msgpack.packb(["|V12", [2]]) + bytes(24))}),
     r"\|V12 dtype"),
], ids=["timestamp", "bytes-key", "void-array"])
def test_decode_refuses_what_encode_never_writes(body, match):
    """msgpack read these back (a Timestamp object, bytes map keys, an opaque void array) and
    only validate or the checkpoint checks refused them later, with a stranger message."""
    data = encode({})[:5] + struct.pack("<I", zlib.crc32(body)) + body
    with pytest.raises(RecordError, match="corrupt record bytes: .*" + match):
        decode(data)


def _builder_obs(task, k=3):
    return {"image": np.full((4, 4, 3), task, np.uint8), "task": np.eye(k, dtype=np.float32)[task]}


def _builder_info(reward, completed):
    return {"task_rewards": np.asarray(reward, np.float32),
            "task_completed": np.asarray(completed, bool)}


def test_builder_entries_follow_dreamers_convention():  # mutants R1, R3, R4, R5, R7
    b = EpisodeBuilder()
    # a reset info with values (an env that reports them) must not leak into entry 0
    b.reset(_builder_obs(0), _builder_info([1, 0, 0], [True, False, False]))
    b.step(5, _builder_obs(0), _builder_info([0.5, 0, 0], [False, False, False]), False)
    # task 0 completed: the next task (2) is assigned from this entry on
    b.step(7, _builder_obs(2), _builder_info([1, 0, 0], [True, False, False]), False)
    b.step(3, _builder_obs(2), _builder_info([0, 0, -1], [False, False, False]), True)  # death
    rec = b.finish()
    assert validate(rec) == 3
    assert rec["action"].tolist() == [0, 5, 7, 3]
    assert rec["assigned"].tolist() == [0, 0, 2, 2]  # obs["task"] of the entry itself
    np.testing.assert_array_equal(rec["task_reward"],
                                  [[0, 0, 0], [0.5, 0, 0], [1, 0, 0], [0, 0, -1]])
    assert rec["task_completed"].tolist() == [[False] * 3, [False] * 3,
                                              [True, False, False], [False] * 3]
    assert rec["is_first"].tolist() == [True, False, False, False]
    assert rec["is_last"].tolist() == [False, False, False, True]
    assert rec["is_terminal"].tolist() == [False, False, False, True]
    assert rec["image"][:, 0, 0, 0].tolist() == [0, 0, 2, 2]


@pytest.mark.parametrize("task,match", [
    (np.zeros(3, np.float32), "0 nonzero entries"),  # recorded as task 0 before
    (np.array([0, 1, 1], np.float32), "2 nonzero entries"),  # as task 1
    (np.array([0, 0.5, 0], np.float32), "1 nonzero entries"),
    (np.eye(4, dtype=np.float32)[1], r"shape \(4,\)"),
])
def test_builder_refuses_a_task_that_is_not_one_hot(task, match):
    b = EpisodeBuilder()
    b.reset(_builder_obs(0))
    obs = {"image": np.zeros((4, 4, 3), np.uint8), "task": task}
    with pytest.raises(RecordError, match=r"obs\['task'\] must be a one-hot vector of the "
                                          r"episode's K=3 tasks.*" + match):
        b.step(1, obs, _builder_info([0, 0, 0], [False] * 3), False)
    fresh = EpisodeBuilder()
    with pytest.raises(RecordError, match="one-hot"):
        fresh.reset(obs if task.shape == (3,) else {**obs, "task": np.zeros(3)})
    with pytest.raises(RuntimeError, match="reset"):  # a refused reset begins no episode
        fresh.step(1, _builder_obs(0), _builder_info([0, 0, 0], [False] * 3), False)


@pytest.mark.parametrize("field", ["task_rewards", "task_completed"])
def test_builder_names_a_per_task_vector_of_the_wrong_length(field):
    # it failed at finish(), naming no field, with the whole episode lost
    b = EpisodeBuilder()
    b.reset(_builder_obs(0))
    info = _builder_info([0, 0, 0], [False] * 3)
    info[field] = info[field][:2]
    with pytest.raises(RecordError, match=rf"info\['{field}'\] must have shape \(3,\), one "
                                          r"entry per task, got \(2,\)"):
        b.step(1, _builder_obs(0), info, False)
    b.step(1, _builder_obs(0), _builder_info([0, 0, 0], [False] * 3), True)
    assert validate(b.finish()) == 3  # the episode goes on without the refused step


def test_builder_is_clear_after_finish():  # mutant R6
    b = EpisodeBuilder()
    b.reset(_builder_obs(0))
    b.step(1, _builder_obs(0), _builder_info([0, 0, 0], [False] * 3), False)
    assert len(b.finish()["action"]) == 2
    assert len(b) == 0
    with pytest.raises(RuntimeError, match="reset"):
        b.step(1, _builder_obs(0), _builder_info([0, 0, 0], [False] * 3), False)
    b.reset(_builder_obs(1))
    b.step(2, _builder_obs(1), _builder_info([0, 0, 0], [False] * 3), True)
    rec = b.finish()
    assert rec["action"].tolist() == [0, 2] and rec["is_first"].tolist() == [True, False]
