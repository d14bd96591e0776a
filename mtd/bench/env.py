"""``python -m mtd.bench env``: Multi-Task Crafter step and reset cost against plain Crafter.

Prints steps/s of ``MultiTaskCrafter.step`` and of plain ``crafter.Env.step`` on the same
action stream in the same run (interleaved blocks, resets not timed), the wrapper's overhead,
and the reset cost: with the compiled world generation (:mod:`mtd.envs.worldgen`), with
Crafter's own generator (its opensimplex noise compiled by numba) in the same process, and in
a subprocess with numba disabled (``NUMBA_DISABLE_JIT=1``, where both fall back to Crafter's
generator in pure Python). Targets: overhead <= 5 %, numba reset >= 4x cheaper.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import time

import crafter
import numpy as np

from mtd.bench.common import argparser, check_minimums, check_seed, machine
from mtd.envs import MultiTaskCrafter


class _Stepper:
    """Steps one env on an action stream, timing only the step calls."""

    def __init__(self, env, multitask: bool):
        self.env, self.multitask, self.seconds, self.steps = env, multitask, 0.0, 0
        self._reset()

    def _reset(self):
        self.env.reset()

    def run(self, actions):
        step = self.env.step
        for a in actions:
            t0 = time.perf_counter()
            out = step(a)
            self.seconds += time.perf_counter() - t0
            self.steps += 1
            done = (out[2] or out[3]) if self.multitask else out[2]
            if done:
                self._reset()


def step_speed(steps: int, block: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    actions = rng.integers(0, 17, steps).tolist()
    plain = _Stepper(crafter.Env(seed=seed), multitask=False)
    multi = _Stepper(MultiTaskCrafter(seed=seed), multitask=True)
    for i in range(0, steps, block):  # interleave so both see the same machine load
        chunk = actions[i:i + block]
        plain.run(chunk)
        multi.run(chunk)
    return {"plain_steps_per_s": plain.steps / plain.seconds,
            "multitask_steps_per_s": multi.steps / multi.seconds,
            "overhead_percent": 100.0 * (multi.seconds / multi.steps) /
            (plain.seconds / plain.steps) - 100.0}


def reset_seconds(resets: int, fast_worldgen: bool = True) -> float:
    """Median MultiTaskCrafter reset time in this process (after one warm-up reset)."""
    env = MultiTaskCrafter(seed=0, fast_worldgen=fast_worldgen)
    env.reset()
    times = []
    for _ in range(resets):
        t0 = time.perf_counter()
        env.reset()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def reset_seconds_subprocess(resets: int, disable_numba: bool) -> float:
    env = dict(os.environ)
    if disable_numba:
        env["NUMBA_DISABLE_JIT"] = "1"
    code = f"import json, mtd.bench.env as b; print(json.dumps(b.reset_seconds({resets})))"
    out = subprocess.run([sys.executable, "-c", code], env=env, check=True,
                         capture_output=True, text=True).stdout
    return float(json.loads(out.strip().splitlines()[-1]))


def main(argv: list[str] | None = None) -> int:
    parser = argparser("env", __doc__)
    parser.add_argument("--steps", type=int, default=20000,
                        help="env steps timed for each of the plain and wrapped env")
    parser.add_argument("--block", type=int, default=500,
                        help="steps per timed block (plain and wrapped envs alternate)")
    parser.add_argument("--resets", type=int, default=10, help="resets timed (median)")
    parser.add_argument("--seed", type=int, default=0, help="the envs' seed")
    args = parser.parse_args(argv)
    check_minimums(parser, args, steps=1, block=1, resets=1)
    check_seed(parser, args.seed)
    print(f"machine: {machine()}")
    s = step_speed(args.steps, args.block, args.seed)
    print(f"step: plain crafter.Env {s['plain_steps_per_s']:.0f} steps/s, MultiTaskCrafter "
          f"{s['multitask_steps_per_s']:.0f} steps/s, wrapper overhead "
          f"{s['overhead_percent']:+.1f} % (target <= 5 %)")
    fast = reset_seconds(args.resets)
    crafters = reset_seconds(args.resets, fast_worldgen=False)
    print(f"reset: compiled world generation {1000 * fast:.1f} ms, Crafter's generator "
          f"{1000 * crafters:.1f} ms, {crafters / fast:.1f}x cheaper (same worlds)")
    without = reset_seconds_subprocess(max(3, args.resets // 3), disable_numba=True)
    print(f"reset: without numba {1000 * without:.0f} ms, {without / fast:.0f}x the compiled "
          f"reset (target >= 4x)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
