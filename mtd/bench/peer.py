"""``python -m mtd.bench peer --config paper``: our learner update against sheeprl's, same run.

Issue 4 asks for a full update at least 2x faster than the best public PyTorch peer, sheeprl
0.8.4's own DreamerV2 ``train`` update at the same Crafter size, and gave that peer's time on
one development machine (8 s fp32, 6.5 s ``bf16-mixed``, an Intel Xeon with AMX). Our machines
differ from session to session, so this benchmark times the peer on the machine at hand, in
the same process as our update and interleaved with it, as ``learner`` does for our two
precisions:

* **sheeprl** (``sheeprl.algos.dreamer_v2.dreamer_v2.train``, the function its training loop
  calls once per gradient step), built by its own ``build_agent`` and optimisers from its
  Crafter experiment (``exp=dreamer_v2_crafter``) at the sizes of our ``--config``: batch x
  length, deterministic and hidden sizes, stochastic latents x classes, CNN depth, MLP layers x
  units, horizon, discount and lambda, LayerNorm; image only (``mlp_keys.encoder=[]``: the
  Crafter experiment also encodes the reward, our model does not), under each of
  ``--precisions`` (Lightning Fabric's names: ``32-true`` and ``bf16-mixed``, the two the
  issue names; ``bf16-true`` is left out, see :data:`PRECISIONS`), with
  ``algo.compile.enabled`` as ``--peer-compile`` says (off by default, as in sheeprl's
  configs). Its metric aggregator is off (``aggregator=None``), its fastest setting; its
  optimisers are its own (PyTorch's default AdamW, ours is the fused one);
* **ours**: :meth:`mtd.model.Agent.train_step` at ``run.precision=fp32`` ("ours fp32 eager",
  as ``learner``) and at the config's own precision ("ours fast path"), on 22 tasks: ours also
  feeds the task one-hot to the posterior, actor and critic and trains the task head.

Both see the same synthetic batch (:func:`mtd.model.random_batch`, 17 actions, 64x64 images,
no padding, and every step unmasked and non-terminal, so that ours imagines from all B x L
states as sheeprl does; ``learner``'s batch masks 45 of the paper preset's 800), converted to
sheeprl's layout (time-major, channels first, one-hot actions). Before timing, one update of
each float32 agent runs under ``torch.utils.flop_counter`` (the work, the same at every
precision); after timing, every parameter tensor of sheeprl's world model, actor and critic
must have moved (exit 1 otherwise). The ratios printed are ours against each peer precision,
by medians, minima and the median of interleaved pairs.

One process for all: building our agent sets glibc's allocator to keep freed memory
(:func:`mtd.model.precision.keep_freed_memory`), which spares sheeprl's update its page
faults too, so sheeprl runs faster here than on its own and the ratios are conservative.

sheeprl is not a dependency of this project (it pulls Lightning, Hydra, OpenCV and more):
``make peer-site`` installs it and those packages into ``.peer/`` without touching ``.venv``,
and ``make peer-bench`` runs this benchmark with ``.peer`` on ``PYTHONPATH``. Without sheeprl
importable, the benchmark says so and exits 2.
"""

from __future__ import annotations

import os
import statistics
import sys

import numpy as np
import torch

from mtd.bench.common import (check_minimums, config as bench_config, machine,
                              parser as bench_parser)
from mtd.bench.learner import _agent, _product_ceiling, _speedup, _table, _time

PEER_VERSION = "0.8.4"  # the version issue 4 names
# Fabric's precisions that train on a CPU: "16-mixed" falls back to bf16-mixed there (with a
# warning, so a row under that name would be mislabelled), and "bf16-true" keeps bf16 weights
# that Adam's ~1e-4 steps mostly do not move (the check after timing finds tensors unchanged)
PRECISIONS = ("32-true", "bf16-mixed")
MOVED = 1e-7  # an Adam step moves weights by ~lr (1e-4); weight decay alone by ~1e-10
DREAMERV2_KERNELS = ((4, 4, 4, 4), (5, 5, 6, 6))  # sheeprl's CNNs have DreamerV2's kernels only
INSTALL_HINT = ("`make peer-site` installs sheeprl 0.8.4 and its packages into .peer/; then "
                "`make peer-bench`, or PYTHONPATH=.peer .venv/bin/python -m mtd.bench peer")


