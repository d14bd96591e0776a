"""The recurrent state-space model of MT-Dreamer (DreamerV2's RSSM with a task-conditioned
posterior, design section 7).

State: ``h`` (N, deter) from the GRU and ``z`` (N, stoch * classes), ``stoch`` one-hot
categoricals of ``classes`` classes each, flattened.

* transition: ``x = act(LN(W_z z_{t-1} + E_a[a_{t-1}]))``; ``h_t = GRU(x, h_{t-1})``
* prior p(z_t | h_t): ``MLP(h_t)`` with one hidden layer (no task input)
* posterior q(z_t | h_t, x_t, tau_t): ``W_o act(LN(W_h h_t + W_e embed_t + W_tau tau_t + b))``

The linear layers over concatenated inputs are stored as one layer per input, which is the same
function (``W [a, b] = W_a a + W_b b``) but lets :meth:`RSSM.observe` compute the parts that do not
depend on the recurrence (image embedding, task, previous action) for all B x L steps in one
batched product, so only the GRU and the posterior's ``W_h h`` / output layer run inside the
loop over time. The prior is evaluated after the loop, over all steps at once.

Sampling inverts the categorical CDF in float32 at uniforms drawn up front from an explicit
``torch.Generator``; gradients pass straight through (``onehot + probs - sg(probs)``).
"""

from __future__ import annotations

import torch
from torch import nn

from mtd.model import observe_loop
from mtd.model.fused import (norm_act, rollout_fusable, sample_index_bf16,
                             sample_onehot_bf16)
from mtd.model.nets import DeferredLinear, GRUCell, Linear, activation, norm_layer

__all__ = ["RSSM", "uniform", "sample_index", "sample_onehot"]


def uniform(shape, generator: torch.Generator | None, device=None) -> torch.Tensor:
    """Uniform [0, 1) float32 noise of ``shape`` drawn on the generator's device."""
    gdev = generator.device if generator is not None else torch.device("cpu")
    u = torch.rand(shape, generator=generator, device=gdev)
    return u.to(device) if device is not None else u


def sample_index(logits: torch.Tensor, u: torch.Tensor | None,
                 probs: torch.Tensor | None = None) -> torch.Tensor:
    """Indices sampled from categorical ``logits`` (..., C) by inverting the CDF at the
    uniforms ``u`` (...) in float32; ``u`` None gives the mode. (One uniform per categorical,
    32x fewer random numbers than the Gumbel-max trick.) ``probs``: softmax(logits) if known."""
    logits = logits.float()
    if u is None:
        return logits.argmax(-1)
    cdf = (torch.softmax(logits, -1) if probs is None else probs).cumsum(-1)
    index = torch.searchsorted(cdf, u[..., None].contiguous()).squeeze(-1)  # #{cdf < u}
    return index.clamp_(max=logits.shape[-1] - 1)


def sample_onehot(logits: torch.Tensor, u: torch.Tensor | None,
                  straight_through: bool = False) -> torch.Tensor:
    """One-hot samples (float32) of categorical ``logits`` (..., C), see :func:`sample_index`.

    With ``straight_through`` the result carries the gradient of the softmax probabilities
    (``onehot + probs - sg(probs)``).
    """
    probs = torch.softmax(logits.float(), -1) if straight_through else None
    index = sample_index(logits, u, None if probs is None else probs.detach())
    # one-hot as a comparison: the same 0/1 values as F.one_hot without its range check
    # (two .item() calls per call on CPU) and traceable by torch.compile
    classes = torch.arange(logits.shape[-1], device=index.device)
    onehot = (index[..., None] == classes).to(torch.float32)
    if straight_through:
        onehot = onehot + probs - probs.detach()
    return onehot


