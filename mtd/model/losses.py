"""Pure loss functions of MT-Dreamer (paper section 3.1, design sections 6-7).

Every function takes and returns tensors, has no state, and computes in float32 (inputs of
other dtypes are upcast). Shapes: B batch, L sequence length, S categoricals, C classes,
H imagination horizon, N imagination starts, K tasks.

Constant terms of the log-likelihoods (``0.5 * log(2 pi)`` per Gaussian dimension) are left
out: they change no gradient, and they would swamp the image loss's scale (12288 pixels).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = [
    "masked_mean",
    "image_nll",
    "gaussian_nll",
    "bernoulli_nll",
    "categorical_nll",
    "categorical_kl",
    "kl_balance",
    "lambda_return",
    "cumulative_weights",
    "actor_loss",
    "critic_loss",
]


def masked_mean(value: torch.Tensor, weight: torch.Tensor,
                per: torch.Tensor | None = None) -> torch.Tensor:
    """``sum(weight * value) / max(sum(per), 1)``: value, weight, per (...) -> ().

    ``per`` (default: ``weight``) says what the sum is a mean over: the world model's
    task-dependent terms are weighted by ``mask`` but averaged over the real steps
    (``valid``), like the image and KL terms, so that every term of the loss is a sum over
    the same steps divided by the same count. A weight of 0 removes a step exactly (its
    value, even a large one, never enters).
    """
    value, weight = value.float(), weight.float()
    count = (weight if per is None else per.float()).sum().clamp(min=1.0)
    return torch.where(weight > 0, value, 0.0).mul(weight).sum() / count


def image_nll(mean: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Unit-variance Gaussian NLL summed over pixels: mean, target (..., H, W, C) -> (...)."""
    return 0.5 * (mean.float() - target.float()).square().sum((-3, -2, -1))


def gaussian_nll(mean: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Unit-variance Gaussian NLL of a scalar: mean, target (...) -> (...)."""
    return 0.5 * (mean.float() - target.float()).square()


def bernoulli_nll(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Bernoulli NLL of ``target`` in [0, 1] under ``logits``: (...) -> (...)."""
    return F.binary_cross_entropy_with_logits(logits.float(), target.float(), reduction="none")


def categorical_nll(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Categorical NLL of a one-hot (or soft) ``target``: logits, target (..., K) -> (...)."""
    return -(target.float() * torch.log_softmax(logits.float(), -1)).sum(-1)


def categorical_kl(lhs: torch.Tensor, rhs: torch.Tensor) -> torch.Tensor:
    """KL(lhs || rhs) of independent categoricals, summed over them.

    lhs, rhs logits (..., S, C) -> (...).
    """
    lp, lq = torch.log_softmax(lhs.float(), -1), torch.log_softmax(rhs.float(), -1)
    return (lp.exp() * (lp - lq)).sum((-2, -1))


def kl_balance(post: torch.Tensor, prior: torch.Tensor, weight: torch.Tensor,
               balance: float = 0.8, free: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """DreamerV2's KL balancing with free nats on the (weighted) mean.

    ``balance * max(mean KL(sg(post) || prior), free)
    + (1 - balance) * max(mean KL(post || sg(prior)), free)``: ``balance`` of the gradient
    trains the prior towards the posterior, the rest regularises the posterior.

    post, prior logits (B, L, S, C); weight (B, L) (``valid``). Returns the loss () and the
    per-step KL(post || prior) (B, L) without gradient.
    """
    value_prior = categorical_kl(post.detach(), prior)  # trains the prior
    value_post = categorical_kl(post, prior.detach())  # trains the posterior
    loss = (balance * masked_mean(value_prior, weight).clamp(min=free)
            + (1 - balance) * masked_mean(value_post, weight).clamp(min=free))
    return loss, value_post.detach()


def lambda_return(reward: torch.Tensor, value: torch.Tensor, discount: torch.Tensor,
                  bootstrap: torch.Tensor, lambda_: float) -> torch.Tensor:
    """TD(lambda) targets along the leading (time) axis.

    ``R_t = reward_t + discount_t * ((1 - lambda) * value_{t+1} + lambda * R_{t+1})`` for
    t < T, with ``value_T = R_T = bootstrap``.

    reward, value, discount (T, ...), bootstrap (...) -> returns (T, ...). ``value_0`` is not
    used (the return of step t bootstraps from step t + 1's value).
    """
    reward, value, discount = reward.float(), value.float(), discount.float()
    nxt = torch.cat([value[1:], bootstrap.float()[None]], 0)
    inputs = reward + discount * nxt * (1 - lambda_)
    out = []
    last = bootstrap.float()
    for t in reversed(range(reward.shape[0])):
        last = inputs[t] + discount[t] * lambda_ * last
        out.append(last)
    return torch.stack(out[::-1])


def cumulative_weights(discount: torch.Tensor) -> torch.Tensor:
    """Loss weights of imagined states: ``w_0 = 1``, ``w_t = prod_{k<t} discount_k``.

    discount (T, ...) -> (T, ...). A state counts as much as the chance of reaching it.
    """
    discount = discount.float()
    return torch.cumprod(torch.cat([torch.ones_like(discount[:1]), discount[:-1]], 0), 0)


def actor_loss(logits: torch.Tensor, action: torch.Tensor, advantage: torch.Tensor,
               weight: torch.Tensor, entropy_scale: float) -> tuple[torch.Tensor, torch.Tensor]:
    """REINFORCE with an entropy bonus for discrete actions.

    ``-mean(weight * (log pi(a | s) * sg(advantage) + eta * H[pi(. | s)]))``.

    logits (T, N, A), action (T, N) int64, advantage and weight (T, N). Returns the loss ()
    and the per-state entropy (T, N) without gradient.
    """
    logp = torch.log_softmax(logits.float(), -1)
    logp_a = logp.gather(-1, action[..., None]).squeeze(-1)
    entropy = -(logp.exp() * logp).sum(-1)
    objective = logp_a * advantage.detach().float() + entropy_scale * entropy
    return -(weight.detach().float() * objective).mean(), entropy.detach()


def critic_loss(value: torch.Tensor, target: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Weighted unit-Gaussian NLL of the critic: value, target, weight (T, N) -> ().

    ``mean(weight * 0.5 * (v(s_t) - sg(R_t))^2)``.
    """
    return (weight.detach().float() * gaussian_nll(value, target.detach())).mean()