def peer_overrides(cfg, precision: str, compile_: bool = False) -> list[str]:
    """Hydra overrides that make sheeprl's DreamerV2 Crafter experiment the size of ``cfg``."""
    if precision not in PRECISIONS:
        raise ValueError(f"peer precision {precision!r}; valid: {', '.join(PRECISIONS)}")
    m, b = cfg.model, cfg.behavior
    if (tuple(m.encoder_kernels), tuple(m.decoder_kernels)) != DREAMERV2_KERNELS:
        raise ValueError(f"model.encoder_kernels {list(m.encoder_kernels)} / decoder_kernels "
                         f"{list(m.decoder_kernels)}: sheeprl's DreamerV2 has the kernels "
                         f"{list(DREAMERV2_KERNELS[0])} / {list(DREAMERV2_KERNELS[1])} only")
    if m.act != "elu":
        raise ValueError(f"model.act {m.act!r}: the peer is compared with ELU only")
    wm = "algo.world_model"
    return [
        "exp=dreamer_v2_crafter", "algo.mlp_keys.encoder=[]", "metric.log_level=0",
        f"fabric.precision={precision}",
        f"algo.compile.enabled={bool(compile_)}",
        f"algo.per_rank_batch_size={cfg.replay.batch}",
        f"algo.per_rank_sequence_length={cfg.replay.length}",
        f"algo.horizon={b.horizon}", f"algo.gamma={b.discount}", f"algo.lmbda={b.lambda_}",
        f"algo.layer_norm={m.norm == 'layer'}",
        f"algo.dense_units={m.mlp_units}", f"algo.mlp_layers={m.mlp_layers}",
        f"{wm}.stochastic_size={m.stoch}", f"{wm}.discrete_size={m.classes}",
        f"{wm}.recurrent_model.recurrent_state_size={m.deter}",
        f"{wm}.transition_model.hidden_size={m.hidden}",
        f"{wm}.representation_model.hidden_size={m.hidden}",
        f"{wm}.encoder.cnn_channels_multiplier={m.cnn_depth}",
        f"{wm}.kl_balancing_alpha={cfg.loss.kl_balance}", f"{wm}.kl_free_nats={cfg.loss.kl_free}",
        f"{wm}.use_continues=True", f"{wm}.clip_gradients={cfg.optim.grad_clip}",
        f"algo.actor.ent_coef={b.actor_entropy}",
    ]


def peer_batch(batch: dict, num_actions: int) -> dict[str, torch.Tensor]:
    """Our batch (batch-major, HWC images, integer actions) in sheeprl's layout: time-major,
    CHW float images in 0..255, one-hot actions, rewards / terminated / truncated / is_first of
    shape (T, B, 1)."""
    def tb1(x) -> torch.Tensor:
        return torch.as_tensor(np.asarray(x, dtype=np.float32)).transpose(0, 1).unsqueeze(-1)

    image = torch.as_tensor(batch["image"]).permute(1, 0, 4, 2, 3).float().contiguous()
    action = torch.as_tensor(batch["action"]).transpose(0, 1)
    return {
        "rgb": image,
        "actions": torch.nn.functional.one_hot(action, num_actions).float(),
        "rewards": tb1(batch["reward"]),
        "terminated": tb1(1.0 - np.asarray(batch["cont"], dtype=np.float32)),
        "truncated": tb1(np.zeros_like(batch["reward"])),
        "is_first": tb1(batch["is_first"]),
    }


