"""``python -m mtd.bench training --config paper --device cuda``: a short real training run.

The Ray-free loop (:func:`mtd.loop.train`) on the config's env with the config's model, as a
researcher's run would go, only short: ``--prefill`` random-policy env steps (default: the
config's ``replay.prefill``), then ``--updates`` learner updates, one per ``run.train_every``
env steps, acting with the agent's policy in between, relabeling with ``--strategy``. Prints

* the seconds spent setting up (the env spec, the envs, the replay shard and the first
  resets), then the prefill's env steps per second (random
  policy, the env alone: from the loop's start to the policy's first action; env
  construction is not in it, nor the wait for a first finished episode that the first update
  may need);
* the training phase: updates, env steps and their rates end to end (env, acting, replay
  sampling and the learner together);
* the learner's ``train_step`` timed inside the loop (CUDA synchronised after each): the cold
  first update apart, then the median and mean seconds of the others and the updates per
  second they make, on real replayed batches;
* the world-model loss and the task head's accuracy over the first and last ``--window``
  updates (a run that learns lowers the one and raises the other);

and with ``--json PATH`` writes the same figures as JSON. This is the "short real training
run" of the GPU check (``cluster/gpu-check.sh``); it runs on CPU too.
"""

from __future__ import annotations

import json
import statistics
import time
from pathlib import Path

from mtd.bench.common import (check_device, check_minimums, check_seed, config as bench_config,
                              machine, parser as bench_parser)


def _timed(agent, times: list[float]):
    """Wraps ``agent.train_step`` so that each call's wall time (CUDA synchronised) is kept."""
    step = agent.train_step

    def train_step(batch):
        import torch

        t0 = time.perf_counter()
        out = step(batch)
        if agent.device.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
        return out

    agent.train_step = train_step


def _mark_acting(agent, marks: dict[str, float]):
    """Wraps ``agent.policy`` so that ``marks["acting"]`` holds the time of its first call: the
    loop acts with the policy from the first step after the prefill, so that is where the
    random-policy prefill ends (the first update can come later: it waits for a finished
    episode in replay)."""
    policy = agent.policy

    def first_call(*args, **kwargs):
        marks.setdefault("acting", time.perf_counter())
        return policy(*args, **kwargs)

    agent.policy = first_call


def _mean(rows: list[dict], key: str) -> float | None:
    vals = [r[key] for r in rows if key in r]
    return statistics.fmean(vals) if vals else None


