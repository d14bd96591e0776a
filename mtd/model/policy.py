"""Acting: the actor-side networks (encoder, RSSM posterior step, actor) and :class:`Policy`.

One step for a batch of B envs, given the observation x_t and the carried state
``(h_{t-1}, z_{t-1}, a_{t-1})``:

    h_t = GRU(h_{t-1}, [z_{t-1}, a_{t-1}])     (state and action zeroed where is_first)
    z_t ~ q(z | h_t, embed(x_t), tau_t)         (the mode when greedy and run.eval_state_mean)
    a_t ~ pi(a | h_t, z_t, tau_t)               (the mode when greedy)

Greedy acting (evaluation) is DreamerV2's: the actor's mode on a sampled latent
(``eval_state_mean: False`` there and in ``run.eval_state_mean`` here); with
``run.eval_state_mean: true`` the latent is the posterior's mode too, which makes greedy
acting deterministic.

The carried action a_{t-1} is the one the record stores at step t, matching the world
model's training convention (the action stored at step t is the one that
led to x_t). Acting runs without autograd, with the networks under the agent's precision policy
(bf16 autocast for large models on AMX / AVX-512-BF16 CPUs, as training) and the carried state,
sampling and probabilities in float32. The caller owns the state: an opaque dict of tensors,
``None`` for "all envs start now".

Env actors build a :class:`Policy` (no decoder, prior, critic or optimisers) and feed it
:meth:`mtd.model.Agent.get_weights`.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np
import torch
from torch import nn

from mtd.config import Config
from mtd.model.nets import MLP, Encoder, init_weights, set_conv_memory_format
from mtd.model.precision import Precision, resolve_precision
from mtd.model.rssm import RSSM, sample_index, uniform
from mtd.model.worldmodel import preprocess_images

__all__ = ["Policy", "policy_step", "actor_side_state", "ACT_SEED_OFFSET", "build_actor"]

ACT_SEED_OFFSET = 2  # acting generator seed = seed + this, in Agent and Policy alike
VERSION_KEY = "_version"  # get_weights() carries the learner's update count under this key


def build_actor(cfg: Config, num_tasks: int, num_actions: int) -> MLP:
    m = cfg.model
    return MLP(m.deter + m.stoch * m.classes + num_tasks, num_actions, m.mlp_layers,
               m.mlp_units, m.act, m.norm)


def actor_side_state(encoder: nn.Module, rssm: RSSM, actor: nn.Module) -> dict[str, torch.Tensor]:
    """The actor-side parameters by name (``encoder.``, ``rssm.`` without the prior, ``actor.``)."""
    out = {}
    for prefix, mod in (("encoder", encoder), ("rssm", rssm), ("actor", actor)):
        for key, value in mod.state_dict().items():
            if prefix == "rssm" and key.startswith("prior_"):
                continue
            out[f"{prefix}.{key}"] = value
    return out


def to_tensor(x, dtype, device) -> torch.Tensor:
    """A numpy array (or array-like) as a tensor of ``dtype`` on ``device``, without copying
    where possible (read-only arrays, e.g. decoded records, are copied)."""
    arr = np.asarray(x, dtype=dtype)
    if not arr.flags.writeable:
        arr = arr.copy()
    return torch.from_numpy(arr).to(device)


def check_obs(obs: Mapping[str, np.ndarray], state: dict | None,
              image_shape: tuple[int, int, int], num_tasks: int) -> None:
    """Refuses, with a ValueError naming the key, what ``policy_step`` would otherwise cast or
    broadcast into wrong actions without a word: an image that is not (B, H, W, C) of the
    model's size and an integer type in [0, 255] (a float image in [0, 1] became all zeros,
    66 x 66 images passed the conv stack), a task that is not (B, K) one-hot (all-zero, NaN),
    an ``is_first`` that is not (B,) of 0 / 1, a carried state of another batch size (a state
    of 1 env was broadcast to all B)."""
    for key in ("image", "task", "is_first"):
        if key not in obs:
            raise ValueError(f"policy obs lacks {key!r}; it needs 'image' (B, H, W, C) uint8, "
                             "'task' (B, K) one-hot and 'is_first' (B,) bool")
    image, task, first = (np.asarray(obs[k]) for k in ("image", "task", "is_first"))
    if image.ndim != 4 or tuple(image.shape[1:]) != tuple(image_shape):
        raise ValueError(f"policy obs 'image' has shape {image.shape}, the model needs "
                         f"(B, {', '.join(map(str, image_shape))})")
    if image.dtype.kind not in "iu" or (image.dtype != np.uint8 and image.size
                                        and (image.min() < 0 or image.max() > 255)):
        raise ValueError(f"policy obs 'image' must be uint8 pixels in [0, 255], got "
                         f"{image.dtype}" + ("" if image.dtype.kind in "iu" else
                                             " (a float image would be cast, not scaled)"))
    B = image.shape[0]
    if task.shape != (B, num_tasks):
        raise ValueError(f"policy obs 'task' has shape {task.shape}, the model needs "
                         f"({B}, {num_tasks}): B envs' one-hot of K={num_tasks} tasks")
    if task.dtype.kind not in "biuf" or not (((task == 0) | (task == 1)).all()
                                              and (task.sum(-1) == 1).all()):
        raise ValueError("policy obs 'task' must be one-hot in every row (one 1, the rest 0)")
    if first.shape != (B,) or first.dtype.kind not in "biu" or not (
            first.dtype == np.bool_ or ((first == 0) | (first == 1)).all()):
        raise ValueError(f"policy obs 'is_first' must be ({B},) bool (or integers 0 / 1), got "
                         f"shape {first.shape} {first.dtype}")
    if state is not None:
        for key in ("deter", "stoch", "action"):
            if key not in state:
                raise ValueError(f"policy state lacks {key!r}: pass the state the last call "
                                 "returned, or None when all envs start")
            if state[key].shape[0] != B:
                raise ValueError(f"policy state {key!r} is for {state[key].shape[0]} envs, the "
                                 f"obs for {B}: pass None, or the state of these envs")


@torch.no_grad()
def policy_step(encoder: nn.Module, rssm: RSSM, actor: nn.Module, obs: Mapping[str, np.ndarray],
                state: dict | None, greedy: bool, generator: torch.Generator,
                device: torch.device, precision: Precision | None = None,
                state_mean: bool = False) -> tuple[np.ndarray, dict]:
    """One acting step (see the module docstring). Returns actions (B,) int64 and the state.
    ``greedy``: the actor's mode; ``greedy and state_mean``: the posterior's mode as well."""
    check_obs(obs, state, encoder.image_shape, rssm.post_task.in_features)
    image = to_tensor(obs["image"], np.uint8, device)
    task = to_tensor(obs["task"], np.float32, device)
    first = to_tensor(obs["is_first"], np.bool_, device)
    B = image.shape[0]
    if state is None:
        h, z = rssm.initial(B, device)
        prev = torch.zeros(B, dtype=torch.int64, device=device)
        first = torch.ones_like(first)
    else:
        h, z, prev = state["deter"], state["stoch"], state["action"]
    keep = (~first).float()
    # a select, not a product: NaN * 0 is NaN, so a state made by bad weights outlived every
    # later reset and every good set of weights
    h = torch.where(first[:, None], torch.zeros((), dtype=h.dtype, device=device), h)
    z = torch.where(first[:, None], torch.zeros((), dtype=z.dtype, device=device), z)
    with precision.autocast() if precision is not None else torch.autocast("cpu", enabled=False):
        embed = encoder(preprocess_images(image, channels_last=True))
        h = rssm.transition(h, z, rssm.action_input(prev, keep)).float()
        logits = rssm.posterior_logits(h, rssm.posterior_input(embed, task)).float()
        noise = None if greedy and state_mean else uniform(logits.shape[:-1], generator, device)
        z = rssm.sample(logits, noise).float()
        logits_a = actor(torch.cat([h, z, task], -1)).float()
    action = sample_index(logits_a, None if greedy else uniform((B,), generator, device))
    return action.cpu().numpy().astype(np.int64), {"deter": h, "stoch": z, "action": action}


class Policy:
    """The acting networks on the CPU, for env actors.

    ``Policy(cfg, num_tasks, num_actions, image_shape, seed)``; ``set_weights`` takes
    :meth:`mtd.model.Agent.get_weights`; ``policy(obs, state, greedy)`` acts exactly as
    ``Agent.policy`` does with the same weights (and, sampling, the same seed and call
    sequence), bit for bit, also under bf16, where the Policy keeps its matrix weights in bf16
    (:func:`store_products_in`). ``version`` is the learner update count of the loaded
    weights (-1: none).
    """

    def __init__(self, cfg: Config, num_tasks: int, num_actions: int,
                 image_shape=(64, 64, 3), seed: int = 0):
        m = cfg.model
        self.device = torch.device("cpu")
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.encoder = Encoder(image_shape, m.cnn_depth, m.encoder_kernels, m.act, m.norm)
            self.rssm = RSSM(m.deter, m.hidden, m.stoch, m.classes, self.encoder.out_dim,
                             num_tasks, num_actions, m.act, m.norm, prior=False)
            self.actor = build_actor(cfg, num_tasks, num_actions)
            for mod in (self.encoder, self.rssm, self.actor):
                init_weights(mod)
                mod.eval()
            self.rssm.reset_split()
        self.generator = torch.Generator("cpu").manual_seed(seed + ACT_SEED_OFFSET)
        # a CPU copy of a learner that runs fp16 on its GPU acts as ``auto`` does on this CPU
        # (fp16 autocast is CUDA's; it was a ValueError in every env actor)
        name = "auto" if cfg.run.precision == "fp16" else cfg.run.precision
        self.precision = resolve_precision(name, self.device, cfg.model)
        self.state_mean = cfg.run.eval_state_mean
        if self.precision.dtype is not None:
            store_products_in(self.precision, self.encoder, self.rssm, self.actor)
        self.version = -1

    def state_keys(self) -> dict[str, torch.Tensor]:
        """The actor-side parameters by name (16-bit for the products under a 16-bit
        precision, see :func:`store_products_in`)."""
        return actor_side_state(self.encoder, self.rssm, self.actor)

    def set_weights(self, weights: Mapping[str, np.ndarray]) -> None:
        """Loads actor-side weights (from ``Agent.get_weights``); sets :attr:`version`."""
        version = load_actor_side(self.state_keys(), weights)  # checked before any copy
        if version is not None:
            self.version = version

    def __call__(self, obs: Mapping[str, np.ndarray], state: dict | None,
                 greedy: bool = False) -> tuple[np.ndarray, dict]:
        return policy_step(self.encoder, self.rssm, self.actor, obs, state, greedy,
                           self.generator, self.device, self.precision, self.state_mean)


def store_products_in(precision: Precision, *modules: nn.Module) -> None:
    """Keeps the weights and biases of the linear and convolution layers of ``modules`` in
    the autocast dtype of ``precision`` (convolution weights in its memory format), in place.

    Autocast casts float32 weights to 16 bits at every call; with weights that only change on
    ``set_weights`` that cast is wasted work (over half of a paper-size acting step on this
    CPU, docs/benchmarks.md). Storing them in the autocast dtype makes autocast's cast a no-op
    and gives bit-identical results, since :func:`load_actor_side`'s ``copy_`` rounds exactly
    as autocast's cast does. LayerNorms, the action embedding and everything autocast runs in
    float32 keep float32 parameters. Convolution weights take the precision's memory format,
    as in the world model (:func:`mtd.model.nets.set_conv_memory_format`).
    """
    for mod in modules:
        for layer in mod.modules():
            if isinstance(layer, (nn.Linear, nn.Conv2d)):
                layer.to(precision.dtype)
    set_conv_memory_format(precision.memory_format, *modules)


def weights_version(weights: Mapping[str, np.ndarray]) -> int | None:
    """The update count ``weights`` carry (``_version``), or None; a version that is not one
    integer is a ValueError."""
    if VERSION_KEY not in weights:
        return None
    v = np.asarray(weights[VERSION_KEY])
    if v.ndim != 0 or v.dtype.kind not in "iu" or int(v) < 0:
        raise ValueError(f"weights' {VERSION_KEY} must be one integer >= 0, got {v!r}")
    return int(v)


def load_actor_side(target: dict[str, torch.Tensor],
                    weights: Mapping[str, np.ndarray]) -> int | None:
    """Copies ``weights`` into the tensors of ``target`` (same names and shapes, float arrays
    whose values are finite in float32), in place, and returns their :func:`weights_version`;
    anything else is a ValueError before a tensor changes. A diverged learner's NaN weights
    made every env act with the last action (the sampler's clamp on NaN logits) while the
    episodes looked valid."""
    version = weights_version(weights)
    missing = sorted(set(target) - set(weights))
    if missing:
        raise ValueError(f"weights lack {len(missing)} actor-side tensor(s), e.g. {missing[:3]}")
    unknown = sorted(set(weights) - set(target) - {VERSION_KEY})
    if unknown:
        raise ValueError(f"weights have unknown tensor(s) {unknown[:3]}")
    for key, dst in target.items():
        src = np.asarray(weights[key])
        if tuple(src.shape) != tuple(dst.shape):
            raise ValueError(f"weight {key!r} has shape {tuple(src.shape)}, the policy needs "
                             f"{tuple(dst.shape)} (different model config?)")
        if src.dtype.kind != "f":  # ints, bools, strings: the float32 cast took them silently
            raise ValueError(f"weight {key!r} is {src.dtype}, not a float array")
    limit = np.finfo(np.float32).max
    for key in target:  # on the sources: no second copy of the weights
        src = np.asarray(weights[key])
        if not (np.isfinite(src).all() and (src.dtype.itemsize <= 4 or src.size == 0
                                            or np.abs(src).max() <= limit)):
            raise ValueError(f"weight {key!r} holds non-finite values (NaN or inf, or beyond "
                             "float32's range): a diverged learner?")
    with torch.no_grad():
        for key, dst in target.items():
            dst.copy_(torch.from_numpy(np.array(weights[key], dtype=np.float32)))  # to dst.dtype
    return version