class PeerAgent:
    """sheeprl's DreamerV2 at one precision, with ``train_step`` as ours so that
    :func:`mtd.bench.learner._time` interleaves it with our agents."""

    device = torch.device("cpu")

    def __init__(self, overrides: list[str], data: dict[str, torch.Tensor], num_actions: int):
        import gymnasium as gym
        from hydra import compose, initialize_config_module
        from lightning.fabric import Fabric
        from omegaconf import OmegaConf
        from sheeprl.algos.dreamer_v2.agent import build_agent
        from sheeprl.algos.dreamer_v2.dreamer_v2 import train
        from sheeprl.algos.dreamer_v2.utils import build_optimizer
        from sheeprl.utils.utils import dotdict

        with initialize_config_module("sheeprl.configs", version_base="1.3"):
            cfg = compose("config", overrides=overrides)
        cfg = dotdict(OmegaConf.to_container(cfg, resolve=True, throw_on_missing=True))
        cfg.env.screen_size, cfg.env.frame_stack = 64, 1  # as sheeprl's DreamerV2 main sets
        # sheeprl's CLI turns argument validation off (cfg.distribution.validate_args), and its
        # continue targets (gamma, not 0/1) fail a validating Bernoulli
        torch.distributions.Distribution.set_default_validate_args(
            bool(cfg.distribution.validate_args))
        self.fabric = Fabric(accelerator="cpu", devices=1, precision=cfg.fabric.precision)
        space = gym.spaces.Dict({"rgb": gym.spaces.Box(0, 255, (3, 64, 64), np.uint8)})
        self.wm, self.actor, self.critic, self.target, _ = build_agent(
            self.fabric, (num_actions,), False, cfg, space)
        self.opts = self.fabric.setup_optimizers(
            build_optimizer(cfg.algo.world_model.optimizer, self.wm.parameters()),
            build_optimizer(cfg.algo.actor.optimizer, self.actor.parameters()),
            build_optimizer(cfg.algo.critic.optimizer, self.critic.parameters()))
        self.cfg, self.data, self.actions, self._train = cfg, data, (num_actions,), train

    def counts(self) -> tuple[int, int]:
        """Parameters of the world model and of the actor."""
        return (sum(p.numel() for p in self.wm.parameters()),
                sum(p.numel() for p in self.actor.parameters()))

    def snapshot(self) -> dict[str, list[torch.Tensor]]:
        """A copy of every parameter of the world model, actor and critic."""
        return {name: [p.detach().clone() for p in net.parameters()]
                for name, net in self.nets().items()}

    def nets(self) -> dict[str, torch.nn.Module]:
        return {"world model": self.wm, "actor": self.actor, "critic": self.critic}

    def unmoved(self, snapshot: dict[str, list[torch.Tensor]]) -> list[str]:
        """The networks with a parameter tensor that the updates since ``snapshot`` moved by
        less than :data:`MOVED` anywhere (an optimiser that skipped it: its gradient never
        reached it, or it was not stepped)."""
        out = []
        with torch.no_grad():
            for name, net in self.nets().items():
                if any(float((p.float() - q.float()).abs().max()) < MOVED
                       for p, q in zip(net.parameters(), snapshot[name])):
                    out.append(name)
        return out

    def train_step(self, _batch=None) -> None:
        data = dict(self.data, is_first=self.data["is_first"].clone())  # train() writes it
        self._train(self.fabric, self.wm, self.actor, self.critic, self.target, *self.opts,
                    data, None, self.cfg, self.actions)


def _import_peer() -> str | None:
    """sheeprl's version, or None when it (or a package it needs) is missing."""
    try:
        import hydra  # noqa: F401
        import lightning  # noqa: F401
        import sheeprl
    except ImportError:
        return None
    return str(getattr(sheeprl, "__version__", "unknown"))


