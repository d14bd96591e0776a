"""Typed run configuration: dataclass slices loaded from YAML presets, overridden by ``key=value``.

A config is a :class:`Config` with one slice per component (``env``, ``model``, ``loss``,
``optim``, ``behavior``, ``replay``, ``run``). The dataclass defaults are DreamerV2's Crafter
settings (design section 7); the presets in ``configs/`` (``paper``, ``laptop``, ``test``) set
any subset of the keys. Overrides use dotted keys, ``model.deter=512``; values are parsed as
YAML and checked against the field's type. Unknown keys and wrongly typed values raise
:class:`ConfigError`, which names the key and suggests close matches.

    cfg = load_config("laptop", ["replay.batch=8", "run.train_every=10"])
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import math
import re
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping

import yaml

__all__ = [
    "ConfigError",
    "Config",
    "EnvConfig",
    "ModelConfig",
    "LossConfig",
    "OptimConfig",
    "BehaviorConfig",
    "ReplayConfig",
    "RunConfig",
    "CONFIG_DIR",
    "PRESETS",
    "load_config",
    "config_from_dict",
    "config_to_dict",
    "apply_overrides",
    "resolve_config",
]

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"
PRESETS = ("paper", "laptop", "test", "tiny")


class ConfigError(ValueError):
    """A config file, key or value is invalid; the message says which and what is valid."""


@dataclass
class EnvConfig:
    kind: str = "crafter"  # "crafter" (Multi-Task Crafter) or "tiny" (the tiny grid world)
    length: int = 10000  # time limit in env steps
    health_reward: float = 0.1  # weight of Crafter's health shaping in every task's reward
    area: tuple[int, int] = (64, 64)  # Crafter world size in cells
    size: tuple[int, int] = (64, 64)  # image (width, height) in pixels, Crafter's order: (H, W, 3)
    tiny_tasks: int = 4  # kind tiny: number of tasks (objects)
    tiny_grid: int = 5  # kind tiny: room size in cells


@dataclass
class ModelConfig:
    deter: int = 1024  # GRU deterministic state size
    hidden: int = 1024  # RSSM hidden layer size
    stoch: int = 32  # number of categorical latents
    classes: int = 32  # classes per categorical latent
    act: str = "elu"  # activation
    norm: str = "layer"  # "layer" or "none" (the GRU keeps its LayerNorm, as DreamerV2's)
    cnn_depth: int = 48  # encoder / decoder base channels
    encoder_kernels: tuple[int, ...] = (4, 4, 4, 4)
    decoder_kernels: tuple[int, ...] = (5, 5, 6, 6)
    mlp_layers: int = 4  # layers of the reward, continue, task, actor and critic MLPs
    mlp_units: int = 400  # units of those MLPs


@dataclass
class LossConfig:
    kl_balance: float = 0.8  # alpha of KL balancing
    kl_free: float = 0.0  # free nats
    kl_scale: float = 1.0  # beta
    image_scale: float = 1.0
    reward_scale: float = 1.0
    cont_scale: float = 1.0
    task_scale: float = 1.0


@dataclass
class OptimConfig:
    model_lr: float = 1e-4
    actor_lr: float = 1e-4
    critic_lr: float = 1e-4
    eps: float = 1e-5  # TensorFlow's "epsilon hat" (mtd.model.agent.tf_adam_eps)
    grad_clip: float = 100.0
    weight_decay: float = 1e-6


@dataclass
class BehaviorConfig:
    discount: float = 0.999
    lambda_: float = 0.95  # lambda of the lambda-return (YAML key: lambda_)
    horizon: int = 15  # imagination steps
    actor_entropy: float = 3e-3
    actor_grad: str = "reinforce"
    slow_target_every: int = 100  # hard update of the slow critic every N updates
    reward_transform: str = "tanh"  # clip rewards with tanh


@dataclass
class ReplayConfig:
    capacity: int = 2_000_000  # steps kept over all shards (FIFO eviction of whole episodes)
    batch: int = 16  # windows per batch
    length: int = 50  # steps per window
    prefill: int = 10000  # random-policy env steps before training starts
    # DreamerV2's window weighting (its replay.prioritize_ends, on in the Crafter config):
    # episodes equally likely, each one's last window L + 1 times as likely as another start;
    # false: windows uniform over all (episode, start) pairs (docs/replay.md)
    prioritize_ends: bool = True


@dataclass
class RunConfig:
    train_every: int = 5  # one learner update per this many aggregate env steps
    precision: str = "auto"  # "auto", "fp32", "bf16" or "fp16" (CUDA only)
    compile: bool = False  # torch.compile the update where it pays
    device: str = "auto"  # "auto", "cpu" or "cuda"
    num_env_actors: int = 2  # Ray env actors
    envs_per_actor: int = 4  # envs stepped by each env actor through one policy call
    num_shards: int = 2  # replay shard actors
    learner_cpus: int = 1  # CPUs given to the learner actor (Ray's num_cpus; torch threads)
    learner_threads: int = 0  # the learner's torch threads, when not learner_cpus (0)
    broadcast_every: int = 10  # publish actor weights every N updates
    checkpoint_every: int = 1000  # full checkpoint every N updates (and at shutdown)
    log_every: int = 50  # TensorBoard scalars every N updates
    ratio_tolerance: float = 0.05  # rate limiter tolerance (fraction of the target ratio)
    # a custom Ray resource the replay shards and the greedy evaluator (0-CPU actors that hold
    # replay or step envs) ask for 0.01 of: one that only worker nodes define keeps them off a
    # 0-CPU head (cluster/: `replay`); "" asks for none
    shard_resource: str = ""
    eval_every: int = 0  # greedy evaluation episodes every N updates (0: none)
    eval_episodes: int = 1
    # greedy acting takes the actor's mode on a sampled latent (DreamerV2's evaluation,
    # eval_state_mean: False); true: on the posterior's mode, deterministic
    eval_state_mean: bool = False


@dataclass
class Config:
    env: EnvConfig = field(default_factory=EnvConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    behavior: BehaviorConfig = field(default_factory=BehaviorConfig)
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    run: RunConfig = field(default_factory=RunConfig)


def _fields(cls) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


def _all_keys() -> list[str]:
    return [f"{sec}.{key}" for sec, cls in _fields(Config).items() for key in _fields(cls)]


def _unknown(key: str) -> ConfigError:
    sections = list(_fields(Config))
    if key in sections:  # '--set run=3': a section where a key goes
        return ConfigError(f"config section {key!r} needs a key: give {key}.NAME=VALUE (e.g. "
                           f"{next(k for k in _all_keys() if k.startswith(key + '.'))})")
    bare = "." not in key and [k for k in _all_keys() if k.split(".", 1)[1] == key]
    if "." not in key and not bare:  # a top-level name: a section, misspelt ('modle', 'rn')
        close = difflib.get_close_matches(key, sections, n=2, cutoff=0.6)
        hint = f"; did you mean section {' or '.join(map(repr, close))}?" if close else ""
        return ConfigError(f"unknown config section {key!r}{hint} (sections: "
                           f"{', '.join(sections)}; keys are section.name)")
    close = difflib.get_close_matches(key, _all_keys(), n=3, cutoff=0.5)
    if not close:  # a bare key that exists in some section
        close = [k for k in _all_keys() if k.split(".", 1)[1] == key.split(".")[-1]]
    hint = f"; did you mean {', '.join(close)}?" if close else ""
    return ConfigError(f"unknown config key {key!r}{hint} (keys are section.name, sections: "
                       f"{', '.join(_fields(Config))})")


def _type_text(typ: Any) -> str:
    """A type as a message says it: ``tuple[int, ...]`` is "a list of int, e.g. [4, 4, 4]"."""
    if typing.get_origin(typ) is tuple:
        args = typing.get_args(typ)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_type_text(args[0])}, e.g. [4, 4, 4]"
        return f"a list of {len(args)} ({', '.join(map(_type_text, args))})"
    return getattr(typ, "__name__", None) or str(typ).replace("typing.", "")


def _coerce(key: str, value: Any, typ: Any) -> Any:
    given = value  # as written: the message names it, not a number read from it

    def bad() -> ConfigError:
        return ConfigError(f"config key {key!r} expects {_type_text(typ)}, got {given!r}")

    origin = typing.get_origin(typ)
    if typ is bool:
        if isinstance(value, bool):
            return value
        raise bad()
    if typ is int:
        if isinstance(value, str):  # "2e6" (no dot) and "0100" are strings to the loader
            try:
                value = int(value, 10) if value.strip().lstrip("+-").isdigit() else float(value)
            except (ValueError, OverflowError):
                raise bad() from None
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise bad()
        if isinstance(value, float) and not value.is_integer():  # nan and inf too
            raise bad()
        return int(value)
    if typ is float:
        if isinstance(value, str):  # YAML 1.1 reads "3e-4" (no dot) as a string
            try:
                value = float(value)
            except ValueError:
                raise bad() from None
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise bad()
        try:
            return float(value)
        except OverflowError:  # an int past float's range
            raise bad() from None
    if typ is str:
        if not isinstance(value, str):
            raise bad()
        return value
    if origin is tuple:
        args = typing.get_args(typ)
        if not isinstance(value, (list, tuple)):
            raise bad()
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(key, v, args[0]) for v in value)
        if len(value) != len(args):
            raise bad()
        return tuple(_coerce(key, v, a) for v, a in zip(value, args))
    raise bad()


def _set(cfg: Config, key: str, value: Any) -> None:
    section, _, name = key.partition(".")
    sections = _fields(Config)
    if section not in sections or not name:
        raise _unknown(key)
    fields_ = _fields(sections[section])
    if name not in fields_:
        raise _unknown(key)
    setattr(getattr(cfg, section), name, _coerce(key, value, fields_[name]))


def config_from_dict(data: Mapping[str, Any] | None, base: Config | None = None,
                     check: bool = True) -> Config:
    """A config from a nested dict ``{section: {key: value}}`` over ``base`` (defaults).
    ``check=False`` leaves the range and consistency checks to the caller (a base file's
    values may be completed by the file or the overrides that build on it)."""
    cfg = copy.deepcopy(base) if base is not None else Config()
    for section, values in (data or {}).items():
        if section not in _fields(Config):
            raise _unknown(str(section))
        if not isinstance(values, Mapping):
            raise ConfigError(f"config section {section!r} must be a mapping of keys, got "
                              f"{values!r}")
        for name, value in values.items():
            _set(cfg, f"{section}.{name}", value)
    if check:
        _check(cfg)
    return cfg


def config_to_dict(cfg: Config) -> dict[str, dict[str, Any]]:
    """Nested plain dict (tuples as lists), the inverse of :func:`config_from_dict`."""
    out = {}
    for section in _fields(Config):
        out[section] = {
            k: list(v) if isinstance(v, tuple) else v
            for k, v in dataclasses.asdict(getattr(cfg, section)).items()
        }
    return out


def steps_problem(steps: int, cfg: "Config", flag: str = "--steps") -> str | None:
    """Why an env-step budget ``steps`` (given as ``flag``) cannot train this config (None
    when it can): the learner's updates are ``(steps - replay.prefill) // run.train_every``,
    so a budget below the prefill plus one ``train_every`` ends with no update and an
    untrained checkpoint."""
    need = cfg.replay.prefill + cfg.run.train_every
    if steps >= need:
        return None
    return (f"{flag} {steps} must be at least {need}: the prefill of {cfg.replay.prefill} env "
            f"steps (replay.prefill) and one run.train_every ({cfg.run.train_every}), for the "
            "learner to train at all")


def apply_overrides(cfg: Config, overrides: Iterable[str]) -> Config:
    """A copy of ``cfg`` with ``section.key=value`` strings applied (values parsed as YAML)."""
    cfg = copy.deepcopy(cfg)
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} must look like section.key=value")
        key, _, text = item.partition("=")
        try:
            value = yaml.load(text, Loader=_NumberLoader) if text.strip() else text
        except yaml.YAMLError as exc:  # PyYAML's message spans lines: one line here
            raise ConfigError(f"override {item!r}: value is not valid YAML "
                              f"({' '.join(str(exc).split())})") from None
        _set(cfg, key.strip(), value)
    _check(cfg)
    return cfg


def resolve_config(name_or_path: str | Path) -> Path:
    """A preset's file for a bare preset name (whatever the working directory holds: a
    folder named ``paper`` there must not hide the preset), else the path given."""
    path = Path(name_or_path)
    if str(name_or_path) in PRESETS and path.suffix == "" and path.name == str(name_or_path):
        return CONFIG_DIR / f"{name_or_path}.yaml"
    if not str(name_or_path).strip():
        raise ConfigError(f"config name is empty: give a preset name ({', '.join(PRESETS)}) "
                          "or a path to a .yaml file")
    if path.suffix in (".yaml", ".yml") or path.exists():
        if path.is_dir():
            raise ConfigError(f"config {str(path)!r} is a directory, not a YAML file (presets: "
                              f"{', '.join(PRESETS)})")
        if not path.is_file():
            raise ConfigError(f"config file {str(path)!r} does not exist (presets: "
                              f"{', '.join(PRESETS)})")
        return path
    preset = CONFIG_DIR / f"{name_or_path}.yaml"
    if not preset.is_file():
        raise ConfigError(f"unknown config {str(name_or_path)!r}: give a preset name "
                          f"({', '.join(PRESETS)}) or a path to a .yaml file")
    return preset


def same_config(given: str, stored: str) -> bool:
    """Whether two config names mean one file: a preset name and its file (``paper`` and
    ``configs/paper.yaml``), or two paths to one file (a stored path that no longer exists
    must be given as stored). What a resume and a rerun sweep compare a run's
    ``config_name`` with."""
    if given == stored:
        return True
    try:
        return resolve_config(given).resolve() == resolve_config(stored).resolve()
    except ConfigError:
        return False


def load_config(name_or_path: str | Path = "laptop", overrides: Iterable[str] = ()) -> Config:
    """Loads a preset name or YAML path and applies ``key=value`` overrides.

    A file may start from another preset with a top-level ``base: NAME`` (a preset name or a
    path relative to the file); its keys are applied over the base's.
    """
    return apply_overrides(_load_file(name_or_path, ()), overrides)


def _load_file(name_or_path: str | Path, seen: tuple) -> Config:
    path = resolve_config(name_or_path)
    if path.resolve() in seen:
        chain = " -> ".join(str(p) for p in seen + (path.resolve(),))
        raise ConfigError(f"config file {str(path)!r} is its own base (a cycle of 'base:': "
                          f"{chain})")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:  # unreadable, a directory, not UTF-8
        raise ConfigError(f"config file {str(path)!r} cannot be read as UTF-8 text: "
                          f"{getattr(exc, 'strerror', None) or exc}") from None
    try:
        data = yaml.load(text, Loader=_UniqueKeyLoader)
    except yaml.YAMLError as exc:
        raise ConfigError(f"config file {str(path)!r} is not valid YAML: "
                          f"{' '.join(str(exc).split())}") from None
    if data is None:  # an empty file: the defaults (or its base's values)
        data = {}
    if not isinstance(data, Mapping):
        raise ConfigError(f"config file {str(path)!r} must hold a mapping of sections, got "
                          f"{data!r}")
    data = dict(data)
    base = None
    if "base" in data:
        name = str(data.pop("base"))
        relative = path.parent / name
        target = relative if relative.suffix in (".yaml", ".yml") else name
        try:
            resolve_config(target)
        except ConfigError as exc:  # named here: the file's own problem is its base: line
            raise ConfigError(f"config file {str(path)!r}, base: {name!r}: {exc}") from None
        base = _load_file(target, seen + (path.resolve(),))
    # checked once, by load_config, after the files that build on it and the overrides
    try:
        return config_from_dict(data, base, check=False)
    except ConfigError as exc:  # a base's bad value read as if the user's own file had it
        raise ConfigError(f"config file {str(path)!r}: {exc}") from None


_INT, _FLOAT = "tag:yaml.org,2002:int", "tag:yaml.org,2002:float"
_BOOL = "tag:yaml.org,2002:bool"


class _NumberLoader(yaml.SafeLoader):
    """YAML's safe loader with YAML 1.2's numbers and booleans: PyYAML follows YAML 1.1,
    which reads ``0100`` as octal 64, ``1:30`` as base-60 90 and ``yes`` / ``no`` / ``on`` /
    ``off`` as booleans, silently. Here those stay strings: :func:`_coerce` reads ``0100`` as
    100 (YAML 1.2) and refuses ``1:30``, and a boolean key takes only true / false."""


_NumberLoader.yaml_implicit_resolvers = {
    ch: [(tag, rx) for tag, rx in resolvers if tag not in (_INT, _FLOAT, _BOOL)]
    for ch, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()}
_NumberLoader.add_implicit_resolver(
    _BOOL, re.compile(r"^(?:true|True|TRUE|false|False|FALSE)$"), list("tTfF"))
_NumberLoader.add_implicit_resolver(
    _INT, re.compile(r"^(?:[-+]?(?:0|[1-9][0-9_]*)|[-+]?0x[0-9a-fA-F_]+|[-+]?0b[01_]+)$"),
    list("-+0123456789"))
_NumberLoader.add_implicit_resolver(
    _FLOAT, re.compile(r"""^(?:[-+]?[0-9][0-9_]*\.[0-9_]*(?:[eE][-+]?[0-9]+)?
                       |[-+]?\.[0-9_]+(?:[eE][-+]?[0-9]+)?
                       |[-+]?\.(?:inf|Inf|INF)
                       |\.(?:nan|NaN|NAN))$""", re.X),
    list("-+0123456789."))


class _UniqueKeyLoader(_NumberLoader):
    """YAML's safe loader refusing a key given twice in one mapping (PyYAML keeps the last
    silently: a second ``run:`` section dropped the first one's keys)."""

    def construct_mapping(self, node, deep=False):
        seen = set()
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":  # `<<: *anchor`: YAML's own merge
                continue
            key = self.construct_object(key_node, deep=deep)
            try:
                hash(key)
            except TypeError:  # the safe loader refuses it below ("found unhashable key")
                continue
            if key in seen:
                raise yaml.constructor.ConstructorError(
                    None, None, f"key {key!r} appears twice in one mapping", key_node.start_mark)
            seen.add(key)
        return super().construct_mapping(node, deep)


