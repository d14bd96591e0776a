"""``python -m mtd.bench learner --config paper``: seconds per full learner update.

Times :meth:`mtd.model.Agent.train_step` (world model + imagination + actor + critic) on one
synthetic batch of the config's size (``replay.batch`` x ``replay.length``, K 22 tasks, 17
actions, 64x64 images) for our float32 path ("fp32 eager": the same code at
``run.precision=fp32``, so the observe-loop, image and window kernels apply; the bf16-only
LayerNorm + ELU and imagination kernels do not) and for the fast path (``run.precision`` of
the config, ``auto`` by default) in the same process, interleaving the two so that both see
the same load.

Before that, the agreement of the two from the same initial weights:

* **the first full update** (``train_step``, the timed code: fused observe loop, backward,
  imagination, actor and critic) on the same batch and noise: every metric it returns, beside
  the spread of float32 itself when its weights are nudged by up to half a bf16 rounding step
  (``--nudges`` agents, each weight times 1 + u, |u| <= 2**-9). The world model's loss terms
  and the critic's loss are judged (``JUDGED``): a loss agrees when the fast path is within
  twice that spread of float32 or within 5 % of it, whichever is wider (the nudge models the
  rounding of weights, not of every activation and backward product, which through the
  50-step observe loop moved the laptop preset's reward loss by 7 % in a fast path whose unit
  tests pass); the bench prints the verdict and exits 1 when a loss does not agree. Gradient
  norms, entropies, imagination statistics and the actor's surrogate are printed, not
  judged. This catches a fast path that computes another loss, not a small kernel error:
  the kernels' exactness is what their unit tests check (``tests/test_*kernels*``,
  ``tests/test_observe_loop.py``, ``tests/test_fused.py``, against reference code);
* the gradients of the encoder's and decoder's parameters on the same inputs and output
  gradients (LayerNorm parameters apart: their gradients are what PyTorch's bf16 LayerNorm
  gets wrong, see :mod:`mtd.model.fused`).

``--profile`` adds a torch.profiler table of the fast path's update.
"""

from __future__ import annotations

import os
import statistics
import time

import torch

from mtd.bench.common import (check_device, check_minimums, config as bench_config, machine,
                              parser as bench_parser)
from mtd.config import apply_overrides
from mtd.numba_target import FLAG

NUDGE = 2.0 ** -9  # half of bf16's relative rounding step (8 significand bits)
TOLERANCE = 2.0  # a loss may differ from fp32 by this many times fp32's nudged spread,
RTOL = 0.05  # or by this fraction of it, whichever is wider
# the judged losses: the world model's terms and the critic's regression loss; the actor's
# REINFORCE surrogate is printed, not judged: it is sign-indefinite, near zero, and follows
# the imagined actions sampled from slightly different probabilities
JUDGED = ("image_loss", "reward_loss", "cont_loss", "task_loss", "kl_loss", "model_loss",
          "critic_loss")


def _numba_vectors() -> str:
    """The vector preference numba compiles with (see :mod:`mtd.numba_target`)."""
    features = os.environ.get("NUMBA_CPU_FEATURES", "")
    return "512-bit" if FLAG in features.split(",") else "LLVM's default"


def _agent(cfg, precision: str, args):
    from mtd.model import Agent

    cfg = apply_overrides(cfg, [f"run.precision={precision}"])
    return Agent(cfg, args.tasks, args.actions, (64, 64, 3), device=args.device, seed=0)


def _step_time(agent, batch) -> float:
    t0 = time.perf_counter()
    agent.train_step(batch)
    if agent.device.type == "cuda":
        torch.cuda.synchronize()
    return time.perf_counter() - t0


def _time(agents: dict, batch, repeats: dict, warmup: int) -> dict[str, list[float]]:
    """Interleaved timing (A B A B ...), so both modes see the same load on a shared machine."""
    for agent in agents.values():
        for _ in range(warmup):
            agent.train_step(batch)
    times = {name: [] for name in agents}
    for r in range(max(repeats.values())):
        for name, agent in agents.items():
            if r < repeats[name]:
                times[name].append(_step_time(agent, batch))
    return times


