"""``python -m mtd.bench replay``: replay shard figures (issue 3, docs/replay.md).

Measures, on synthetic episodes that obey the env's rules (150-400 entries, 64x64x3 images,
K = 22, a few completions each, death or truncation):

* insert rate without persistence (steps/s) while the shard fills (fresh memory: page faults
  dominate) and once it is full (evicting), and with persistence (write + fsync per episode);
* memory of stored steps against the bytes of their arrays, as process RSS growth over the
  inserts and as tracemalloc-traced bytes of a smaller shard;
* the median time of a B x L relabeled batch for every named strategy under both window
  weightings (``replay.prioritize_ends`` false and true), interleaved repeat by repeat so that
  machine noise hits all alike, with each one's ratio to ``nr``;
* reload time of the persisted shard.

The process pins itself to one core (``--cores``) so the figures are single-core ones.
"""

from __future__ import annotations

import os
import shutil
import statistics
import tempfile
import time
import tracemalloc

import numpy as np

from mtd.bench.common import argparser, check_minimums, check_seed, machine
from mtd.records import REQUIRED, num_steps
from mtd.replay import STRATEGIES, ReplayShard

__all__ = ["main", "synthetic_episode"]


def synthetic_episode(rng: np.random.Generator, k: int = 22, image: int = 64,
                      lengths=(150, 400)) -> dict:
    """One record obeying the env's rules: reassignment on completion of the assigned task,
    off-assignment completions, death (terminal) or truncation."""
    n = int(rng.integers(lengths[0], lengths[1] + 1))
    completed = np.zeros((n, k), bool)
    assigned = np.empty(n, np.int16)
    done = np.zeros(k, bool)
    current = int(rng.integers(k))
    events = set(rng.choice(np.arange(1, n), size=int(rng.integers(0, 7)), replace=False).tolist())
    for s in range(n):
        if s in events and not done.all():
            open_tasks = np.flatnonzero(~done)
            task = current if rng.random() < 0.5 else int(rng.choice(open_tasks))
            completed[s, task] = done[task] = True
            if task == current and not done.all():
                open_tasks = np.flatnonzero(~done)
                current = int(open_tasks[rng.integers(open_tasks.size)])
        assigned[s] = current
    reward = completed.astype(np.float32)
    reward[1:] += np.where(np.maximum.accumulate(completed, 0)[:-1], 0.0,
                           0.1 * rng.choice([-1.0, 0.0, 1.0], size=(n - 1, 1))).astype(np.float32)
    reward[0] = 0.0
    flags = np.zeros(n, bool)
    record = {
        "image": np.frombuffer(rng.bytes(n * image * image * 3), np.uint8)
        .reshape(n, image, image, 3).copy(),
        "action": rng.integers(0, 17, n).astype(np.int64),
        "assigned": assigned,
        "task_reward": reward,
        "task_completed": completed,
        "is_first": flags.copy(),
        "is_last": flags.copy(),
        "is_terminal": flags.copy(),
    }
    record["action"][0] = 0
    record["is_first"][0] = record["is_last"][-1] = True
    record["is_terminal"][-1] = bool(rng.random() < 0.7)
    assert set(record) == set(REQUIRED)
    return record