_CHOICES = {
    "env.kind": ("crafter", "tiny"),
    "model.act": ("elu", "relu", "silu"),
    "model.norm": ("layer", "none"),
    "behavior.actor_grad": ("reinforce",),
    "behavior.reward_transform": ("tanh", "none"),
    "run.precision": ("auto", "fp32", "bf16", "fp16"),
    "run.device": ("auto", "cpu", "cuda"),
}
_POSITIVE = (
    "env.length", "env.tiny_tasks", "env.tiny_grid", "model.deter", "model.hidden",
    "model.stoch", "model.classes", "model.cnn_depth", "model.mlp_units", "behavior.horizon",
    "behavior.slow_target_every",
    "replay.capacity", "replay.batch", "replay.length", "run.train_every",
    "run.num_env_actors", "run.envs_per_actor", "run.num_shards", "run.learner_cpus",
    "run.broadcast_every", "run.checkpoint_every", "run.log_every",
)


def learner_threads(run: "RunConfig") -> int:
    """The learner's torch threads: ``run.learner_threads``, or ``run.learner_cpus`` if 0."""
    return run.learner_threads or run.learner_cpus


# (key, low, high, low inclusive, high inclusive): ranges of values that typecheck but break
# a run later (an optimiser refusing its learning rate inside the learner actor, a rate
# limiter refusing its tolerance inside the coordinator) or train on NaN (a discount of 2)
_RANGES = (
    ("optim.model_lr", 0, None, False, False), ("optim.actor_lr", 0, None, False, False),
    ("optim.critic_lr", 0, None, False, False), ("optim.eps", 0, None, False, False),
    ("optim.grad_clip", 0, None, False, False), ("optim.weight_decay", 0, None, True, False),
    ("behavior.discount", 0, 1, False, True), ("behavior.lambda_", 0, 1, True, True),
    ("behavior.actor_entropy", 0, None, True, False), ("behavior.horizon", 2, None, True, False),
    ("loss.kl_free", 0, None, True, False), ("loss.kl_scale", 0, None, True, False),
    ("loss.image_scale", 0, None, True, False), ("loss.reward_scale", 0, None, True, False),
    ("loss.cont_scale", 0, None, True, False), ("loss.task_scale", 0, None, True, False),
    ("model.mlp_layers", 1, None, True, False), ("run.ratio_tolerance", 0, 1, False, False),
    ("run.eval_every", 0, None, True, False), ("run.eval_episodes", 1, None, True, False),
)