def _table(results: dict[str, list[float]], load0: float) -> str:
    """The timings of :func:`_time`, one line per agent, under the load average before."""
    width = max(len(name) for name in results)
    return "\n".join(
        [f"seconds per full update (world model + actor + critic); 1-min load average "
         f"{load0:.2f} before, {os.getloadavg()[0]:.2f} after:"]
        + [f"  {name:{width}s} median {statistics.median(ts):7.3f} s  min {min(ts):7.3f} s  "
           f"({len(ts)} runs: {', '.join(f'{t:.2f}' for t in ts)})"
           for name, ts in results.items()])


def _speedup(slow: list[float], fast: list[float]) -> str:
    """How much faster ``fast`` ran than ``slow`` (interleaved timings of :func:`_time`), over
    the rounds both ran: with ``--fp32-repeats`` below ``--repeats`` the fast path's extra
    rounds ran alone, under another load, and are left out of every ratio."""
    n = min(len(slow), len(fast))
    slow, fast = slow[:n], fast[:n]
    pairs = [x / y for x, y in zip(slow, fast)]
    return (f"{statistics.median(slow) / statistics.median(fast):.2f}x (medians), "
            f"{min(slow) / min(fast):.2f}x (minima), {statistics.median(pairs):.2f}x "
            f"(median of {len(pairs)} interleaved pairs)")


