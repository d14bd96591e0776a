"""The pure loss functions of mtd.model.losses on toy arrays with hand-computed answers."""

import math

import pytest
import torch

from mtd.model import losses as L


pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


def test_lambda_return_matches_hand_computation():
    # T = 3 steps, one sequence. R_t = r_t + d_t * ((1 - lam) * v_{t+1} + lam * R_{t+1}).
    reward = torch.tensor([[1.0], [0.0], [2.0]])
    value = torch.tensor([[9.0], [3.0], [4.0]])  # value[0] is never used
    discount = torch.tensor([[0.9], [0.5], [1.0]])
    bootstrap = torch.tensor([10.0])
    lam = 0.5
    r2 = 2.0 + 1.0 * (0.5 * 10.0 + 0.5 * 10.0)  # 12
    r1 = 0.0 + 0.5 * (0.5 * 4.0 + 0.5 * r2)  # 4
    r0 = 1.0 + 0.9 * (0.5 * 3.0 + 0.5 * r1)  # 4.15
    out = L.lambda_return(reward, value, discount, bootstrap, lam)
    assert out.shape == (3, 1)
    torch.testing.assert_close(out[:, 0], torch.tensor([r0, r1, r2]))


def test_lambda_return_limits():
    torch.manual_seed(0)
    reward, value = torch.randn(5, 4), torch.randn(5, 4)
    discount, bootstrap = torch.rand(5, 4), torch.randn(4)
    # lambda = 0: one-step TD targets r_t + d_t v_{t+1}
    nxt = torch.cat([value[1:], bootstrap[None]])
    torch.testing.assert_close(L.lambda_return(reward, value, discount, bootstrap, 0.0),
                               reward + discount * nxt)
    # lambda = 1: discounted Monte-Carlo return with the bootstrap at the end
    mc, acc = [], bootstrap
    for t in reversed(range(5)):
        acc = reward[t] + discount[t] * acc
        mc.append(acc)
    torch.testing.assert_close(L.lambda_return(reward, value, discount, bootstrap, 1.0),
                               torch.stack(mc[::-1]))


def test_cumulative_weights():
    d = torch.tensor([[0.5, 1.0], [0.5, 0.0], [0.5, 1.0]])
    w = L.cumulative_weights(d)
    torch.testing.assert_close(w, torch.tensor([[1.0, 1.0], [0.5, 1.0], [0.25, 0.0]]))


def test_masked_mean_ignores_masked_values_even_nan():
    v = torch.tensor([[1.0, 3.0, float("nan")], [5.0, float("inf"), 7.0]])
    w = torch.tensor([[1.0, 1.0, 0.0], [1.0, 0.0, 1.0]])
    assert L.masked_mean(v, w).item() == pytest.approx((1 + 3 + 5 + 7) / 4)
    assert L.masked_mean(v, torch.zeros_like(w)).item() == 0.0  # nothing counts: 0, not nan


def test_gaussian_bernoulli_categorical_nll():
    assert L.gaussian_nll(torch.tensor(1.0), torch.tensor(3.0)).item() == pytest.approx(2.0)
    img = torch.zeros(2, 4, 4, 3)
    assert L.image_nll(img + 1.0, img).tolist() == [24.0, 24.0]  # 0.5 * 48 pixels
    p = 0.8
    logit = torch.tensor(math.log(p / (1 - p)))
    assert L.bernoulli_nll(logit, torch.tensor(1.0)).item() == pytest.approx(-math.log(p), 1e-5)
    assert L.bernoulli_nll(logit, torch.tensor(0.0)).item() == pytest.approx(-math.log(1 - p),
                                                                             1e-5)
    logits = torch.log(torch.tensor([0.5, 0.25, 0.25]))
    target = torch.tensor([0.0, 1.0, 0.0])
    assert L.categorical_nll(logits, target).item() == pytest.approx(math.log(4), 1e-5)


def test_categorical_kl_values():
    p = torch.tensor([[0.5, 0.5], [0.9, 0.1]])
    q = torch.tensor([[0.25, 0.75], [0.9, 0.1]])
    want = 0.5 * math.log(0.5 / 0.25) + 0.5 * math.log(0.5 / 0.75)  # second categorical: 0
    got = L.categorical_kl(p.log()[None], q.log()[None])  # (1,) summed over 2 categoricals
    assert got.shape == (1,)
    assert got.item() == pytest.approx(want, abs=1e-6)
    assert L.categorical_kl(p.log(), p.log()).abs().max().item() < 1e-6