def _trim() -> None:
    """Returns freed heap memory to the OS (glibc), so RSS growth counts new memory only."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


def _rss() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def _episodes(rng, steps, k, image):
    records, total = [], 0
    while total < steps:
        records.append(synthetic_episode(rng, k, image))
        total += num_steps(records[-1])  # env steps, as the shard counts them
    return records, total


def _array_bytes(records) -> int:
    return sum(arr.nbytes for rec in records for arr in rec.values())


def main(argv: list[str] | None = None) -> int:
    parser = argparser("replay", __doc__)
    parser.add_argument("--steps", type=int, default=100_000, help="steps held by the shard")
    parser.add_argument("--batch", type=int, default=16, help="windows per sampled batch (B)")
    parser.add_argument("--length", type=int, default=50, help="steps per window (L)")
    parser.add_argument("--tasks", type=int, default=22, help="K")
    parser.add_argument("--image", type=int, default=64, help="image side in pixels")
    parser.add_argument("--repeats", type=int, default=300, help="batches per strategy")
    parser.add_argument("--persist-steps", type=int, default=20_000,
                        help="steps written for the persistence figures (0 skips them)")
    parser.add_argument("--cores", type=int, default=1, help="pin to this many cores (0: no)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the synthetic episodes")
    args = parser.parse_args(argv)
    # quantiles need two batches per strategy
    check_minimums(parser, args, steps=1, batch=1, length=1, tasks=1, image=1, repeats=2,
                   persist_steps=0, cores=0)
    check_seed(parser, args.seed)
    if args.cores and hasattr(os, "sched_setaffinity"):
        allowed = sorted(os.sched_getaffinity(0))
        if args.cores > len(allowed):  # it pinned to all of them and said nothing
            parser.error(f"--cores {args.cores}: this process may use {len(allowed)} core(s); "
                         f"give 1 to {len(allowed)}, or 0 for no pinning")
        os.sched_setaffinity(0, set(allowed[-args.cores:]))
    print(f"machine: {machine()}")
    print(f"cores used: {len(os.sched_getaffinity(0)) if hasattr(os, 'sched_getaffinity') else '?'}"
          f"  (load average {os.getloadavg()[0]:.2f})")
    rng = np.random.default_rng(args.seed)
    records, total = _episodes(rng, args.steps, args.tasks, args.image)
    lengths = [num_steps(r) for r in records]
    print(f"episodes: {len(records)}, {total} steps (mean length {np.mean(lengths):.0f}), "
          f"K={args.tasks}, images {args.image}x{args.image}x3")

    # -- insert without persistence, memory as RSS growth ------------------------------------
    shard = ReplayShard(total, seed=args.seed)
    _trim()
    rss0 = _rss()
    t0 = time.perf_counter()
    for rec in records:
        shard.add(rec)
    insert_s = time.perf_counter() - t0
    rss_delta = _rss() - rss0
    array_bytes = _array_bytes(records)
    print(f"insert (no persistence): {total / insert_s:,.0f} steps/s "
          f"({len(records) / insert_s:,.0f} episodes/s)")
    print(f"memory: stored arrays {array_bytes / 2**20:,.1f} MiB; RSS growth "
          f"{rss_delta / 2**20:,.1f} MiB -> ratio {rss_delta / array_bytes:.4f}")
    sub = records[: max(1, len(records) // 5)]
    tracemalloc.start()
    base = tracemalloc.get_traced_memory()[0]
    small = ReplayShard(total, seed=args.seed)
    for rec in sub:
        small.add(rec)
    traced = tracemalloc.get_traced_memory()[0] - base
    tracemalloc.stop()
    del small
    print(f"memory (tracemalloc, {len(sub)} episodes): traced {traced / 2**20:,.1f} MiB for "
          f"{_array_bytes(sub) / 2**20:,.1f} MiB of arrays -> ratio "
          f"{traced / _array_bytes(sub):.4f}")
    t0 = time.perf_counter()
    for rec in sub:  # the shard is full: every insert now evicts, and memory is reused
        shard.add(rec)
    steady_s = time.perf_counter() - t0
    sub_steps = sum(num_steps(r) for r in sub)
    print(f"insert into a full shard (evicting, {len(sub)} episodes): "
          f"{sub_steps / steady_s:,.0f} steps/s")
    persist_records = records[: max(1, int(len(records) * args.persist_steps / total))] \
        if args.persist_steps else []
    del records

    # -- sampling, strategies interleaved -----------------------------------------------------
    b, length = args.batch, args.length
    # every strategy under both window weightings (replay.prioritize_ends false / true)
    modes = [(name, False) for name in STRATEGIES] + [(name, True) for name in STRATEGIES]
    for name, ends in modes:  # warm-up
        for _ in range(5):
            shard.sample(b, length, name, prioritize_ends=ends)
    times = {mode: [] for mode in modes}
    for rep in range(args.repeats):
        order = modes[rep % len(modes):] + modes[: rep % len(modes)]
        for name, ends in order:
            t0 = time.perf_counter()
            shard.sample(b, length, name, prioritize_ends=ends)
            times[name, ends].append(time.perf_counter() - t0)
    src = np.frombuffer(rng.bytes(b * length * args.image ** 2 * 3), np.uint8).reshape(
        b, length, args.image, args.image, 3)
    copy_times = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        out = np.empty_like(src)
        for row in range(b):
            out[row] = src[row]
        copy_times.append(time.perf_counter() - t0)
    nr = statistics.median(times["nr", False])
    print(f"sample {b} x {length} from {shard.num_steps} steps, median of {args.repeats} "
          f"(ratio to nr without +ends, measured in the same run; +ends: "
          f"replay.prioritize_ends, the default):")
    for name, ends in modes:
        med = statistics.median(times[name, ends])
        q1, _, q3 = statistics.quantiles(times[name, ends], n=4)
        label = name + ("+ends" if ends else "")
        print(f"  {label:8s} {med * 1e3:7.3f} ms  (IQR {q1 * 1e3:.3f}-{q3 * 1e3:.3f})  "
              f"x{med / nr:.3f}")
    shard.reset_stats()
    for name, ends in modes:
        shard.sample(256, length, name, prioritize_ends=ends)
    print(f"  image copy floor (B x L images into a fresh array): "
          f"{statistics.median(copy_times) * 1e3:.3f} ms")
    st = shard.stats()
    print(f"  redraws in {len(modes)} batches of 256 windows (each strategy and weighting "
          f"once): {st['redraws']}; fallbacks: {st['fallbacks']}")
    del shard

    # -- persistence ---------------------------------------------------------------------------
    if persist_records:
        directory = tempfile.mkdtemp(prefix="mtd-bench-replay-")
        try:
            steps = sum(num_steps(r) for r in persist_records)
            disk = ReplayShard(steps, directory=directory)
            t0 = time.perf_counter()
            for rec in persist_records:
                disk.add(rec)
            write_s = time.perf_counter() - t0
            del disk
            t0 = time.perf_counter()
            again = ReplayShard(steps, directory=directory)
            load_s = time.perf_counter() - t0
            assert again.num_steps == steps
            print(f"insert with persistence ({directory.split('/')[1]}, fsync per episode): "
                  f"{steps / write_s:,.0f} steps/s; reload {steps / load_s:,.0f} steps/s "
                  f"({len(persist_records)} episodes, {steps} steps)")
        finally:
            shutil.rmtree(directory, ignore_errors=True)
    return 0