def _nudge(agent, seed: int) -> None:
    """Multiplies every weight by 1 + u, u uniform in [-NUDGE, NUDGE]: a perturbation the size
    of rounding the weights to bf16."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for module in (agent.wm, agent.actor, agent.critic, agent.slow_critic):
            for param in module.parameters():
                u = (torch.rand(param.shape, generator=gen) * 2 - 1) * NUDGE
                param.mul_(1 + u.to(param.device))


def _update_agreement(base, fast, batch, cfg, args) -> tuple[list[str], bool]:
    """Metrics of the first update of ``base`` (fp32) and ``fast`` from the same weights,
    against the spread of ``args.nudges`` nudged fp32 agents' first updates (see the module
    docstring); returns the printed lines and whether every metric agrees."""
    ref, got = base.train_step(batch), fast.train_step(batch)
    spread = {k: 0.0 for k in ref}
    for seed in range(1, args.nudges + 1):
        other = _agent(cfg, "fp32", args)
        _nudge(other, seed)
        for k, v in other.train_step(batch).items():
            spread[k] = max(spread[k], abs(v - ref[k]))
        del other
    lines = [f"agreement of the first full update (train_step) from the same weights, batch "
             f"and noise: fp32 vs fast (rel), fp32's own spread over {args.nudges} agents whose "
             f"weights are nudged by up to 2**-9, half a bf16 step (spread); a loss agrees when "
             f"|fast - fp32| <= max({TOLERANCE:g} x spread, {RTOL:g} |fp32|):"]
    losses = [k for k in JUDGED if k in ref]
    bad = []
    for k in losses + [k for k in sorted(ref) if k not in losses]:
        diff, scale = abs(got[k] - ref[k]), max(abs(ref[k]), 1e-8)
        verdict = ""
        if k in losses:
            ok = diff <= max(TOLERANCE * spread[k], RTOL * scale)
            bad += [] if ok else [k]
            verdict = "  ok" if ok else "  DIFFERS"
        lines.append(f"  {k:17s} fp32 {ref[k]:12.5f}  fast {got[k]:12.5f}  rel {diff / scale:.2e}"
                     f"  spread {spread[k] / scale:.2e}{verdict}")
    lines.append(f"loss agreement: {len(losses) - len(bad)} of {len(losses)} losses agree"
                 + (f"; differ: {', '.join(bad)}" if bad else ""))
    return lines, not bad


def _module_grads(agent, batch) -> dict[str, torch.Tensor]:
    """Parameter gradients of the world model's encoder and decoder, each on its own: the
    batch's images through the encoder, fixed random features through the decoder, with fixed
    random output gradients (no sampling in between, so fp32 and the fast path see the same
    function and differ only by rounding)."""
    from mtd.model.worldmodel import preprocess_images

    wm, dev = agent.wm, agent.device
    gen = torch.Generator().manual_seed(1)
    images = torch.as_tensor(batch["image"]).reshape(-1, *batch["image"].shape[2:]).to(dev)
    x = preprocess_images(images, agent.precision.channels_last)
    feat = torch.randn(x.shape[0], wm.decoder.linear.in_features, generator=gen).to(dev)
    wm.zero_grad(set_to_none=True)
    for module, inp in ((wm.encoder, x), (wm.decoder, feat)):
        with agent.precision.autocast():
            out = module(inp)
        out.float().backward(torch.randn(out.shape, generator=gen).to(dev))
    grads = {}
    for prefix, module in (("encoder", wm.encoder), ("decoder", wm.decoder)):
        for name, p in module.named_parameters():
            grads[f"{prefix}.{name}"] = p.grad.detach().float().cpu()
    wm.zero_grad(set_to_none=True)
    return grads


def _grad_agreement(base, fast, batch) -> list[str]:
    ref, got = _module_grads(base, batch), _module_grads(fast, batch)
    norms = {f"{prefix}.{name}.{p}" for prefix, mod in (("encoder", fast.wm.encoder),
                                                         ("decoder", fast.wm.decoder))
             for name, m in mod.named_modules() if isinstance(m, torch.nn.LayerNorm)
             for p in ("weight", "bias")}
    rel = {k: float((got[k] - ref[k]).norm() / ref[k].norm().clamp_min(1e-30)) for k in ref}
    lines = ["gradient agreement, encoder and decoder on their own (fp32 vs fast, same inputs "
             "and output gradients), relative L2 error per parameter:"]
    for title, keys in (("LayerNorm weights and biases", sorted(norms)),
                        ("convolution and linear layers", sorted(set(rel) - norms))):
        if not keys:  # model.norm: none
            continue
        worst = max(keys, key=rel.get)
        lines.append(f"  {title:30s} median {statistics.median(rel[k] for k in keys):.2e}  "
                     f"worst {rel[worst]:.2e} ({worst})")
    return lines


CEILING_SHAPE = (768, 2048, 3072)  # about the imagination's GRU product (755 x 2048 x 3072)


def _product_ceiling(device: torch.device, dtype: torch.dtype, repeats: int = 5) -> str:
    """One matrix product of :data:`CEILING_SHAPE` in float32 and in the fast path's dtype,
    interleaved, operands in cache: what the chip itself gains from the lower precision.
    An update that is mostly products (a paper update: 60-80 % of its time) cannot gain much
    more than this from precision alone, so the line says whether a ratio target is within
    reach of the CPU or GPU at hand."""
    m, k, n = CEILING_SHAPE
    gen = torch.Generator().manual_seed(0)
    a = torch.randn(m, k, generator=gen).to(device)
    b = torch.randn(k, n, generator=gen).to(device)
    operands = {torch.float32: (a, b), dtype: (a.to(dtype), b.to(dtype))}
    times: dict[torch.dtype, list[float]] = {d: [] for d in operands}

    inner = 50 if device.type == "cuda" else 1  # a GPU product takes ~20 us: time 50 of them

    def once(d):
        x, y = operands[d]
        if device.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        for _ in range(inner):
            torch.mm(x, y)
        if device.type == "cuda":
            torch.cuda.synchronize()
        return (time.perf_counter() - t0) / inner

    for d in operands:  # warm-up: oneDNN / cuBLAS pick and pack their kernels
        once(d)
    for _ in range(repeats):
        for d in operands:
            times[d].append(once(d))
    tflops = {d: 2 * m * k * n / min(ts) / 1e12 for d, ts in times.items()}
    name = str(dtype).removeprefix("torch.").replace("bfloat16", "bf16").replace("float16", "fp16")
    return (f"matrix products alone ({m} x {k} x {n}, operands in cache, best of {repeats}): "
            f"fp32 {tflops[torch.float32]:.2f} TFLOPS, {name} {tflops[dtype]:.2f} TFLOPS: "
            f"{tflops[dtype] / tflops[torch.float32]:.2f}x, about the most {name} can gain "
            f"over fp32 in an update made of products")


# the profiler's averaged events' (FunctionEventAvg) self and total time per device type:
# they have no ``self_cuda_time_total`` (only FunctionEvent has, deprecated)
PROFILE_KEYS = {"cpu": ("self_cpu_time_total", "cpu_time_total"),
                "cuda": ("self_device_time_total", "device_time_total")}


def _profile(agent, batch, rows: int) -> str:
    from torch.profiler import ProfilerActivity, profile

    acts = [ProfilerActivity.CPU]
    if agent.device.type == "cuda":
        acts.append(ProfilerActivity.CUDA)
    with profile(activities=acts, record_shapes=True) as prof:
        agent.train_step(batch)
    return profile_text(prof, agent.device.type == "cuda",
                        f"fast-path ({agent.precision.name})", rows)


def profile_text(prof, cuda: bool, what: str, rows: int) -> str:
    """The phases and the op tables of a profile of one update.

    On CUDA the profiler holds each piece of work more than once: a ``record_function``
    phase on the host and again as a GPU annotation, and each kernel both as its own event
    and in the self device time of the host op that launched it. So the phases and the
    ranked ops are the host-side events (their device time is their kernels'), the phases
    are left out of the op tables, and the total is the kernels' time, as PyTorch's own
    table sums it; the tables listed every phase twice and counted kernels two or three
    times before (pytorch/pytorch#130730)."""
    from torch.autograd import DeviceType

    key, total_key = PROFILE_KEYS["cuda" if cuda else "cpu"]
    inside = "GPU kernel time and host time" if cuda else "wall time"
    lines = [f"phases of one {what} update ({inside} inside each, ms):"]
    for e in prof.key_averages():
        if e.key.startswith("mtd/") and (not cuda or e.device_type == DeviceType.CPU):
            host = f"  (host {e.cpu_time_total / 1e3:.1f} ms)" if cuda else ""
            lines.append(f"  {getattr(e, total_key) / 1e3:9.1f} ms  {e.key[4:]}{host}")
    for title, group in (("by op", False), ("by op and input shapes", True)):
        events = list(prof.key_averages(group_by_input_shape=group))
        if cuda:
            total = sum(e.self_device_time_total for e in events
                        if e.device_type != DeviceType.CPU and not e.is_user_annotation) / 1e3
            events = [e for e in events if e.device_type == DeviceType.CPU
                      and not e.key.startswith("mtd/")]
        else:
            total = sum(getattr(e, key) for e in events) / 1e3
        events.sort(key=lambda e: getattr(e, key), reverse=True)
        lines.append(f"profile of one {what} update, {title} (self time, total {total:.0f} ms):")
        for e in events[:rows]:
            shapes = f"  {e.input_shapes}" if group else ""
            lines.append(f"  {getattr(e, key) / 1e3:9.1f} ms {e.count:6d}x  {e.key}{shapes}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = bench_parser("learner", __doc__)
    p.add_argument("--repeats", type=int, default=3, help="timed updates per mode (median)")
    p.add_argument("--fp32-repeats", type=int, default=None,
                   help="timed fp32 updates (default: --repeats)")
    p.add_argument("--warmup", type=int, default=1, help="untimed updates first")
    p.add_argument("--threads", type=int, default=2, help="torch threads (0: leave as is)")
    p.add_argument("--tasks", type=int, default=22, help="tasks K of the synthetic batch")
    p.add_argument("--actions", type=int, default=17, help="actions of the synthetic batch")
    p.add_argument("--device", default=None, help="cpu / cuda (default: run.device)")
    p.add_argument("--skip-fp32", action="store_true", help="time the fast path only")
    p.add_argument("--compile-ab", action="store_true",
                   help="also time the fast path with run.compile=true, interleaved with it")
    p.add_argument("--profile", action="store_true", help="print a profile of the fast path")
    p.add_argument("--rows", type=int, default=30, help="profile rows")
    p.add_argument("--nudges", type=int, default=4,
                   help="nudged fp32 agents giving fp32's own spread for the agreement check")
    args = p.parse_args(argv)
    check_minimums(p, args, repeats=1, fp32_repeats=1, warmup=0, threads=0, tasks=1,
                   actions=1, rows=1, nudges=1)
    if args.threads:
        torch.set_num_threads(args.threads)
    device = check_device(p, args.device)  # "auto", "cuda:0" too
    on_cuda = device.type == "cuda" if device is not None else torch.cuda.is_available()
    if on_cuda:
        # the float32 baseline in IEEE float32: cuDNN convolutions default to TF32, which
        # would make "fp32 eager" (and its nudged spread) partly 10-bit
        torch.backends.cuda.matmul.allow_tf32 = False
        torch.backends.cudnn.allow_tf32 = False
    from mtd.model import random_batch

    cfg = bench_config(p, args.config, args.set)
    if args.compile_ab and cfg.run.compile:  # before minutes of agreement checks
        p.error("--compile-ab compares against run.compile=true: leave run.compile false")
    B, L = cfg.replay.batch, cfg.replay.length
    batch = random_batch(B, L, args.tasks, args.actions, (64, 64, 3), seed=0)
    print(f"machine: {machine()}; torch {torch.__version__}, {torch.get_num_threads()} threads")
    print(f"config {args.config}: batch {B} x {L}, deter {cfg.model.deter}, "
          f"stoch {cfg.model.stoch}x{cfg.model.classes}, cnn depth {cfg.model.cnn_depth}, "
          f"mlp {cfg.model.mlp_layers}x{cfg.model.mlp_units}, horizon {cfg.behavior.horizon}")
    fast = _agent(cfg, cfg.run.precision, args)
    print(f"fast path: precision {cfg.run.precision} -> {fast.precision.name} on "
          f"{fast.device}, channels_last {fast.precision.channels_last}, "
          f"compile {cfg.run.compile}, numba vectors {_numba_vectors()}"
          + (", fp32 without TF32" if fast.device.type == "cuda" else ""))
    if fast.precision.dtype is not None:
        print(_product_ceiling(fast.device, fast.precision.dtype), flush=True)
    agree = True
    if not args.skip_fp32:
        base = _agent(cfg, "fp32", args)
        print("\n".join(_grad_agreement(base, fast, batch)))  # before any update
        lines, agree = _update_agreement(base, fast, batch, cfg, args)
        print("\n".join(lines), flush=True)
    agents, repeats = {}, {}
    if not args.skip_fp32:
        agents["fp32 eager"], repeats["fp32 eager"] = base, args.fp32_repeats or args.repeats
    agents["fast path"], repeats["fast path"] = fast, args.repeats
    if args.compile_ab:
        agents["fast compiled"] = _agent(apply_overrides(cfg, ["run.compile=true"]),
                                         cfg.run.precision, args)
        repeats["fast compiled"] = args.repeats
        t0 = time.perf_counter()
        agents["fast compiled"].train_step(batch)
        print(f"first compiled update (compilation): {time.perf_counter() - t0:.1f} s")
    load0 = os.getloadavg()[0]
    if not args.warmup:
        print("warning: --warmup 0: each path's first timed update is a cold one (kernel "
              "generation and first allocations)")
    results = _time(agents, batch, repeats, args.warmup)
    print(_table(results, load0))
    for base_name, name, what in (("fp32 eager", "fast path", "the fast path"),
                                  ("fast path", "fast compiled", "compiling it")):
        if base_name in results and name in results:
            print(f"  speed-up of {what}: {_speedup(results[base_name], results[name])}")
    if args.profile:
        print(_profile(fast, batch, args.rows))
    return 0 if agree else 1