def _range_text(low, high, low_in, high_in) -> str:
    if high is None:
        return f"{'>=' if low_in else '>'} {low}"
    return f"in {'[' if low_in else '('}{low}, {high}{']' if high_in else ')'}"


INT_LIMIT = 2**31  # every integer key is below it: beyond, torch and numpy overflow C ints
# counts that size an allocation or a cluster on their own: 1e9 actors reached ray.init, an
# area of 100000 x 100000 cells allocated 37 GiB in the env check before anything started
_UPPER = {"env.area": 4096, "env.size": 4096, "env.tiny_grid": 4096,
          "run.num_env_actors": 4096, "run.envs_per_actor": 4096, "run.num_shards": 4096}


def _check_ranges(cfg: Config) -> None:
    for section in _fields(Config):
        for f in dataclasses.fields(getattr(cfg, section)):
            value = getattr(getattr(cfg, section), f.name)
            if isinstance(value, float) and not math.isfinite(value):
                raise ConfigError(f"config key '{section}.{f.name}' must be a finite number, "
                                  f"got {value!r}")
            items = value if isinstance(value, (list, tuple)) else (value,)
            key = f"{section}.{f.name}"
            limit = _UPPER.get(key, INT_LIMIT - 1)
            if any(isinstance(v, int) and not isinstance(v, bool) and abs(v) > limit
                   for v in items):
                each = " in each entry" if items is value else ""
                raise ConfigError(f"config key {key!r} must be at most {limit:,}{each}, got "
                                  f"{list(value) if items is value else value!r}")
    for key, low, high, low_in, high_in in _RANGES:
        section, name = key.split(".")
        value = getattr(getattr(cfg, section), name)
        ok = (value >= low if low_in else value > low) and (
            high is None or (value <= high if high_in else value < high))
        if not ok:
            raise ConfigError(f"config key {key!r} must be "
                              f"{_range_text(low, high, low_in, high_in)}, got {value!r}")
    for key in ("area", "size"):
        sizes = getattr(cfg.env, key)
        if min(sizes) < 1:
            raise ConfigError(f"config key 'env.{key}' must be two positive sizes, got "
                              f"{list(sizes)}")