def main(argv: list[str] | None = None) -> int:
    p = bench_parser("training", __doc__)
    p.add_argument("--device", default=None, help="cpu / cuda (default: run.device)")
    p.add_argument("--strategy", default="cpa", help="relabel strategy (default: cpa)")
    p.add_argument("--prefill", type=int, default=None,
                   help="random-policy env steps first (default: replay.prefill)")
    p.add_argument("--updates", type=int, default=200, help="learner updates after the prefill")
    p.add_argument("--window", type=int, default=20, help="updates averaged for first/last loss")
    p.add_argument("--seed", type=int, default=0, help="seed of the envs and the agent")
    p.add_argument("--json", default=None, metavar="PATH", help="also write the figures here")
    args = p.parse_args(argv)
    check_minimums(p, args, updates=1, window=1, prefill=1)
    check_seed(p, args.seed)
    if args.json and not Path(args.json).resolve().parent.is_dir():  # before the run, not after
        p.error(f"--json {args.json!r}: its folder does not exist")
    from mtd.replay import training_strategy

    try:  # before the model is built
        training_strategy(args.strategy)
    except ValueError as exc:
        p.error(f"--strategy: {' '.join(str(exc).split())}")
    check_device(p, args.device)
    overrides = list(args.set)
    if args.device:
        overrides.append(f"run.device={args.device}")
    if args.prefill is not None:
        overrides.append(f"replay.prefill={args.prefill}")
    cfg = bench_config(p, args.config, overrides)

    from mtd.loop import _make_agent, env_spec, train  # torch and the envs load here

    spec = env_spec(cfg)
    agent = _make_agent(cfg, spec, args.seed)
    times: list[float] = []
    _timed(agent, times)
    marks: dict[str, float] = {}
    _mark_acting(agent, marks)
    rows: list[dict] = []
    t0 = time.perf_counter()

    def on_update(n: int, m: dict) -> None:
        rows.append(m)

    every, n = cfg.run.train_every, cfg.run.envs_per_actor
    prefill = -(-cfg.replay.prefill // n) * n  # the loop steps its n envs together: rounds up
    steps = prefill + args.updates * every
    _, result = train(cfg, args.strategy, steps, seed=args.seed, agent=agent,
                      on_update=on_update)
    total = time.perf_counter() - t0
    if not result.updates:
        print(f"error: no learner update ran in {result.env_steps} env steps: no episode had "
              f"finished by then (updates wait for one in replay); raise --prefill above the "
              f"env's episode length times run.envs_per_actor ({cfg.run.envs_per_actor})")
        return 1
    t_setup = total - result.seconds  # building the envs, replay and collector in train()
    # the prefill ends where the policy first acts (the whole run when it never did)
    t_prefill = marks.get("acting", t0 + total) - t0 - t_setup
    t_train = total - t_setup - t_prefill
    window = min(args.window, len(rows))
    warm = times[1:] or times
    figures = {
        "machine": machine(), "config": args.config, "env": cfg.env.kind,
        "device": str(agent.device), "precision": agent.precision.name,
        "strategy": args.strategy, "batch": cfg.replay.batch, "length": cfg.replay.length,
        "train_every": every, "prefill_steps": prefill, "setup_seconds": t_setup,
        "prefill_seconds": t_prefill,
        "env_steps": result.env_steps, "updates": result.updates, "seconds": total,
        "train_seconds": t_train,
        "train_env_steps_per_s": (result.env_steps - prefill) / t_train,
        "train_updates_per_s": result.updates / t_train,
        # the first update is cold (kernel compilation, first allocations): apart
        "train_step_first_s": times[0],
        "train_step_median_s": statistics.median(warm),
        "train_step_mean_s": statistics.fmean(warm),
        "episodes": len(result.episodes),
        "model_loss_first": _mean(rows[:window], "model_loss"),
        "model_loss_last": _mean(rows[-window:], "model_loss"),
        "task_accuracy_first": _mean(rows[:window], "task_accuracy"),
        "task_accuracy_last": _mean(rows[-window:], "task_accuracy"),
    }
    f = figures
    print(f"machine: {f['machine']}")
    print(f"config {args.config} on {f['env']}: device {f['device']}, precision "
          f"{f['precision']}, batch {f['batch']} x {f['length']}, train_every {every}, "
          f"strategy {args.strategy}")
    print(f"set-up: {cfg.run.envs_per_actor} envs, replay and first resets in {t_setup:.1f} s; "
          f"prefill: {prefill} "
          f"env steps in {t_prefill:.1f} s ({prefill / max(t_prefill, 1e-9):.0f} env steps/s, "
          f"random policy)")
    print(f"training: {result.updates} updates, {result.env_steps - prefill} env steps in "
          f"{t_train:.1f} s ({f['train_updates_per_s']:.2f} updates/s, "
          f"{f['train_env_steps_per_s']:.1f} env steps/s end to end)")
    if len(times) < 2:  # its median and mean are the cold update's
        print(f"learner train_step in the loop: one cold update of "
              f"{f['train_step_first_s']:.3f} s (give --updates 2 or more for a warm figure)")
    else:
        print(f"learner train_step in the loop: median {f['train_step_median_s']:.3f} s, mean "
              f"{f['train_step_mean_s']:.3f} s ({1 / f['train_step_median_s']:.2f} updates/s by "
              f"the median), after a cold first update of {f['train_step_first_s']:.3f} s")
    for key, name in (("model_loss", "world-model loss"), ("task_accuracy", "task accuracy")):
        first, last = f[f"{key}_first"], f[f"{key}_last"]
        if first is not None:
            print(f"{name}: first {window} updates {first:.4f}, last {window} updates {last:.4f}")
    print(f"episodes finished: {f['episodes']}; {total:.1f} s in all")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(figures, fh, indent=1)
    return 0