def _counted_flops(agent, batch) -> float:
    """Floating-point operations of one update, as ``torch.utils.flop_counter`` counts them
    (matrix products and convolutions, forward and backward). It sees the aten ops only, not
    oneDNN's packed ``mkldnn::_linear_pointwise`` that our bf16 path uses: count a float32
    agent."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        agent.train_step(batch)
    return float(counter.get_total_flops())


COMPILE_WARMUP = 3  # untimed updates of a compiled peer: the first two compile


def main(argv: list[str] | None = None) -> int:
    p = bench_parser("peer", __doc__)
    p.add_argument("--repeats", type=int, default=3, help="timed updates per agent (median)")
    p.add_argument("--warmup", type=int, default=1, help="untimed updates first")
    p.add_argument("--threads", type=int, default=2, help="torch threads (0: leave as is)")
    p.add_argument("--precisions", nargs="+", default=["32-true", "bf16-mixed"],
                   choices=PRECISIONS, help="the peer's Fabric precisions to time")
    p.add_argument("--peer-compile", action="store_true",
                   help="the peer with algo.compile.enabled=True (torch.compile of its losses)")
    p.add_argument("--skip-ours-fp32", action="store_true", help="time our fast path only")
    p.add_argument("--tasks", type=int, default=22, help="tasks K of the synthetic batch")
    p.add_argument("--actions", type=int, default=17, help="actions of the synthetic batch")
    args = p.parse_args(argv)
    check_minimums(p, args, repeats=1, warmup=0, threads=0, tasks=1, actions=2)
    cfg = bench_config(p, args.config, args.set)
    try:
        overrides = {prec: peer_overrides(cfg, prec, args.peer_compile)
                     for prec in dict.fromkeys(args.precisions)}
    except ValueError as exc:
        p.error(str(exc))
    if cfg.run.device not in ("cpu", "auto"):
        p.error(f"run.device {cfg.run.device!r}: the peer benchmark runs on the CPU only")
    version = _import_peer()
    if version is None:
        print(f"error: the peer benchmark needs sheeprl {PEER_VERSION} importable: "
              f"{INSTALL_HINT}", file=sys.stderr)
        return 2
    if args.threads:
        torch.set_num_threads(args.threads)
    from mtd.model import random_batch

    args.device = "cpu"  # for learner._agent
    B, L = cfg.replay.batch, cfg.replay.length
    batch = random_batch(B, L, args.tasks, args.actions, (64, 64, 3), seed=0, padding=False)
    for key in ("mask", "valid", "cont"):  # no terminal or masked step: ours imagines from all
        batch[key] = np.ones_like(batch[key])  # B x L states, as sheeprl always does
    data = peer_batch(batch, args.actions)
    print(f"machine: {machine()}; torch {torch.__version__}, {torch.get_num_threads()} threads")
    print(f"config {args.config}: batch {B} x {L}, deter {cfg.model.deter}, "
          f"stoch {cfg.model.stoch}x{cfg.model.classes}, cnn depth {cfg.model.cnn_depth}, "
          f"mlp {cfg.model.mlp_layers}x{cfg.model.mlp_units}, horizon {cfg.behavior.horizon}")
    agents: dict = {}
    for prec, ov in overrides.items():
        torch.manual_seed(0)
        agents[f"sheeprl {prec}"] = PeerAgent(ov, data, args.actions)
    wm_n, actor_n = next(iter(agents.values())).counts()
    print(f"peer: sheeprl {version} DreamerV2 (exp=dreamer_v2_crafter at these sizes, image "
          f"only, compile {args.peer_compile}): world model {wm_n:,} parameters, actor "
          f"{actor_n:,}" + ("" if version == PEER_VERSION else
                            f" (issue 4 names sheeprl {PEER_VERSION})"))
    fast = _agent(cfg, cfg.run.precision, args)
    if not args.skip_ours_fp32:
        agents["ours fp32 eager"] = _agent(cfg, "fp32", args)
    agents["ours fast path"] = fast
    task_n = sum(q.numel() for q in fast.wm.task.parameters())
    print(f"ours: world model {sum(q.numel() for q in fast.wm.parameters()):,} parameters "
          f"({task_n:,} of them the task head), actor "
          f"{sum(q.numel() for q in fast.actor.parameters()):,}; {args.tasks} tasks; fast path "
          f"precision {cfg.run.precision} -> {fast.precision.name}", flush=True)
    if fast.precision.dtype is not None:
        print(_product_ceiling(fast.device, fast.precision.dtype), flush=True)
    flops = {name: _counted_flops(agents[name], batch)  # also the first, warm-up update
             for name in ("ours fp32 eager", "sheeprl 32-true") if name in agents}
    if flops:
        print("work per update (torch.utils.flop_counter, float32 agents): " + ", ".join(
            f"{name.split()[0]} {n / 1e12:.3f} TFLOP" for name, n in flops.items()), flush=True)
    before = {name: agent.snapshot() for name, agent in agents.items()
              if isinstance(agent, PeerAgent)}
    load0 = os.getloadavg()[0]
    # a compiled peer recompiles in its second update too (62 s against 7-9 s afterwards,
    # docs/benchmarks.md): with --peer-compile at least 3 updates run untimed
    warmup = max(args.warmup, COMPILE_WARMUP) if args.peer_compile else args.warmup
    if warmup != args.warmup:
        print(f"--peer-compile: {warmup} untimed updates per agent (recompilations)")
    if not warmup:
        print("warning: --warmup 0: each agent's first timed update is a cold one (kernel "
              "generation and first allocations)")
    results = _time(agents, batch, {name: args.repeats for name in agents}, warmup)
    for name, snapshot in before.items():  # a timed update that trains less would flatter it
        stuck = agents[name].unmoved(snapshot)
        if stuck:
            print(f"error: {name}'s updates left a parameter of its {', '.join(stuck)} "
                  f"unchanged", file=sys.stderr)
            return 1
    print(_table(results, load0))
    peers = [name for name in results if name.startswith("sheeprl")]
    pairs = [("ours fast path", peer) for peer in peers]
    if "ours fp32 eager" in results and "sheeprl 32-true" in results:
        pairs.append(("ours fp32 eager", "sheeprl 32-true"))
    for ours, peer in pairs:
        print(f"  {ours} against {peer}: {_speedup(results[peer], results[ours])}")
    if flops:  # the work is the same at every precision: operations over median seconds
        work = {"ours": flops.get("ours fp32 eager"), "sheeprl": flops.get("sheeprl 32-true")}
        print("  achieved TFLOPS (that work / median seconds): " + ", ".join(
            f"{name} {work[name.split()[0]] / statistics.median(ts) / 1e12:.3f}"
            for name, ts in results.items() if work.get(name.split()[0])))
    best = min(peers, key=lambda name: statistics.median(results[name]))
    ratio = statistics.median(results[best]) / statistics.median(results["ours fast path"])
    print(f"  ours fast path against the best peer ({best}), medians: {ratio:.2f}x "
          f"(issue 4 asks for at least 2x at paper size)")
    return 0
