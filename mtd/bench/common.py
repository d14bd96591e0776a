"""Small helpers shared by the benchmarks: machine description and argument checks."""

from __future__ import annotations

import argparse
import os
import platform

from mtd.cli import OneLineParser


def machine() -> str:
    """One line naming the CPU, core count and relevant ISA flags (and the GPU if any)."""
    model = "unknown CPU"
    flags = ""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name") and model == "unknown CPU":
                    model = line.split(":", 1)[1].strip()
                if line.startswith("flags"):
                    have = set(line.split(":", 1)[1].split())
                    flags = " ".join(f for f in ("avx512f", "avx512_bf16", "amx_bf16", "amx_tile")
                                     if f in have)
                    break
    except OSError:
        pass
    gpu = ""
    try:
        import torch

        if torch.cuda.is_available():
            gpu = f", GPU {torch.cuda.get_device_name(0)}"
    except Exception:  # torch missing or broken CUDA: report the CPU only
        pass
    return f"{model}, {os.cpu_count()} cores [{flags}]{gpu}, Python {platform.python_version()}"


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """The module docstring as written, and each option's default after its help, unless the
    help already says it or there is none to say (a flag, an empty list, ``None``)."""

    def _get_help_string(self, action):
        text = action.help or ""
        if (not action.option_strings or "default" in text
                or action.default is None or action.default is False
                or action.default in ([], "", argparse.SUPPRESS)):
            return text
        return f"{text} (default: %(default)s)"


def argparser(name: str, doc: str | None) -> argparse.ArgumentParser:
    """The argument parser of ``python -m mtd.bench NAME``."""
    return OneLineParser(prog=f"python -m mtd.bench {name}", description=doc,
                                   formatter_class=HelpFormatter)


def parser(name: str, doc: str | None, config: str = "paper") -> argparse.ArgumentParser:
    """:func:`argparser` with the options of the benchmarks that build a model: ``--config``
    (default ``config``) and ``--set KEY=VALUE ...``; :func:`config` loads them."""
    p = argparser(name, doc)
    p.add_argument("--config", default=config, help="preset name or YAML path")
    p.add_argument("--set", action="extend", nargs="+", default=[], metavar="KEY=VALUE",
                   help="config overrides (repeatable; several per --set too)")
    return p


def config(parser: argparse.ArgumentParser, name: str, overrides=()):
    """The config ``name`` with ``overrides``, or ``parser.error`` (usage, exit 2) naming what
    is wrong, as ``mtd.launch`` says it: an unknown preset or key (with close matches), a
    wrongly typed value, a bad YAML file."""
    from mtd.config import ConfigError, apply_overrides, load_config

    try:
        return apply_overrides(load_config(name), overrides)
    except ConfigError as exc:
        parser.error(str(exc))


def check_budget(parser, steps: int, cfg, flag: str = "--steps") -> None:
    """``parser.error`` for an env-step budget too small to train ``cfg`` at all (below its
    prefill plus one ``train_every``: ``config.steps_problem``, as ``mtd.launch`` refuses it);
    such a run reported an untrained agent's scores, or ended in a traceback when no episode
    had finished."""
    from mtd.config import steps_problem

    problem = steps_problem(steps, cfg, flag)
    if problem:
        parser.error(problem)


def check_minimums(parser, args, **minimums: int) -> None:
    """``parser.error`` (usage, exit 2) for the first option below its minimum, e.g.
    ``check_minimums(p, args, steps=1)`` refuses ``--steps 0`` instead of dividing by it."""
    for name, low in minimums.items():
        value = getattr(args, name)
        if value is not None and value < low:
            parser.error(f"--{name.replace('_', '-')} must be at least {low}, got {value}")


def check_seed(parser, value: int, flag: str = "--seed") -> None:
    """``parser.error`` for a seed NumPy refuses, in ``mtd.launch``'s words."""
    if not 0 <= value < 2**32:
        parser.error(f"{flag} must be an integer in [0, 2**32), got {value}")


def check_device(p, device: str | None):
    """``--device``: a device torch knows and this machine has (``p.error``, exit 2, before
    anything is measured; ``--device cuda`` without CUDA was a traceback after the first
    lines). Returns the resolved ``torch.device``; None (the config's ``run.device``) passes
    and returns None."""
    if device is None:
        return None
    from mtd.model.precision import resolve_device

    try:
        return resolve_device(device)
    except (ValueError, RuntimeError) as exc:
        p.error(f"--device {device!r}: {' '.join(str(exc).split())}")