class RSSM(nn.Module):
    def __init__(self, deter: int, hidden: int, stoch: int, classes: int, embed: int,
                 num_tasks: int, num_actions: int, act: str = "elu", norm: str = "layer",
                 prior: bool = True):
        super().__init__()
        self.deter, self.hidden, self.stoch, self.classes = deter, hidden, stoch, classes
        self.num_actions = num_actions
        zdim = stoch * classes
        self.zdim = zdim
        # transition input: Linear([z, onehot(a)]) as a linear layer on z plus an embedding
        self.img_in_stoch = nn.Linear(zdim, hidden)
        self.img_in_action = nn.Embedding(num_actions, hidden)
        self.img_in_norm = norm_layer(norm, hidden)
        self.gru = GRUCell(hidden, deter)  # normalised whatever `norm` says, as DreamerV2's
        if prior:  # p(z | h); the acting policy (posterior only) leaves it out
            self.prior_hidden = nn.Linear(deter, hidden)
            self.prior_norm = norm_layer(norm, hidden)
            self.prior_out = nn.Linear(hidden, zdim)
        # posterior q(z | h, embed, tau): Linear([h, embed, tau]) split by input
        self.post_h = nn.Linear(deter, hidden, bias=False)
        self.post_embed = Linear(embed, hidden)  # wide input: see nets.Linear
        self.post_task = nn.Linear(num_tasks, hidden, bias=False)
        self.post_norm = norm_layer(norm, hidden)
        self.post_out = nn.Linear(hidden, zdim)
        self.act = activation(act)

    def reset_split(self) -> None:
        """Glorot init of the split layers with the fans of the single layer over the
        concatenated input that they implement (Keras' init in DreamerV2)."""
        for parts in ((self.img_in_stoch.weight, self.img_in_action.weight.t()),
                      (self.post_h.weight, self.post_embed.weight, self.post_task.weight)):
            fan_in = sum(w.shape[1] for w in parts)
            bound = (6.0 / (fan_in + parts[0].shape[0])) ** 0.5
            with torch.no_grad():
                for w in parts:
                    w.uniform_(-bound, bound)

    # -- pieces --------------------------------------------------------------------------------

    def initial(self, batch: int, device=None) -> tuple[torch.Tensor, torch.Tensor]:
        """Zero state ``(h, z)``: (batch, deter), (batch, zdim) float32."""
        return (torch.zeros(batch, self.deter, device=device),
                torch.zeros(batch, self.zdim, device=device))

    def action_input(self, action: torch.Tensor, keep: torch.Tensor | None = None):
        """Action part of the transition input: (...,) int64 -> (..., hidden); ``keep`` (...)
        zeroes it (the previous action of a reset state)."""
        out = self.img_in_action(action)
        return out if keep is None else out * keep[..., None]

    def transition(self, h: torch.Tensor, z: torch.Tensor, a_in: torch.Tensor,
                   loop: dict | None = None) -> torch.Tensor:
        """``h_t = GRU(act(LN(W_z z + a_in)), h_{t-1})``: (N, deter). ``loop``: the
        :class:`DeferredLinear` replacements of :meth:`loop_linears`."""
        loop = loop or {}
        return self.transition_from(h, loop.get("img_in_stoch", self.img_in_stoch)(z) + a_in,
                                    loop)

    def transition_from(self, h: torch.Tensor, pre: torch.Tensor,
                        loop: dict | None = None) -> torch.Tensor:
        """:meth:`transition` from the transition input's pre-activation ``pre`` =
        ``W_z z + a_in`` (N, hidden), however it was computed."""
        x = norm_act(self.img_in_norm, self.act, pre)
        return self.gru(x, h, (loop or {}).get("gru"))

    def loop_linears(self, dtype: torch.dtype) -> dict[str, DeferredLinear]:
        """Deferred-gradient versions of the linear layers used inside the observe loop."""
        return {"img_in_stoch": DeferredLinear(self.img_in_stoch, dtype),
                "gru": DeferredLinear(self.gru.linear, dtype),
                "post_h": DeferredLinear(self.post_h, dtype),
                "post_out": DeferredLinear(self.post_out, dtype)}

    def prior_logits(self, h: torch.Tensor) -> torch.Tensor:
        """p(z | h): (..., deter) -> logits (..., stoch, classes)."""
        x = norm_act(self.prior_norm, self.act, self.prior_hidden(h))
        return self.prior_out(x).unflatten(-1, (self.stoch, self.classes))

    def posterior_input(self, embed: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        """The non-recurrent part of the posterior's first layer:
        (..., E), (..., K) -> (..., hidden)."""
        return self.post_embed(embed) + self.post_task(task)

    def posterior_logits(self, h: torch.Tensor, post_in: torch.Tensor,
                         loop: dict | None = None) -> torch.Tensor:
        """q(z | h, x, tau) from ``h`` (N, deter) and :meth:`posterior_input` (N, hidden)."""
        loop = loop or {}
        x = norm_act(self.post_norm, self.act, loop.get("post_h", self.post_h)(h) + post_in)
        return loop.get("post_out", self.post_out)(x).unflatten(-1, (self.stoch, self.classes))

    def sample(self, logits: torch.Tensor, noise: torch.Tensor | None,
               straight_through: bool = False, compact: bool = False) -> torch.Tensor:
        """(N, stoch, classes) logits, (N, stoch) uniforms -> flat one-hot z (N, zdim) float32.
        ``compact``: the one-hot may come in the logits' bf16 instead (exact for 0/1), straight
        from :func:`mtd.model.fused.sample_onehot_bf16` where that applies (a rollout without
        autograd: the imagination)."""
        if (compact and not straight_through and noise is not None
                and rollout_fusable(logits)):
            return sample_onehot_bf16(logits, noise)
        return sample_onehot(logits, noise, straight_through).flatten(-2)

    def sample_indices(self, logits: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """The classes that :meth:`sample` one-hot encodes, (N, stoch) int32, for a rollout
        without autograd (the same samples: :func:`mtd.model.fused.sample_index_bf16` where
        :meth:`sample` takes its kernel, else :func:`sample_index`)."""
        if rollout_fusable(logits):
            return sample_index_bf16(logits, noise)
        return sample_index(logits, noise).to(torch.int32)

    # -- sequences -----------------------------------------------------------------------------

    def observe_step(self, h: torch.Tensor, z: torch.Tensor, keep: torch.Tensor | None,
                     a_in: torch.Tensor, post_in: torch.Tensor, noise: torch.Tensor | None,
                     loop: dict | None = None):
        """One step of the posterior loop: the state reset where ``keep`` (N, 1) is 0 (None:
        no reset), the transition, the posterior and its straight-through sample. Returns
        ``(h, z, logits)``. ``run.compile`` compiles it into one graph per step
        (:meth:`mtd.model.worldmodel.WorldModel.compile`), always with ``keep`` (``x * 1`` is
        ``x``) and without ``loop``."""
        if keep is not None:
            h, z = h * keep, z * keep
        h = self.transition(h, z, a_in, loop)
        lg = self.posterior_logits(h, post_in, loop)
        return h, self.sample(lg, noise, straight_through=True), lg

    def observe(self, embed: torch.Tensor, action: torch.Tensor, is_first: torch.Tensor,
                task: torch.Tensor, noise: torch.Tensor, step=None):
        """Posterior states of a batch of sequences.

        embed (B, L, E), action (B, L) int64 (the action that led to step t), is_first (B, L)
        bool, task (B, L, K) float, noise (L, B, stoch) uniforms or None (the modes). The
        state starts at zero and is reset to zero (with the previous action) wherever
        ``is_first``; every sequence's first step counts as one (zero state *and* zero
        previous action, as DreamerV2, whose replay marks ``is_first[0]`` of every sampled
        sequence): a window from inside an episode starts as if the episode started there.
        With autograd on, :mod:`mtd.model.observe_loop` computes the loop where it applies
        (a CPU model with DreamerV2's LayerNorm and ELU); elsewhere ``step``, a compiled
        :meth:`observe_step` (``run.compile``), if given, runs every step after the first; the
        PyTorch ops of :meth:`observe_step` are the reference both are tested against.
        Returns h (B, L, deter), z (B, L, zdim) with straight-through gradients, and the
        posterior logits (B, L, stoch, classes).
        """
        B, L = action.shape
        keep = (~is_first).to(torch.float32)  # (B, L)
        keep[:, 0] = 0.0  # every window starts afresh (see above)
        loop = None
        if torch.is_grad_enabled() and self.gru.linear.weight.requires_grad:
            dev = embed.device.type
            dtype = (torch.get_autocast_dtype(dev) if torch.is_autocast_enabled(dev)
                     else self.gru.linear.weight.dtype)
            if observe_loop.applies(self, embed, dtype):  # the same loop, hand-differentiated
                return observe_loop.observe(self, self.posterior_input(embed, task),
                                            self.action_input(action, keep), keep, noise, dtype)
            if step is None:
                loop = self.loop_linears(dtype)
        else:
            step = None  # compiled for training
        # Per-step views via unbind: its backward stacks the L gradients once, where indexing
        # [t] would add a zero-padded (L, B, hidden) gradient per step (O(L^2) traffic).
        post_in = self.posterior_input(embed, task).transpose(0, 1).unbind(0)  # L x (B, hidden)
        a_in = self.action_input(action, keep).transpose(0, 1).unbind(0)  # L x (B, hidden)
        keep_t = keep.transpose(0, 1)[..., None].unbind(0)  # L x (B, 1)
        # steps where some window resets (a host sync; the compiled step resets at every one)
        resets = [True] * L if step is not None else is_first.any(0).tolist()
        noise = [None] * L if noise is None else noise.unbind(0)  # None: posterior modes
        h, z = self.initial(B, embed.device)
        hs, zs, logits = [], [], []
        for t in range(L):
            k = keep_t[t] if t > 0 and resets[t] else None
            if step is not None and t > 0:  # step 0, from a state without gradient: eager
                h, z, lg = step(h, z, k, a_in[t], post_in[t], noise[t])
            else:
                h, z, lg = self.observe_step(h, z, k, a_in[t], post_in[t], noise[t], loop)
            hs.append(h)
            zs.append(z)
            logits.append(lg)
        return (torch.stack(hs, 1), torch.stack(zs, 1), torch.stack(logits, 1))
