"""Behaviour learning in imagination: the task-conditioned actor and critic (design section 7).

From every unmasked posterior state (stop-gradient) the prior rolls out H steps with actions
from the actor pi(a | h, z, tau), the window's label tau held fixed. Indexing follows
DreamerV2 (state 0 is the replay state, action t is taken in state t and leads to state t+1):

* rewards ``r_t`` = reward head mean at state t, discounts ``d_t = gamma * P(cont | state t)``
  with ``d_0 = gamma * cont`` of the replay state (its real continue flag);
* slow-critic values ``v_t``; lambda-returns ``R_t`` for t < H bootstrapped from ``v_H``;
* weights ``w_t = prod_{k<t} d_k`` (stop-gradient);
* actor (states 0..H-2): REINFORCE, ``-w_t (log pi(a_t | s_t) sg(R_{t+1} - v_t) + eta H_t)``:
  the return credited to ``a_t`` is that of the state it leads to;
* critic (states 0..H-1): ``w_t * 0.5 (v(s_t) - sg(R_t))^2``.

The rollout runs without autograd; the actor and critic are then evaluated with gradients on
all stored states in one batch each.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.profiler import record_function

from mtd.config import Config
from mtd.model import losses as L
from mtd.model import fused
from mtd.model.nets import MLP, OneHotLinear, OneHotStates, PackedLinear, packable
from mtd.model.rssm import sample_index, uniform
from mtd.model.worldmodel import WorldModel

__all__ = ["imagine", "imagine_and_losses", "imagine_step"]


def imagine_step(rssm: nn.Module, policy: nn.Module, x: torch.Tensor, h: torch.Tensor,
                 z: torch.Tensor, u: torch.Tensor, dtype: torch.dtype, loop: dict | None = None):
    """One step of the rollout: the action sampled from ``policy`` at the state ``x``
    (``[h, z, tau]``), then the prior's next ``(h, z)``; ``u`` (N, stoch + 1) uniforms.
    Returns ``(action, h, z)``. What ``run.compile`` compiles into one graph."""
    a = sample_index(policy(x), u[:, -1])
    # the action input in the compute dtype, so that LayerNorm + ELU sees one dtype
    h = rssm.transition(h, z, rssm.action_input(a).to(dtype), loop)
    return a, h, rssm.sample(rssm.prior_logits(h), u[:, :-1], compact=True)


def onehot_index(z: torch.Tensor, classes: int) -> torch.Tensor | None:
    """The classes (N, stoch) int32 of flat one-hot categoricals z (N, stoch * classes), or
    None where z is not one-hot (to within 1e-6: a straight-through sample ``(onehot + p) - p``
    is 1 to within a float32 rounding)."""
    zc = z.detach().float().unflatten(-1, (-1, classes))
    index = zc.argmax(-1)
    onehot = (index[..., None] == torch.arange(classes, device=z.device)).float()
    if not bool(((zc - onehot).abs() <= 1e-6).all()):
        return None
    return index.to(torch.int32)


def onehot_applies(wm: WorldModel, actor: nn.Module, h: torch.Tensor, dtype: torch.dtype,
                   step) -> bool:
    """Whether :func:`imagine` keeps the states as :class:`OneHotStates`: eager (no compiled
    ``step``), a plain :class:`MLP` actor (not a subclass), a one-hot block per step
    (starts x stoch x classes) of at least :data:`mtd.model.fused.MIN_ELEMENTS` elements
    (below that the kernels' launch costs outweigh the products they save: the test preset's
    update was 3 % slower, the laptop preset's, at the threshold, 1 % faster), and
    :func:`mtd.model.fused.onehot_fusable` for the compute dtype on ``h``'s device (CPU bf16
    or float32 with numba; ``MTD_ONEHOT_GATHER=0`` opts out)."""
    return (step is None and type(actor) is MLP
            and h.shape[0] * wm.rssm.zdim >= fused.MIN_ELEMENTS
            and type(wm.rssm.img_in_stoch) is nn.Linear
            and fused.onehot_fusable(torch.empty(0, dtype=dtype, device=h.device)))


@torch.no_grad()
def imagine(wm: WorldModel, actor: nn.Module, h: torch.Tensor, z: torch.Tensor,
            task: torch.Tensor, horizon: int, generator: torch.Generator | None,
            dtype: torch.dtype, step=None) -> tuple[torch.Tensor | OneHotStates, torch.Tensor]:
    """Prior rollout of ``horizon`` steps from ``(h, z)`` with actions from the actor.

    h (N, deter), z (N, zdim), task (N, K). Returns the states as actor/critic inputs
    ``[h, z, tau]`` (H+1, N, deter + zdim + K) in ``dtype`` (the compute dtype: what autocast
    would cast them to), the replay state at index 0, and the actions (H, N) int64, action t
    taken in state t. The recurrent state itself stays float32 between steps. Written into
    one preallocated buffer: no concatenations, and the heads read it in place. ``step``: a
    compiled :func:`imagine_step` (``run.compile``) for each step, else the plain one.

    Where :func:`onehot_applies` (and z is one-hot) the states come as
    :class:`OneHotStates` instead (``[h, tau]`` and z's classes; ``.full()`` is the tensor
    above up to the products' roundings): every product with a one-hot z (the transition's
    ``W_z z`` and the first layers of the actor, critic and heads, :class:`OneHotLinear`)
    reads S weight rows instead of multiplying S C columns (docs/model.md, item 28).
    """
    rssm = wm.rssm
    N, D = h.shape
    Z, K = z.shape[1], task.shape[1]
    index0 = onehot_index(z, rssm.classes) if onehot_applies(wm, actor, h, dtype, step) else None
    if index0 is not None:
        return _imagine_onehot(wm, actor, h, index0, task, horizon, generator, dtype)
    inp = torch.empty(horizon + 1, N, D + Z + K, dtype=dtype, device=h.device)
    inp[:, :, D + Z:] = task
    inp[0, :, :D], inp[0, :, D:D + Z] = h, z
    noise = uniform((horizon, N, rssm.stoch + 1), generator, h.device)
    policy, loop = actor, None
    if step is None and packable(inp) and isinstance(actor, MLP):  # weights packed once
        policy, loop = actor.packed(N), {"gru": PackedLinear(rssm.gru.linear, N)}
    actions = []
    step = imagine_step if step is None else step  # compiled: loop is None (nothing packed)
    for t in range(horizon):
        a, h, z = step(rssm, policy, inp[t], h, z, noise[t], dtype, loop)
        inp[t + 1, :, :D], inp[t + 1, :, D:D + Z] = h, z
        actions.append(a)
    return inp, torch.stack(actions)


def _imagine_onehot(wm: WorldModel, actor: MLP, h: torch.Tensor, index0: torch.Tensor,
                    task: torch.Tensor, horizon: int, generator: torch.Generator | None,
                    dtype: torch.dtype) -> tuple[OneHotStates, torch.Tensor]:
    """:func:`imagine` with the states kept as :class:`OneHotStates`: the same noise and
    sampler (:meth:`RSSM.sample_indices`), the products with z as weight-row sums. In float32
    the samples are the tensor rollout's; in bf16 they follow other roundings of h, so a few
    differ (docs/model.md, item 28)."""
    rssm = wm.rssm
    N, D = h.shape
    K, S = task.shape[1], rssm.stoch
    dense = torch.empty(horizon + 1, N, D + K, dtype=dtype, device=h.device)
    dense[:, :, D:] = task
    dense[0, :, :D] = h
    index = torch.empty(horizon + 1, N, S, dtype=torch.int32, device=h.device)
    index[0] = index0
    noise = uniform((horizon, N, S + 1), generator, h.device)
    states = OneHotStates(dense, index, D, rssm.classes)
    policy = actor.on_onehot(states[0], rows=N)
    img_in = OneHotLinear(rssm.img_in_stoch, 0, rssm.zdim, rssm.zdim, dtype)
    loop = {"gru": PackedLinear(rssm.gru.linear, N)} if packable(dense) else None
    actions = []
    for t in range(horizon):
        u = noise[t]
        a = sample_index(policy(states[t]), u[:, -1])
        pre = rssm.action_input(a).to(dtype)
        pre = pre if img_in.bias is None else pre + img_in.bias
        h = rssm.transition_from(h, fused.gather_add(pre, index[t], img_in.wz), loop)
        index[t + 1] = rssm.sample_indices(rssm.prior_logits(h), u[:, :-1])
        dense[t + 1, :, :D] = h
        actions.append(a)
    return states, torch.stack(actions)


def _heads(mlp: nn.Module, inp, width: int | None = None) -> torch.Tensor:
    """``mlp`` on the imagined states ``inp`` (a tensor or :class:`OneHotStates`), reading
    its first ``width`` columns (None: all). A network that is not a plain :class:`MLP` gets
    the one-hot tensor."""
    if isinstance(inp, OneHotStates):
        if type(mlp) is MLP:
            return mlp.on_onehot(inp, width)
        inp = inp.full()
    return mlp(inp) if width is None else mlp.on_prefix(inp, width)


def imagine_and_losses(wm: WorldModel, actor: nn.Module, critic: nn.Module,
                       slow_critic: nn.Module, h: torch.Tensor, z: torch.Tensor,
                       task: torch.Tensor, cont: torch.Tensor, cfg: Config,
                       generator: torch.Generator | None, precision, step=None):
    """Imagination from N start states and the actor and critic losses.

    h (N, deter), z (N, zdim), task (N, K) label, cont (N,) real continue flag of the start;
    ``precision`` a :class:`mtd.model.precision.Precision`; ``step`` see :func:`imagine`. Returns
    ``(actor_loss, critic_loss, metrics)``.
    """
    b = cfg.behavior
    H = b.horizon
    F = h.shape[1] + z.shape[1]
    with record_function("mtd/imagine"), torch.no_grad(), precision.autocast():
        inp, actions = imagine(wm, actor, h, z, task, H, generator,
                               precision.dtype or torch.float32, step)
        # the heads on [h, z] read the [h, z, tau] buffer whole (zero weights for tau)
        reward = _heads(wm.reward, inp, F).squeeze(-1).float()
        cont_prob = torch.sigmoid(_heads(wm.cont, inp, F).squeeze(-1).float())
        value = _heads(slow_critic, inp).squeeze(-1).float()
    with record_function("mtd/actor_critic_forward"):
        discount = b.discount * torch.cat([cont[None].float(), cont_prob[1:]], 0)
        target = L.lambda_return(reward[:-1], value[:-1], discount[:-1], value[-1], b.lambda_)
        weight = L.cumulative_weights(discount)  # (H+1, N)
        with precision.autocast():
            logits = _heads(actor, inp[:-2])  # (H-1, N, A)
            v = _heads(critic, inp[:-1]).squeeze(-1)  # (H, N)
    advantage = target[1:] - value[:-2]
    actor_loss, entropy = L.actor_loss(logits, actions[:-1], advantage, weight[:-2],
                                       b.actor_entropy)
    critic_loss = L.critic_loss(v, target, weight[:-1])
    with torch.no_grad():
        metrics = {
            "actor_loss": actor_loss.detach(),
            "critic_loss": critic_loss.detach(),
            "actor_entropy": entropy.mean(),
            "imag_return": target[0].mean(),
            "imag_reward": reward[1:].mean(),
            "imag_value": value.mean(),
            "imag_cont": cont_prob[1:].mean(),
            "critic_value": v.float().mean(),
        }
    return actor_loss, critic_loss, metrics
