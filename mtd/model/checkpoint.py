"""Full agent checkpoints in the :mod:`mtd.records` codec (msgpack + CRC32, no pickle).

Layout of the encoded dict::

    format     "mtd-agent", version 1
    meta       {num_tasks, num_actions, image_shape, model: cfg.model as a dict, updates, seed}
    params     {"wm.<name>" | "actor.<name>" | "critic.<name>" | "slow_critic.<name>": array}
    optim      {"<model|actor|critic>": {"<index>": {"step", "exp_avg", "exp_avg_sq"}}}
    scaler     {name: {"scale", "growth_tracker"}} (fp16 only)
    rng        {"train", "act", "torch": uint8 arrays, "cuda": [...], "numpy": {...}}

Parameters and optimiser moments are stored as raw float32 in logical (contiguous) order and
loaded back into each parameter's own memory layout (channels_last conv weights included),
so a round trip is bit-exact at every precision. The file is written with
:func:`mtd.atomic.atomic_write_bytes` (temporary file beside the target, fsync,
``os.replace``, directory fsync): a crash leaves the old checkpoint or the new one, never a
torn file. The optimiser hyper-parameters come from the config of the loading agent.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from mtd import records
from mtd.atomic import atomic_write_bytes

if TYPE_CHECKING:  # pragma: no cover
    from mtd.model.agent import Agent

__all__ = ["save", "load", "check_file"]

FORMAT, VERSION = "mtd-agent", 1


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().contiguous().numpy().copy()


def _modules(agent: "Agent") -> dict[str, torch.nn.Module]:
    return {"wm": agent.wm, "actor": agent.actor, "critic": agent.critic,
            "slow_critic": agent.slow_critic}


def _meta_of(model_cfg, num_tasks: int, num_actions: int, image_shape) -> dict[str, Any]:
    model = {k: list(v) if isinstance(v, tuple) else v
             for k, v in dataclasses.asdict(model_cfg).items()}
    return {"num_tasks": int(num_tasks), "num_actions": int(num_actions),
            "image_shape": [int(s) for s in image_shape], "model": model}


def _meta(agent: "Agent") -> dict[str, Any]:
    return _meta_of(agent.cfg.model, agent.num_tasks, agent.num_actions, agent.image_shape)


def _encode_optim(opt: torch.optim.Optimizer) -> dict[str, dict[str, np.ndarray]]:
    state = opt.state_dict()["state"]
    return {str(i): {k: _np(v) if torch.is_tensor(v) else np.asarray(v) for k, v in s.items()}
            for i, s in state.items()}


_SCALER_INTS = ("growth_interval", "_growth_tracker")


def _scaler_state(state: dict[str, Any]) -> dict[str, Any]:
    """A GradScaler's state with its ints kept ints: ``growth_interval`` and the growth
    tracker as floats (as checkpoints before 2026-12-14 stored them) make the first
    ``update()`` after a load raise a TypeError."""
    return {k: int(v) if k in _SCALER_INTS else float(v) for k, v in state.items()}


def _moments_like_params(opt: torch.optim.Optimizer) -> None:
    """Gives each loaded moment its parameter's memory layout. ``load_state_dict`` keeps the
    contiguous layout of the decoded arrays, but the conv weights of a channels_last model
    are NHWC in memory, and fused Adam walks raw memory: on CPU it paired each weight element
    with another element's moments (a resumed run trained on scrambled Adam state), on CUDA
    its layout check refuses the step."""
    for group in opt.param_groups:
        for param in group["params"]:
            state = opt.state.get(param, {})
            for key, value in state.items():
                if (torch.is_tensor(value) and value.shape == param.shape
                        and value.stride() != param.stride()):
                    state[key] = torch.empty_like(param, dtype=value.dtype).copy_(value)


def _numpy_rng() -> dict[str, Any]:
    name, keys, pos, has_gauss, cached = np.random.get_state()
    return {"name": name, "keys": keys, "pos": int(pos), "has_gauss": int(has_gauss),
            "cached": float(cached)}


def save(agent: "Agent", path) -> None:
    path = Path(path)
    data = {
        "format": FORMAT,
        "version": VERSION,
        "meta": {**_meta(agent), "updates": int(agent.updates), "seed": agent.seed},
        "params": {f"{p}.{k}": _np(v) for p, mod in _modules(agent).items()
                   for k, v in mod.state_dict().items()},
        "optim": {name: _encode_optim(opt) for name, opt in agent.optimizers.items()},
        "rng": {
            "train": _np(agent.generator.get_state()),
            "act": _np(agent.act_generator.get_state()),
            "torch": _np(torch.get_rng_state()),
            "numpy": _numpy_rng(),
        },
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        data["rng"]["cuda"] = [_np(s) for s in torch.cuda.get_rng_state_all()]
    if agent.scalers:
        data["scaler"] = {k: _scaler_state(s.state_dict()) for k, s in agent.scalers.items()}
    atomic_write_bytes(path, records.encode(data))


def _check_meta(path: Path, data: Any, want: dict[str, Any]) -> None:
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise ValueError(f"checkpoint {str(path)!r} is not an MT-Dreamer agent checkpoint")
    if data.get("version") != VERSION:
        raise ValueError(f"checkpoint {str(path)!r} has format version {data.get('version')}; "
                         f"this code reads version {VERSION}")
    have = data["meta"]
    diffs = [f"{k}: checkpoint {have.get(k)!r} vs agent {want[k]!r}"
             for k in ("num_tasks", "num_actions", "image_shape") if have.get(k) != want[k]]
    diffs += [f"model.{k}: checkpoint {have['model'].get(k)!r} vs agent {v!r}"
              for k, v in want["model"].items() if have["model"].get(k) != v]
    if diffs:
        raise ValueError(f"checkpoint {str(path)!r} does not match this agent: "
                         + "; ".join(diffs))


def _layout(modules: dict[str, torch.nn.Module], optimized: dict[str, torch.nn.Module]):
    """``(params, optim)``: the shape and NumPy dtype name of every stored tensor of
    ``modules``, and per optimiser the shapes of its parameters in their order (as the
    optimiser numbers them)."""
    params = {f"{p}.{k}": (tuple(v.shape), str(v.dtype).removeprefix("torch."))
              for p, mod in modules.items() for k, v in mod.state_dict().items()}
    optim = {name: [tuple(q.shape) for q in mod.parameters()] for name, mod in optimized.items()}
    return params, optim


def _agent_layout(agent: "Agent"):
    return _layout(_modules(agent), {"model": agent.wm, "actor": agent.actor,
                                     "critic": agent.critic})


def _config_layout(model_cfg, num_tasks: int, num_actions: int, image_shape):
    """The layout of an agent of this model config, from its networks built on PyTorch's meta
    device (no memory, no initialisation)."""
    from mtd.config import Config
    from mtd.model.agent import build_networks

    with torch.device("meta"):
        wm, actor, critic = build_networks(Config(model=model_cfg), num_tasks, num_actions,
                                           tuple(image_shape))
    return _layout({"wm": wm, "actor": actor, "critic": critic, "slow_critic": critic},
                   {"model": wm, "actor": actor, "critic": critic})


_RNG_KEYS = ("train", "act", "torch")
_NUMPY_RNG_KEYS = ("name", "keys", "pos", "has_gauss", "cached")


def _check(path: Path, data: Any, meta: dict, layout, scalers=()) -> None:
    """Everything :func:`load` reads, checked before it changes anything: the meta, every
    tensor's presence and shape (and no tensor the agent lacks), every optimiser moment's
    shape, the random states and (fp16) the loss scalers."""
    _check_meta(path, data, meta)
    where = f"checkpoint {str(path)!r}"
    for key, name in (("updates", "update count"), ("seed", "seed")):
        value = data["meta"][key]
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise ValueError(f"{where}: its {name} is {value!r}, not a {name.split()[-1]}")
    want, optim_shapes = layout
    params = data["params"]
    for key, (shape, dtype) in want.items():
        if key not in params:
            raise ValueError(f"{where} lacks tensor {key!r}")
        _array(where, f"tensor {key!r}", params[key], dtype, shape, "the agent needs")
    extra = sorted(set(params) - set(want))
    if extra:
        raise ValueError(f"{where} has tensor(s) the agent lacks: {extra[:5]}")
    for name, shapes in optim_shapes.items():
        for i, state in data["optim"][name].items():
            idx = int(i) if str(i).isdigit() else -1
            if not 0 <= idx < len(shapes):
                raise ValueError(f"{where}: optimiser {name!r} has state for parameter {i!r}, "
                                 f"but it has parameters 0 to {len(shapes) - 1}")
            if not isinstance(state, dict) or set(state) != set(_ADAM_STATE):
                raise ValueError(f"{where}: optimiser {name!r} state of parameter {idx} holds "
                                 f"{sorted(state) if isinstance(state, dict) else state!r}, "
                                 f"not {list(_ADAM_STATE)}")
            for key, value in state.items():
                what = f"optimiser {name!r} state {key!r} of parameter {idx}"
                _array(where, what, value, "float32", () if key == "step" else shapes[idx],
                       "the parameter has" if key != "step" else "a step count needs")
    rng = data["rng"]
    size = torch.get_rng_state().numel()  # a CPU generator's state (train: CUDA's too)
    for key in _RNG_KEYS:
        value = rng[key]
        _array(where, f"random state {key!r}", value, "uint8", None, "")
        sizes = (size, _CUDA_STATE_SIZE) if key == "train" else (size,)
        if value.ndim != 1 or value.size not in sizes:
            raise ValueError(f"{where}: random state {key!r} has shape {value.shape}, a "
                             f"generator's state has {' or '.join(map(str, sizes))} bytes")
    n = rng["numpy"]
    ok = (n["name"] == "MT19937" and isinstance(n["keys"], np.ndarray)
          and n["keys"].dtype == np.uint32 and n["keys"].shape == (624,)
          and isinstance(n["pos"], int) and 0 <= n["pos"] <= 624
          and n["has_gauss"] in (0, 1) and isinstance(n["cached"], (int, float)))
    if not ok:
        raise ValueError(f"{where}: its NumPy random state is not an MT19937 state")
    stored = data.get("scaler", {})
    for key in scalers if stored else ():  # none stored (an fp32 / bf16 run resumed as fp16):
        if key not in stored:  # fresh scalers; some stored: load() fills every one
            raise ValueError(f"{where}: it has no loss scaler {key!r} (an fp16 agent has one)")
    for key, state in stored.items():  # every one, also in check_file (no agent there)
        _check_scaler(where, key, state)


_SCALER_KEYS = ("scale", "growth_factor", "backoff_factor", "growth_interval",
                "_growth_tracker")


def _check_scaler(where: str, key: str, state) -> None:
    """A GradScaler state: its five keys, finite numbers, the scale and factors positive, the
    interval and tracker whole counts (an inf interval or an empty state raised inside
    ``load_state_dict`` after every parameter had been overwritten)."""
    ok = isinstance(state, dict) and sorted(state) == sorted(_SCALER_KEYS) and all(
        isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
        for v in state.values())
    ok = ok and state["scale"] > 0 and state["growth_factor"] > 0 and state["backoff_factor"] > 0
    ok = ok and all(float(state[k]).is_integer() and state[k] >= 0 for k in _SCALER_INTS)
    if not ok:
        raise ValueError(f"{where}: loss scaler {key!r} is not a GradScaler state ({state!r}): "
                         f"it needs {', '.join(_SCALER_KEYS)} as finite numbers, the last two "
                         "whole counts")


_ADAM_STATE = ("step", "exp_avg", "exp_avg_sq")
_CUDA_STATE_SIZE = 16  # a CUDA (Philox) generator's state: seed and offset


def _array(where: str, what: str, value, dtype: str, shape, need: str) -> None:
    """``value`` must be a NumPy array of ``dtype`` (and ``shape`` unless None): a file with
    a valid checksum but other contents is refused before :func:`load` changes anything."""
    if not isinstance(value, np.ndarray) or value.dtype != np.dtype(dtype):
        got = value.dtype if isinstance(value, np.ndarray) else type(value).__name__
        raise ValueError(f"{where}: {what} is {got}, not {dtype}")
    if shape is not None and tuple(value.shape) != tuple(shape):
        raise ValueError(f"{where}: {what} has shape {tuple(value.shape)}, {need} "
                         f"{tuple(shape)}")


def _checked(path: Path, data: Any, meta: dict, layout, scalers=()) -> None:
    try:
        _check(path, data, meta, layout, scalers)
    except KeyError as exc:
        raise ValueError(f"checkpoint {str(path)!r} is malformed: missing {exc}") from None
    except (TypeError, AttributeError) as exc:  # e.g. "meta": 5 read "missing 'int' object..."
        raise ValueError(f"checkpoint {str(path)!r} is malformed: a section holds the wrong "
                         f"kind of value ({exc})") from None


def _tensor(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.array(a))  # writable copy of the decoded (read-only) view


def _read(path: Path) -> Any:
    if path.is_dir():
        raise ValueError(f"checkpoint {str(path)!r} is a directory, not a checkpoint file")
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {str(path)!r} does not exist")
    try:
        return records.decode(path.read_bytes())
    except records.RecordError as exc:
        raise ValueError(f"checkpoint {str(path)!r} is corrupt or truncated: {exc}") from None


def check_file(path, model_cfg, num_tasks: int, num_actions: int, image_shape) -> int:
    """Checks that ``path`` is an intact checkpoint (checksum, format) of an agent with this
    model config, K, action count and image shape, with everything :func:`load` reads (every
    tensor's and optimiser moment's shape, against networks built on the meta device, which
    costs no memory); returns its update count. Raises ``ValueError`` (``FileNotFoundError``
    when there is no file) naming what is wrong, as :func:`load` would, e.g. before a resumed
    run starts its actors."""
    path = Path(path)
    data = _read(path)
    meta = _meta_of(model_cfg, num_tasks, num_actions, image_shape)
    _checked(path, data, meta, _config_layout(model_cfg, num_tasks, num_actions, image_shape))
    return int(data["meta"]["updates"])


def load(agent: "Agent", path) -> None:
    """Loads ``path`` into ``agent``; a file that fails any check raises ``ValueError`` (or
    ``FileNotFoundError``) naming it, before anything of the agent has changed."""
    path = Path(path)
    data = _read(path)
    _checked(path, data, _meta(agent), _agent_layout(agent), tuple(agent.scalers or ()))
    params = data["params"]
    with torch.no_grad():
        for p, mod in _modules(agent).items():
            for k, v in mod.state_dict().items():
                v.copy_(_tensor(params[f"{p}.{k}"]))
    for name, opt in agent.optimizers.items():
        sd = opt.state_dict()
        stored = data["optim"].get(name, {})
        state = {}
        for i, s in stored.items():
            state[int(i)] = {k: _tensor(v) for k, v in s.items()}
        sd["state"] = state
        opt.load_state_dict(sd)
        _moments_like_params(opt)
    if agent.scalers and "scaler" in data:
        for k, s in agent.scalers.items():
            s.load_state_dict(_scaler_state(data["scaler"][k]))
    rng = data["rng"]
    train_state = _tensor(rng["train"])
    if train_state.numel() == agent.generator.get_state().numel():
        agent.generator.set_state(train_state)
    else:  # saved on the other device type (CPU's Mersenne state, CUDA's Philox)
        from mtd.model.agent import TRAIN_SEED_OFFSET

        updates = int(data["meta"]["updates"])
        agent.generator.manual_seed(int(data["meta"]["seed"]) + TRAIN_SEED_OFFSET + updates)
        warnings.warn(f"{path}: its training generator was saved on another device type "
                      f"than this agent's ({agent.device.type}); reseeded from the seed and "
                      "update count, so the run goes on but not bit for bit", RuntimeWarning,
                      stacklevel=3)
    agent.act_generator.set_state(_tensor(rng["act"]))
    torch.set_rng_state(_tensor(rng["torch"]))
    n = rng["numpy"]
    np.random.set_state((n["name"], np.array(n["keys"]), n["pos"], n["has_gauss"], n["cached"]))
    if "cuda" in rng and torch.cuda.is_available():
        for i, state in enumerate(rng["cuda"][:torch.cuda.device_count()]):
            torch.cuda.set_rng_state(_tensor(state), i)
    agent.updates = int(data["meta"]["updates"])
    agent.seed = int(data["meta"]["seed"])  # the run's, as the RNG states restored are
