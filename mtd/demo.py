"""``python -m mtd.demo``: play Multi-Task Crafter with a random policy, print per-task results.

A quick check that the environment works on this machine, and the random-policy floor that a
learned agent has to clear (design section 10).
"""

from __future__ import annotations

import sys
import time

import numpy as np

from mtd import metrics
from mtd.cli import OneLineParser
from mtd.envs import MultiTaskCrafter
from mtd.records import EpisodeBuilder
from mtd.tasks import TASKS


def run_random(episodes: int, seed: int, length: int = 10000):
    """Random-policy episodes; returns their records' :func:`metrics.episode_summary` dicts."""
    env = MultiTaskCrafter(seed=seed, length=length)
    rng = np.random.default_rng(seed)
    builder = EpisodeBuilder()
    summaries = []
    for _ in range(episodes):
        obs, info = env.reset()
        builder.reset(obs, info)
        done = False
        while not done:
            action = int(rng.integers(env.action_space.n))
            obs, _, terminated, truncated, info = env.step(action)
            builder.step(action, obs, info, terminated)
            done = terminated or truncated
        summaries.append(metrics.episode_summary(builder.finish()))
    return summaries


def print_table(result: dict, names=TASKS, file=sys.stdout) -> None:
    """Per-task Overall and Assigned success rates (and, when known, how often each task was
    assigned) and the two Crafter scores; ``result`` as :func:`mtd.metrics.scores` returns."""
    counts = result.get("assigned_counts")
    head = f"{'task':<20} {'overall %':>10} {'assigned %':>11}"
    print(head + (f" {'episodes assigned':>18}" if counts is not None else ""), file=file)
    for j, name in enumerate(names):
        row = f"{name:<20} {result['overall_rates'][j]:>10.1f} {result['assigned_rates'][j]:>11.1f}"
        print(row + (f" {int(counts[j]):>18d}" if counts is not None else ""), file=file)
    print(f"Overall score {result['overall_score']:.2f}   Assigned score "
          f"{result['assigned_score']:.2f}   over {result['episodes']} episodes", file=file)


def main(argv: list[str] | None = None) -> int:
    parser = OneLineParser(prog="python -m mtd.demo", description=__doc__)
    parser.add_argument("--episodes", type=int, default=20,
                        help="random-policy episodes to play (default 20)")
    parser.add_argument("--seed", type=int, default=0,
                        help="seed of the first episode's world and of the actions (default 0)")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error(f"--episodes must be at least 1, got {args.episodes}")
    if not 0 <= args.seed < 2**32:  # numpy's seeds, as mtd.launch
        parser.error(f"--seed must be an integer in [0, 2**32), got {args.seed}")
    t0 = time.perf_counter()
    summaries = run_random(args.episodes, args.seed)
    steps = sum(s["length"] for s in summaries)
    print(f"random policy: {args.episodes} episodes, {steps} steps in "
          f"{time.perf_counter() - t0:.1f} s")
    print_table(metrics.scores(summaries))
    return 0


if __name__ == "__main__":
    sys.exit(main())