def _check(cfg: Config) -> None:
    _check_ranges(cfg)
    for key, choices in _CHOICES.items():
        section, name = key.split(".")
        value = getattr(getattr(cfg, section), name)
        if value not in choices:
            raise ConfigError(f"config key {key!r} must be one of {', '.join(choices)}; got "
                              f"{value!r}")
    for key in _POSITIVE:
        section, name = key.split(".")
        value = getattr(getattr(cfg, section), name)
        if value <= 0:
            raise ConfigError(f"config key {key!r} must be positive, got {value!r}")
    if cfg.replay.prefill < 0:
        raise ConfigError(f"config key 'replay.prefill' must be >= 0, got {cfg.replay.prefill}")
    if cfg.run.learner_threads < 0:
        raise ConfigError(f"config key 'run.learner_threads' must be >= 0 (0: run.learner_cpus), "
                          f"got {cfg.run.learner_threads}")
    name = cfg.run.shard_resource
    if name and (not re.fullmatch(r"[A-Za-z_][\w.-]*", name)
                 or name in ("CPU", "GPU", "memory", "object_store_memory")):
        raise ConfigError(f"config key 'run.shard_resource' must be '' or the name of a custom "
                          f"Ray resource (not CPU, GPU or memory), got {name!r}")
    if cfg.run.precision == "fp16" and cfg.run.device == "cpu":
        raise ConfigError("config key 'run.precision' is fp16, which needs CUDA, but 'run.device' "
                          "is cpu; use precision bf16, fp32 or auto on CPU")
    for key in ("encoder_kernels", "decoder_kernels"):
        kernels = getattr(cfg.model, key)
        if not kernels or min(kernels) < 1:
            raise ConfigError(f"config key 'model.{key}' must be a non-empty list of positive "
                              f"kernel sizes, got {list(kernels)}")
    if not 0.0 <= cfg.loss.kl_balance <= 1.0:
        raise ConfigError(f"config key 'loss.kl_balance' must lie in [0, 1], got "
                          f"{cfg.loss.kl_balance}")
