"""``python -m mtd.bench system``: the distributed runtime's throughput on this machine.

Prints, each in the same run as its baseline:

1. **Prefill fleet speed**: aggregate env steps/s of ``--actors`` env actors (random policy,
   episodes streamed into persisted replay shards) on an embedded Ray, against the sum over the
   same number of processes of plain ``crafter.Env`` speed measured right before and right
   after it (the fleet against their mean; target >= 80 %).
2. **Acting speed per env actor core**: env steps/s of an env actor's collector (its envs
   batched through one policy call per step, one torch thread; ``Collector.step`` in this
   process, one sample: the actor's coordinator round trips and episode sends are in the run
   of 3, not here) at the laptop and paper model sizes, with the env-only speed of the same
   loop beside it (target at paper size: >= 400 steps/s).
3. **A short real run** (``--run-config``, default ``test``): learner updates/s, the fraction of
   its time the learner waited on data (from its first ``acquire_updates``, the prefill's wait
   included: an upper bound on the wait after it), the achieved train ratio against the
   target, and the mean policy lag of its episodes (how many updates old the weights an
   episode was collected with were when it finished; ``summary.json``'s ``policy_lag_mean``,
   over episodes collected with learned weights: none in a run too short to have any).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from mtd.bench.common import (argparser, check_budget, check_minimums, config as bench_config,
                               machine)

PARTS = ("fleet", "act", "run")  # what --skip may name, in the order they run


def _plain_crafter_steps(seconds: float, seed: int, queue) -> None:
    import crafter

    env = crafter.Env(seed=seed)
    env.reset()
    rng = np.random.default_rng(seed)
    steps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        _, _, done, _ = env.step(int(rng.integers(17)))
        steps += 1
        if done:
            env.reset()
    queue.put(steps / (time.perf_counter() - t0))


def plain_fleet(processes: int, seconds: float) -> float:
    """Sum of plain crafter.Env steps/s (resets included) over ``processes`` processes."""
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    procs = [ctx.Process(target=_plain_crafter_steps, args=(seconds, i, queue))
             for i in range(processes)]
    for p in procs:
        p.start()
    rates = [queue.get() for _ in procs]
    for p in procs:
        p.join()
    return float(sum(rates))


def prefill_fleet(actors: int, envs_per_actor: int, seconds: float) -> float:
    """Aggregate env steps/s of ``actors`` env actors during prefill (random actions)."""
    import ray

    from mtd.config import config_to_dict, load_config
    from mtd.loop import env_spec
    from mtd.runtime.actors import EnvActor, ShardActor
    from mtd.runtime.coordinator import Coordinator

    cfg = load_config("laptop", [f"run.envs_per_actor={envs_per_actor}"])
    spec = env_spec(cfg)
    with tempfile.TemporaryDirectory() as tmp:
        ray.init(address="local", num_cpus=actors, include_dashboard=False,
                 log_to_driver=False)
        try:
            big = 10**12
            coord = ray.remote(num_cpus=0)(Coordinator).remote(5, big, big, 0.05)
            shard = ray.remote(num_cpus=0)(ShardActor).remote(
                10**7, str(Path(tmp) / "shard"), "cpa", 0)
            cls = ray.remote(num_cpus=1)(EnvActor)
            fleet = [cls.remote(i, config_to_dict(cfg), spec, coord, [shard], 0)
                     for i in range(actors)]
            ray.get([a.info.remote() for a in fleet])  # all started
            refs = [a.run.remote() for a in fleet]
            time.sleep(min(5.0, seconds / 3))  # warm-up: numba compile, first resets
            s0, t0 = ray.get(coord.status.remote())["env_steps"], time.perf_counter()
            time.sleep(seconds)
            s1, t1 = ray.get(coord.status.remote())["env_steps"], time.perf_counter()
            ray.get(coord.stop.remote())
            ray.get(refs)
        finally:
            ray.shutdown()
    return (s1 - s0) / (t1 - t0)


def acting_speed(preset: str, envs: int, steps: int) -> tuple[float, float]:
    """(env steps/s with the policy, env steps/s with random actions) of one actor loop."""
    import torch

    from mtd.config import load_config
    from mtd.envs import make_env
    from mtd.loop import Collector, env_spec
    from mtd.model import Policy

    torch.set_num_threads(1)
    cfg = load_config(preset)
    spec = env_spec(cfg)
    policy = Policy(cfg, spec["num_tasks"], spec["num_actions"], spec["image_shape"])
    rates = []
    for use_policy in (True, False):
        col = Collector([make_env(cfg.env, seed=100 + i) for i in range(envs)], seed=0)
        for _ in range(10):  # warm-up: oneDNN generates its bf16 kernels on first use
            col.step(policy if use_policy else None)
        t0, start = time.perf_counter(), col.steps
        while col.steps - start < steps:
            col.step(policy if use_policy else None)
        rates.append((col.steps - start) / (time.perf_counter() - t0))
    return rates[0], rates[1]


def short_run(preset: str, steps: int, overrides: list[str]) -> dict:
    import ray

    from mtd.config import load_config
    from mtd.loop import env_spec
    from mtd.runtime.driver import run_training

    cfg = load_config(preset, overrides)
    with tempfile.TemporaryDirectory() as tmp:
        need = cfg.run.num_env_actors + cfg.run.learner_cpus
        ray.init(address="local", num_cpus=need, include_dashboard=False, log_to_driver=False)
        try:
            return run_training(cfg, preset, "cpa", steps, 0, Path(tmp) / "run", env_spec(cfg),
                                progress=False, log=lambda *a: None)
        finally:
            ray.shutdown()


def main(argv: list[str] | None = None) -> int:
    p = argparser("system", __doc__)
    p.add_argument("--actors", type=int, default=os.cpu_count() or 1,
                   help="env actors of the prefill fleet (and plain crafter processes)")
    p.add_argument("--envs", type=int, default=8, help="envs per actor")
    p.add_argument("--seconds", type=float, default=20.0, help="seconds each fleet steps")
    p.add_argument("--act-steps", type=int, default=800, help="env steps of each acting run")
    p.add_argument("--act-envs", default="8,16", help="comma list: envs per acting actor")
    p.add_argument("--run-config", default="test", help="preset of the short run")
    p.add_argument("--run-steps", type=int, default=4000, help="env steps of the short run")
    p.add_argument("--skip", default="", help="comma list of parts to skip: " + ",".join(PARTS))
    args = p.parse_args(argv)
    check_minimums(p, args, actors=1, envs=1, act_steps=1, run_steps=1)
    if not args.seconds > 0:  # the fleets' rates divide by it
        p.error(f"--seconds must be positive, got {args.seconds}")
    skip = set(filter(None, (part.strip() for part in args.skip.split(","))))
    if skip - set(PARTS):
        p.error(f"--skip: unknown part {sorted(skip - set(PARTS))[0]!r}; the parts are "
                f"{', '.join(PARTS)}")
    try:
        act_envs = [int(n) for n in args.act_envs.split(",")]
    except ValueError:
        act_envs = []
    if not act_envs or min(act_envs) < 1:
        p.error(f"--act-envs {args.act_envs!r}: give a comma list of env counts of at least 1")
    if "run" not in skip:
        # an unknown preset or a budget it cannot train on, before the other parts run
        check_budget(p, args.run_steps, bench_config(p, args.run_config), "--run-steps")
    print(f"machine: {machine()}")
    if "fleet" not in skip:
        # the baseline right before and right after the fleet: on a shared machine the
        # load drifts within a minute, so the fleet is compared with the mean of the two
        before = plain_fleet(args.actors, args.seconds)
        fleet = prefill_fleet(args.actors, args.envs, args.seconds)
        after = plain_fleet(args.actors, args.seconds)
        plain = (before + after) / 2
        print(f"prefill: {args.actors} env actors x {args.envs} envs {fleet:.0f} steps/s; plain "
              f"crafter.Env x {args.actors} processes {before:.0f} before, {after:.0f} after; "
              f"{100 * fleet / plain:.0f} % of their mean (target >= 80 %)", flush=True)
    if "act" not in skip:
        for preset in ("laptop", "paper"):
            for envs in act_envs:
                with_policy, env_only = acting_speed(preset, envs, args.act_steps)
                print(f"acting ({preset} size, {envs} envs, 1 thread): {with_policy:.0f} "
                      f"steps/s with the policy, {env_only:.0f} steps/s env only"
                      + (" (target >= 400)" if preset == "paper" else ""), flush=True)
    if "run" not in skip:
        s = short_run(args.run_config, args.run_steps, [])
        lag = s.get("policy_lag_mean")  # None: no episode was collected with learned weights
        lag_text = ("no episode with learned weights" if lag is None
                    else f"{lag:.1f} updates")
        print(f"run ({args.run_config}, {s['env_steps']} env steps): {s['updates']} updates, "
              f"{s['learner_updates_per_s']:.2f} updates/s while training, learner waited "
              f"{100 * s['learner_wait_fraction']:.1f} % of its time, train ratio "
              f"{s['train_ratio_achieved']:.4f} (target {s['train_ratio_target']:.4f}), "
              f"episodes' policy lag {lag_text}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