def test_kl_balance_splits_gradient_between_prior_and_posterior():
    torch.manual_seed(0)
    post = torch.randn(2, 3, 4, 5, requires_grad=True)
    prior = torch.randn(2, 3, 4, 5, requires_grad=True)
    weight = torch.ones(2, 3)
    loss, value = L.kl_balance(post, prior, weight, balance=0.8)
    full = L.categorical_kl(post, prior)
    assert loss.item() == pytest.approx(full.mean().item(), rel=1e-5)  # both terms equal KL
    torch.testing.assert_close(value, full.detach())
    loss.backward()
    g_prior, g_post = prior.grad.clone(), post.grad.clone()
    # reference: the full KL's gradients scaled by 0.8 (prior) and 0.2 (posterior)
    p2, q2 = post.detach().requires_grad_(), prior.detach().requires_grad_()
    L.categorical_kl(p2, q2).mean().backward()
    torch.testing.assert_close(g_prior, 0.8 * q2.grad)
    torch.testing.assert_close(g_post, 0.2 * p2.grad)


def test_kl_balance_free_nats_and_weights():
    post, prior = torch.zeros(1, 2, 4, 3), torch.zeros(1, 2, 4, 3)
    post[0, 1, :, 0] = 5.0  # only step 1 has KL > 0
    loss, value = L.kl_balance(post, prior, torch.tensor([[1.0, 0.0]]), free=0.0)
    assert loss.item() == pytest.approx(0.0, abs=1e-6)  # step 1 has weight 0
    loss, _ = L.kl_balance(post, prior, torch.tensor([[1.0, 0.0]]), free=1.0)
    assert loss.item() == pytest.approx(1.0)  # clamped to the free nats
    assert value[0, 1] > 0


def test_actor_loss_reinforce_and_entropy():
    logits = torch.zeros(1, 2, 2, requires_grad=True)  # uniform over 2 actions
    action = torch.tensor([[0, 1]])
    adv = torch.tensor([[1.0, -2.0]])
    weight = torch.tensor([[1.0, 0.5]])
    loss, ent = L.actor_loss(logits, action, adv, weight, entropy_scale=0.1)
    logp, h = math.log(0.5), math.log(2)
    want = -((1.0 * (logp * 1.0 + 0.1 * h)) + 0.5 * (logp * -2.0 + 0.1 * h)) / 2
    assert loss.item() == pytest.approx(want, rel=1e-5)
    torch.testing.assert_close(ent, torch.full((1, 2), h))
    loss.backward()
    # positive advantage raises the taken action's logit, negative lowers it
    assert logits.grad[0, 0, 0] < 0 < logits.grad[0, 1, 1]


def test_critic_loss_weighted_and_stops_target_gradient():
    v = torch.tensor([[1.0, 2.0]], requires_grad=True)
    target = torch.tensor([[3.0, 2.0]], requires_grad=True)
    loss = L.critic_loss(v, target, torch.tensor([[0.5, 1.0]]))
    assert loss.item() == pytest.approx((0.5 * 0.5 * 4.0 + 0.0) / 2)
    loss.backward()
    assert target.grad is None or target.grad.abs().sum() == 0
    assert v.grad[0, 0].item() == pytest.approx(0.5 * (1.0 - 3.0) / 2)


def test_actor_loss_stops_the_advantage_gradient():  # mutant L8: advantage.detach() dropped
    logits = torch.zeros(1, 2, 2, requires_grad=True)
    adv = torch.tensor([[1.0, -2.0]], requires_grad=True)
    loss, _ = L.actor_loss(logits, torch.tensor([[0, 1]]), adv, torch.ones(1, 2), 0.1)
    loss.backward()
    assert adv.grad is None or adv.grad.abs().sum() == 0  # sg(advantage): only the actor learns


def test_kl_balance_default_alpha_is_0_8():  # mutant L13: default balance 0.8 -> 0.5
    torch.manual_seed(0)
    post = torch.randn(2, 3, 4, 5, requires_grad=True)
    prior = torch.randn(2, 3, 4, 5, requires_grad=True)
    loss, _ = L.kl_balance(post, prior, torch.ones(2, 3))  # no balance given
    loss.backward()
    p2, q2 = post.detach().requires_grad_(), prior.detach().requires_grad_()
    L.categorical_kl(p2, q2).mean().backward()
    torch.testing.assert_close(prior.grad, 0.8 * q2.grad)
    torch.testing.assert_close(post.grad, 0.2 * p2.grad)
