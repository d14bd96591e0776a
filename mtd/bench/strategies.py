"""``python -m mtd.bench strategies``: relabel strategies compared in CPU minutes.

Trains MT-Dreamer with the Ray-free loop (:func:`mtd.loop.train`) on the tiny multi-task grid
world (:class:`mtd.envs.TinyMultiTask`) for each strategy and seed at a fixed env-step budget,
then scores the training episodes and a set of evaluation episodes (sampled policy, fixed
evaluation seeds) with :mod:`mtd.metrics`, and prints Overall and Assigned scores with their
spread over seeds. Whether the paper's ordering shows up here is a finding, not a target.

Every run and the random policy are evaluated on the same worlds, env seeds ``EVAL_SEED`` to
``EVAL_SEED + eval_episodes - 1``, apart from the training worlds (:func:`mtd.loop.train`
seeds its envs ``seed * 1000 + i``), so the strategies are compared on paired episodes.
"""

from __future__ import annotations

import statistics
import sys
import time

import numpy as np

from mtd.bench.common import (argparser, check_budget, check_minimums, config as bench_config,
                               machine)

EVAL_SEED = 1_000_000_000  # until the twenty-first session 10_000 + seed: seed s and s + 1
# shared all but one evaluation world, the random policy had seed 0's, and seed 10's training
# envs (10_000-10_003) were seed 0's evaluation worlds


def run_one(strategy: str, seed: int, steps: int, overrides: list[str], eval_episodes: int):
    from mtd.config import load_config
    from mtd.loop import evaluate, train

    cfg = load_config("tiny", overrides)
    agent, result = train(cfg, strategy, steps, seed=seed)
    ev = evaluate(cfg, agent.policy, eval_episodes, seed=EVAL_SEED)
    return result.scores(), ev, result


def _fmt(values):
    mean = statistics.fmean(values)
    std = statistics.stdev(values) if len(values) > 1 else 0.0
    return f"{mean:6.2f} ± {std:5.2f}"


def main(argv: list[str] | None = None) -> int:
    p = argparser("strategies", __doc__)
    p.add_argument("--strategies", default="nr,fc,cpa,ac",
                   help="comma list of strategies (names or custom sets, e.g. PaFc+NaFc)")
    p.add_argument("--seeds", type=int, default=3, help="seeds per strategy")
    p.add_argument("--steps", type=int, default=2500, help="env steps per run")
    p.add_argument("--eval-episodes", type=int, default=200,
                   help="evaluation episodes per run (and of the random policy)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="overrides of configs/tiny.yaml (repeatable)")
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads (1: the tiny model runs fastest on one)")
    args = p.parse_args(argv)
    check_minimums(p, args, seeds=1, steps=1, eval_episodes=1, threads=1)
    from mtd.loop import evaluate
    from mtd.replay import training_strategy

    strategies = [s.strip() for s in args.strategies.split(",") if s.strip()]
    if not strategies:
        p.error(f"--strategies {args.strategies!r} names no strategy")
    for s in strategies:
        try:
            training_strategy(s)
        except ValueError as exc:
            p.error(f"--strategies: {' '.join(str(exc).split())}")
    cfg = bench_config(p, "tiny", args.set)
    check_budget(p, args.steps, cfg)
    import torch

    torch.set_num_threads(args.threads)
    print(f"machine: {machine()}")
    print(f"tiny multi-task grid world, configs/tiny.yaml, {args.steps} env steps per run, "
          f"{args.seeds} seeds, {args.eval_episodes} evaluation episodes per run")
    rand = evaluate(cfg, None, args.eval_episodes, seed=EVAL_SEED)
    print(f"random policy: Overall {rand['overall_score']:.2f}, Assigned "
          f"{rand['assigned_score']:.2f}, mean assigned success "
          f"{np.mean(rand['assigned_rates']):.1f} %")
    rows = []
    for strategy in strategies:
        res = {"train_o": [], "train_a": [], "eval_o": [], "eval_a": [], "eval_mean": []}
        t0 = time.perf_counter()
        for seed in range(args.seeds):
            tr, ev, _ = run_one(strategy, seed, args.steps, args.set, args.eval_episodes)
            res["train_o"].append(tr["overall_score"])
            res["train_a"].append(tr["assigned_score"])
            res["eval_o"].append(ev["overall_score"])
            res["eval_a"].append(ev["assigned_score"])
            res["eval_mean"].append(float(np.mean(ev["assigned_rates"])))
            print(f"  {strategy} seed {seed}: train Overall {tr['overall_score']:.2f} Assigned "
                  f"{tr['assigned_score']:.2f}; eval Overall {ev['overall_score']:.2f} "
                  f"Assigned {ev['assigned_score']:.2f}", flush=True)
        rows.append((strategy, res, time.perf_counter() - t0))
    print(f"\n{'strategy':<10} {'train Overall':>16} {'train Assigned':>16} {'eval Overall':>16} "
          f"{'eval Assigned':>16} {'eval assigned %':>16} {'minutes':>8}")
    for strategy, res, secs in rows:
        print(f"{strategy:<10} {_fmt(res['train_o']):>16} {_fmt(res['train_a']):>16} "
              f"{_fmt(res['eval_o']):>16} {_fmt(res['eval_a']):>16} "
              f"{_fmt(res['eval_mean']):>16} {secs / 60:8.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
