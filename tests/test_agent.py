"""mtd.model.Agent and Policy: updates, masks, learning on a fixed batch, slow target,
checkpoints, acting and weight broadcast. Small models (configs/test.yaml), mostly 32x32."""

import os
import re

import numpy as np
import pytest
import torch

from mtd.config import load_config
from mtd.model import Agent, Policy, random_batch
from mtd.model.batch import BATCH_KEYS
from mtd.model.nets import OneHotStates
from mtd.model.precision import cpu_has_bf16


pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


K, A = 3, 5
SMALL = ["model.encoder_kernels=[4,4,4]", "model.decoder_kernels=[5,6,6]"]
IMG = (32, 32, 3)


def _cfg(*overrides):
    return load_config("test", [*SMALL, *overrides])


def _agent(*overrides, seed=0):
    return Agent(_cfg(*overrides), K, A, IMG, device="cpu", seed=seed)


def _batch(seed=0, B=8, L=16):
    return random_batch(B, L, K, A, IMG, seed=seed)


def _params(agent):
    mods = {"wm": agent.wm, "actor": agent.actor, "critic": agent.critic,
            "slow": agent.slow_critic}
    return {f"{p}.{k}": v.detach().clone() for p, m in mods.items()
            for k, v in m.state_dict().items()}


def _same_params(a, b):
    pa, pb = _params(a), _params(b)
    return pa.keys() == pb.keys() and all(torch.equal(pa[k], pb[k]) for k in pa)


def _obs(rng, B, first):
    return {"image": rng.integers(0, 256, (B, *IMG), dtype=np.uint8),
            "task": np.eye(K, dtype=np.float32)[rng.integers(0, K, B)],
            "is_first": np.asarray(first, bool)}


def test_random_batch_follows_the_contract():
    b = _batch()
    for key, dtype in BATCH_KEYS.items():
        assert b[key].dtype == dtype and b[key].shape[:2] == (8, 16), key
    assert b["image"].shape == (8, 16, *IMG)
    assert (b["mask"] <= b["valid"]).all() and (b["mask"] == 0).any() and (b["valid"] == 0).any()
    assert (b["task"].sum(-1) == 1).all() and (b["action"][b["is_first"]] == 0).all()


def test_a_batch_without_unmasked_steps_updates_the_world_model_only():
    """No unmasked state, no imagination start: the world model still learns from the images
    (weighted by valid), the actor and critic are not updated and report no metrics."""
    agent = _agent()
    batch = _batch()
    batch["mask"][:] = 0
    actor = [p.detach().clone() for p in agent.actor.parameters()]
    critic = [p.detach().clone() for p in agent.critic.parameters()]
    model = [p.detach().clone() for p in agent.wm.parameters()]
    m = agent.train_step(batch)
    assert m["imag_starts"] == 0 and m["image_loss"] > 0 and m["model_grad_norm"] > 0
    assert not {"actor_loss", "critic_loss", "actor_grad_norm", "imag_return"} & set(m)
    assert all(torch.equal(a, b) for a, b in zip(actor, agent.actor.parameters()))
    assert all(torch.equal(a, b) for a, b in zip(critic, agent.critic.parameters()))
    assert any(not torch.equal(a, b) for a, b in zip(model, agent.wm.parameters()))
    assert agent.updates == 1


def test_train_step_metrics_and_update():
    agent = _agent()
    before = _params(agent)
    m = agent.train_step(_batch())
    want = {"image_loss", "reward_loss", "cont_loss", "task_loss", "kl_loss", "model_loss", "kl",
            "task_accuracy", "model_grad_norm", "actor_loss", "critic_loss", "actor_entropy",
            "actor_grad_norm", "critic_grad_norm", "imag_return", "imag_starts"}
    assert want <= set(m), want - set(m)
    assert all(isinstance(v, float) and np.isfinite(v) for v in m.values())
    assert m["imag_starts"] == _batch()["mask"].sum()  # every unmasked state starts
    assert 0 < m["actor_entropy"] <= np.log(A) + 1e-5
    assert 0 <= m["task_accuracy"] <= 1 and m["kl"] >= 0 and m["image_loss"] > 0
    assert all(m[k] > 0 for k in ("model_grad_norm", "actor_grad_norm", "critic_grad_norm"))
    # the total is the scaled sum of its terms (all scales 1 in the test preset)
    terms = ("image_loss", "reward_loss", "cont_loss", "task_loss", "kl_loss")
    assert m["model_loss"] == pytest.approx(sum(m[k] for k in terms), rel=1e-6)
    assert agent.updates == 1
    after = _params(agent)
    for prefix in ("wm.encoder", "wm.rssm.gru", "wm.decoder", "wm.task", "actor.", "critic."):
        keys = [k for k in after if k.startswith(prefix)]
        assert keys and any(not torch.equal(before[k], after[k]) for k in keys), prefix


def test_targets_at_masked_steps_do_not_change_the_update():
    b = _batch()
    masked = b["mask"] == 0
    assert masked.any()
    changed = {k: v.copy() for k, v in b.items()}
    rng = np.random.default_rng(1)
    changed["reward"][masked] = rng.normal(size=masked.sum()) * 100
    changed["cont"][masked] = 1 - changed["cont"][masked]
    a1, a2 = _agent(), _agent()
    m1, m2 = a1.train_step(b), a2.train_step(changed)
    assert m1 == m2
    assert _same_params(a1, a2)


def test_task_label_at_masked_steps_does_not_change_task_dependent_losses():
    # The label is also the posterior's input at every real step, so image and KL terms may
    # move; the task-dependent terms (reward, continue, task) must not.
    b = _batch()
    masked = b["mask"] == 0
    changed = {k: v.copy() for k, v in b.items()}
    changed["task"][masked] = np.roll(changed["task"][masked], 1, axis=-1)
    agent = _agent()
    m1, m2 = agent.loss_metrics(b), agent.loss_metrics(changed)
    for k in ("reward_loss", "cont_loss", "task_loss", "task_accuracy"):
        assert m1[k] == m2[k], k


def test_images_at_padding_steps_do_not_change_the_update():
    b = _batch()
    pad = b["valid"] == 0
    assert pad.any()
    changed = {k: v.copy() for k, v in b.items()}
    changed["image"][pad] = np.random.default_rng(2).integers(0, 256, changed["image"][pad].shape)
    a1, a2 = _agent(), _agent()
    m1, m2 = a1.train_step(b), a2.train_step(changed)
    assert m1 == m2
    assert _same_params(a1, a2)


def test_images_at_masked_real_steps_still_train_the_image_and_kl_terms():
    # design section 6: masked steps keep weight 1 on the image and KL terms while they are
    # real observations; only the task-dependent terms drop them
    b = _batch()
    masked_real = (b["mask"] == 0) & (b["valid"] == 1)
    assert masked_real.any()
    changed = {k: v.copy() for k, v in b.items()}
    changed["image"][masked_real] = 255 - changed["image"][masked_real]
    agent = _agent()
    m1, m2 = agent.loss_metrics(b), agent.loss_metrics(changed)
    assert m1["image_loss"] != m2["image_loss"] and m1["kl_loss"] != m2["kl_loss"]
    for k in ("reward_loss", "cont_loss", "task_loss", "task_accuracy"):
        assert m1[k] == m2[k], k  # later steps of those windows are masked as well


def test_every_loss_term_is_a_mean_over_the_real_steps():
    # the task-dependent terms are sums over unmasked steps divided by the number of real
    # steps (the image and KL terms' count), so they add up over disjoint masks; divided by
    # sum(mask) each they would be averages and would not
    b = _batch()
    agent = _agent()
    first, second = ({k: v.copy() for k, v in b.items()} for _ in range(2))
    first["mask"][4:] = 0
    second["mask"][:4] = 0
    assert first["mask"].sum() > 0 and second["mask"].sum() > 0
    none = {k: v.copy() for k, v in b.items()}
    none["mask"][:] = 0
    m, m1, m2, m0 = (agent.loss_metrics(x) for x in (b, first, second, none))
    for k in ("reward_loss", "cont_loss", "task_loss"):
        assert m0[k] == 0.0, k
        assert m1[k] > 0 and m2[k] > 0, k
        assert m1[k] + m2[k] == pytest.approx(m[k], rel=1e-5), k
    # the mask moves nothing else
    assert m1["image_loss"] == m["image_loss"] and m1["kl_loss"] == m["kl_loss"]


def test_adam_uses_tensorflows_epsilon(tmp_path):
    from mtd.model.agent import tf_adam_eps

    # TensorFlow's update rule written out against PyTorch's AdamW with tf_adam_eps
    g = torch.Generator().manual_seed(0)
    w0 = torch.randn(64, generator=g, dtype=torch.float64)
    p = torch.nn.Parameter(w0.clone())
    opt = torch.optim.AdamW([p], lr=1e-2, eps=1e-5, weight_decay=0.0)
    m = torch.zeros_like(w0)
    v = torch.zeros_like(w0)
    x = w0.clone()
    for t in range(1, 40):
        grad = torch.randn(64, generator=g, dtype=torch.float64) * 1e-4  # eps matters here
        p.grad = grad.clone()
        opt.param_groups[0]["eps"] = tf_adam_eps(1e-5, 0.999, t)
        opt.step()
        m, v = 0.9 * m + 0.1 * grad, 0.999 * v + 0.001 * grad * grad
        x = x - 1e-2 * (1 - 0.999 ** t) ** 0.5 / (1 - 0.9 ** t) * m / (v.sqrt() + 1e-5)
    assert (p.detach() - x).abs().max() < 1e-12 < (x - w0).abs().max()
    assert tf_adam_eps(1e-5, 0.999, 1) == pytest.approx(1e-5 / 0.001 ** 0.5)
    # the agent sets it before every step of each optimiser, and counts on after a load
    agent = _agent()
    eps, beta2 = agent.cfg.optim.eps, agent.model_opt.param_groups[0]["betas"][1]
    for _ in range(2):
        agent.train_step(_batch())
    for name, opt in agent.optimizers.items():
        assert agent.optimizer_steps(name) == 2, name
        assert opt.param_groups[0]["eps"] == tf_adam_eps(eps, beta2, 2), name
    agent.save(tmp_path / "a.mtd")
    other = _agent(seed=4)
    other.train_step(_batch())
    other.load(tmp_path / "a.mtd")
    other.train_step(_batch())
    assert other.model_opt.param_groups[0]["eps"] == tf_adam_eps(eps, beta2, 3)


def test_imagination_bootstraps_from_the_slow_critic_and_the_real_continue(monkeypatch):
    from mtd.model import behavior, fused
    from mtd.model import losses as L

    monkeypatch.setattr(fused, "MIN_ELEMENTS", 0)  # the one-hot states at this size too

    agent = _agent("behavior.horizon=4")
    agent.train_step(_batch())
    with torch.no_grad():  # make the critic differ from its slow copy
        for q in agent.critic.parameters():
            q.add_(0.5)
    seen = {}
    real_imagine, real_return = behavior.imagine, L.lambda_return

    def imagine(*args, **kw):
        seen["inp"], seen["actions"] = real_imagine(*args, **kw)
        return seen["inp"], seen["actions"]

    def lambda_return(reward, value, discount, bootstrap, lambda_):
        seen.update(reward=reward, value=value, discount=discount, bootstrap=bootstrap)
        return real_return(reward, value, discount, bootstrap, lambda_)

    monkeypatch.setattr(behavior, "imagine", imagine)
    monkeypatch.setattr(L, "lambda_return", lambda_return)
    b = _batch(seed=3)
    b["cont"][b["mask"] > 0] = np.random.default_rng(0).integers(0, 2, int(b["mask"].sum()))
    agent.train_step(b)
    assert isinstance(seen["inp"], OneHotStates)  # on CPU: z as its classes (nets.OneHotLinear)
    inp, gamma = seen["inp"].full(), agent.cfg.behavior.discount
    assert inp.shape[0] == 5 and seen["discount"].shape[0] == 4
    with torch.no_grad():
        slow = agent.slow_critic(inp).squeeze(-1).float()
        online = agent.critic(inp).squeeze(-1).float()
    torch.testing.assert_close(seen["bootstrap"], slow[-1])
    torch.testing.assert_close(seen["value"], slow[:-1])
    assert not torch.allclose(seen["bootstrap"], online[-1])
    cont = torch.as_tensor(b["cont"][b["mask"] > 0])  # the starts in batch order
    assert set(cont.tolist()) == {0.0, 1.0}
    assert torch.equal(seen["discount"][0], gamma * cont)  # the replay state's real flag
    assert ((seen["discount"][1:] > 0) & (seen["discount"][1:] < gamma)).all()


def test_task_head_learns_the_label_on_a_fixed_batch():
    """The task head reaches high accuracy on a fixed batch (issue 4). At task_scale 10: in
    the test preset the image term (~1470 of a ~1480 loss) dominates the world model's one
    gradient norm, clipped at 100, so at scale 1 the head gets a small share of each step
    (accuracy 0.41, 0.51, 0.61, 0.57 after 20, 40, 60, 80 updates, measured 2026-12-15; 0.67,
    0.97, 0.96, 0.99 at 10). What is tested is that the head can learn the label from (h, z);
    that the posterior takes it is test_posterior_depends_on_task_prior_does_not's."""
    agent = _agent("loss.task_scale=10")
    b = _batch(seed=1)
    assert agent.loss_metrics(b)["task_accuracy"] < 0.7
    for _ in range(40):
        agent.train_step(b)
    assert agent.loss_metrics(b)["task_accuracy"] >= 0.9


@pytest.mark.parametrize("fast", [False, True])
def test_world_model_loss_of_test_config_halves_on_a_fixed_batch(fast, monkeypatch):
    # fast: bf16 autocast with every LayerNorm + ELU through mtd.model.fused's kernel
    if fast and not cpu_has_bf16():
        pytest.skip("no bf16 matrix instructions on this CPU")
    overrides = ["run.precision=bf16"] if fast else []
    if fast:
        from mtd.model import fused

        monkeypatch.setattr(fused, "MIN_ELEMENTS", 0)
    cfg = load_config("test", overrides)  # the preset itself, 64x64 images
    agent = Agent(cfg, K, A, (64, 64, 3), device="cpu", seed=0)
    b = random_batch(cfg.replay.batch, cfg.replay.length, K, A, (64, 64, 3), seed=1)
    first = agent.loss_metrics(b)["model_loss"]
    for _ in range(20):
        agent.train_step(b)
    assert agent.loss_metrics(b)["model_loss"] < 0.5 * first


def test_slow_critic_is_copied_exactly_every_n_updates():
    n = 3
    agent = _agent(f"behavior.slow_target_every={n}", "behavior.horizon=2")
    b = _batch(B=4, L=6)
    crit = lambda: [p.detach().clone() for p in agent.critic.parameters()]  # noqa: E731
    slow = lambda: [p.detach().clone() for p in agent.slow_critic.parameters()]  # noqa: E731
    assert all(torch.equal(x, y) for x, y in zip(crit(), slow()))  # starts as a copy
    for k in range(1, 2 * n + 3):  # updates 1 .. 2n+2
        before = slow()
        agent.train_step(b)
        equal = all(torch.equal(x, y) for x, y in zip(crit(), slow()))
        unchanged = all(torch.equal(x, y) for x, y in zip(before, slow()))
        if (k - 1) % n == 0:  # DreamerV2: copy when the pre-increment counter is 0, n, 2n
            assert equal and (k == 1 or not unchanged), k
        else:
            assert not equal and unchanged, k
    assert agent.updates == 2 * n + 2


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_checkpoint_round_trip_is_bit_exact(tmp_path, precision):
    """Also under bf16, whose conv weights are channels_last: their Adam moments must come
    back in that layout, or fused Adam pairs each weight with another element's moments
    (before 2026-12-14 the metrics of the next update agreed and its weights did not)."""
    b1, b2 = _batch(seed=1), _batch(seed=2)
    path = tmp_path / "ckpt" / "agent.mtd"
    a = _agent(f"run.precision={precision}")
    nhwc = [q for q in a.wm.parameters()
            if q.dim() == 4 and not q.is_contiguous() and q.is_contiguous(
                memory_format=torch.channels_last)]
    assert bool(nhwc) == (precision == "bf16")
    a.train_step(b1)
    a.save(path)
    assert [p.name for p in path.parent.iterdir()] == ["agent.mtd"]  # no temp file left
    np.random.seed(123)
    ma = a.train_step(b2)
    obs = _obs(np.random.default_rng(0), 16, [True] * 16)
    acts_a, state_a = a.policy(obs, None)
    other = _agent(f"run.precision={precision}", seed=7)  # init and generators: replaced
    other.load(path)
    for opt in other.optimizers.values():
        for q, st in opt.state.items():
            assert st["exp_avg"].stride() == q.stride() == st["exp_avg_sq"].stride()
    assert other.updates == 1
    np.random.seed(999)
    mb = other.train_step(b2)
    acts_b, state_b = other.policy(obs, None)
    assert ma == mb
    assert _same_params(a, other)
    # sampled acting from the restored acting generator: 16 actions and latents
    assert np.array_equal(acts_a, acts_b) and len(set(acts_a.tolist())) > 1
    assert all(torch.equal(state_a[k], state_b[k]) for k in state_a)
    for oa, ob in zip(a.optimizers.values(), other.optimizers.values()):
        for sa, sb in zip(oa.state.values(), ob.state.values()):
            assert all(torch.equal(sa[k], sb[k]) for k in sa)


def test_checkpoint_keeps_the_grad_scalers_ints(tmp_path):
    """fp16 runs (CUDA) keep GradScalers in the checkpoint; growth_interval and the growth
    tracker stored as floats made the first update() after a resume raise a TypeError. Shown
    with CPU GradScalers, which run the same update."""
    def scalers():
        return {k: torch.amp.GradScaler("cpu", growth_interval=3) for k in ("model", "actor",
                                                                            "critic")}

    def step(scaler):
        w = torch.nn.Parameter(torch.ones(3))
        opt = torch.optim.SGD([w], lr=0.1)
        scaler.scale((w ** 2).sum()).backward()
        scaler.step(opt)
        scaler.update()

    a = _agent()
    a.scalers = scalers()
    for scaler in a.scalers.values():
        step(scaler)
    a.save(tmp_path / "agent.mtd")
    other = _agent()
    other.scalers = scalers()
    other.load(tmp_path / "agent.mtd")
    for k, scaler in other.scalers.items():
        assert scaler.state_dict() == a.scalers[k].state_dict()
        assert type(scaler.state_dict()["growth_interval"]) is int
        step(scaler)  # raised TypeError: growth_interval must be int, not float
        step(a.scalers[k])
        assert scaler.state_dict() == a.scalers[k].state_dict()


def test_a_cpu_policy_of_an_fp16_learner_acts_as_auto():
    """Env actors build CPU policies from the run's config; run.precision=fp16 (a CUDA
    learner's choice) raised there in every actor."""
    cfg = _cfg("run.precision=fp16")
    policy = Policy(cfg, K, A, IMG)
    assert policy.precision.name == Policy(_cfg("run.precision=auto"), K, A, IMG).precision.name
    obs = {"image": np.zeros((2,) + IMG, np.uint8), "task": np.eye(K, dtype=np.float32)[:2],
           "is_first": np.ones(2, bool)}
    actions, _ = policy(obs, None)
    assert actions.shape == (2,)


def test_profile_keys_name_attributes_of_averaged_profiler_events():
    """The bench's --profile sorts torch.profiler's averaged events by these; CUDA's
    ``self_cuda_time_total`` does not exist on them (the GPU check's profile step crashed)."""
    from torch.autograd.profiler_util import FunctionEventAvg

    from mtd.bench.learner import PROFILE_KEYS

    event = FunctionEventAvg()
    for device, keys in PROFILE_KEYS.items():
        for key in keys:
            assert isinstance(getattr(event, key), (int, float)), (device, key)


def test_a_cuda_profile_counts_each_kernel_once_and_lists_each_phase_once():
    """On CUDA the profiler holds a phase twice (its host range and a GPU annotation) and a
    kernel in two places (its own event and its host op's self device time): the bench listed
    every phase twice and summed the op table to two or three times the GPU's time. Events
    built as torch 2.13's kineto parser builds them: one phase, one op with a 300 us kernel,
    the kernel's own event, the phase's 760 us GPU annotation."""
    import types

    from torch.autograd import DeviceType
    from torch.autograd.profiler_util import EventList, FunctionEvent

    from mtd.bench.learner import profile_text

    def event(name, start, end, device=DeviceType.CPU, annotation=False, corr=0):
        return FunctionEvent(id=corr, name=name, thread=0, start_us=start, end_us=end,
                             fwd_thread=0, input_shapes=[], stack=[], scope=0, use_device="cuda",
                             device_type=device, is_user_annotation=annotation,
                             overload_name="")

    phase = event("mtd/world_model_forward", 0, 1000, annotation=True)
    op = event("aten::mm", 100, 200, corr=7)
    op.append_kernel("sm90_gemm", 0, 300.0)
    phase.append_cpu_child(op)
    op.set_cpu_parent(phase)
    kernel = event("sm90_gemm", 150, 450, device=DeviceType.CUDA)
    gpu_phase = event("mtd/world_model_forward", 140, 900, DeviceType.CUDA, annotation=True)
    events = EventList([phase, op, kernel, gpu_phase], use_device="cuda")
    events._tree_built = True
    prof = types.SimpleNamespace(key_averages=lambda group_by_input_shape=False:
                                 events.key_averages(group_by_input_shape))
    text = profile_text(prof, True, "fast-path (bf16)", 10)
    phases = [line for line in text.splitlines() if line.endswith("(host 1.0 ms)")]
    assert len(phases) == 1 and "0.3 ms  world_model_forward" in phases[0], text
    assert text.count("world_model_forward") == 1, text  # not in the op tables either
    assert "by op (self time, total 0 ms)" in text  # 0.3 ms of kernels, once
    rows = [line.split() for line in text.splitlines() if "1x" in line]
    assert [r[:4] for r in rows] == [["0.3", "ms", "1x", "aten::mm"]] * 2, text  # not its kernel
    assert "sm90_gemm" not in text, text
    cpu = profile_text(prof, False, "x", 10)  # CPU: every event is a host one, phases too
    assert "mtd/world_model_forward" in cpu


def test_adams_t_skips_the_steps_loss_scaling_skips():
    """fp16 (CUDA) scales losses; a step with inf gradients is skipped by GradScaler and not
    counted by fused AdamW, so the TF-style epsilon's t must not count it either (it ran one
    ahead per skipped step). Shown with CPU GradScalers on the critic's optimiser."""
    from mtd.model.agent import tf_adam_eps

    a = _agent()
    a.scalers = {k: torch.amp.GradScaler("cpu") for k in ("model", "actor", "critic")}
    params = list(a.critic.parameters())

    def loss(scale):
        return sum((p * scale).sum() for p in params)

    a._step("critic", loss(1.0), params)
    a._step("critic", loss(float("inf")), params)  # skipped
    assert a.optimizer_steps("critic") == 1
    a._step("critic", loss(1.0), params)
    assert a.optimizer_steps("critic") == 2
    eps, beta2 = a.cfg.optim.eps, a.critic_opt.param_groups[0]["betas"][1]
    assert a.critic_opt.param_groups[0]["eps"] == tf_adam_eps(eps, beta2, 2)


def test_a_checkpoint_from_the_other_device_type_reseeds_the_training_generator(tmp_path):
    """A CUDA checkpoint's training generator state (Philox, 16 bytes) cannot be set on a
    CPU generator, nor the reverse: the resume goes on, reseeded from the seed and the update
    count, with a warning (it raised a RuntimeError inside the restarted learner)."""
    from mtd import records
    from mtd.model.agent import TRAIN_SEED_OFFSET

    a = _agent(seed=3)
    a.train_step(_batch())
    a.save(tmp_path / "agent.mtd")
    data = records.decode((tmp_path / "agent.mtd").read_bytes())
    data["rng"]["train"] = np.arange(16, dtype=np.uint8)  # a CUDA generator's state
    (tmp_path / "cuda.mtd").write_bytes(records.encode(data))
    other = _agent(seed=7)  # the checkpoint's seed, 3, is the run's: reseeded from it
    with pytest.warns(RuntimeWarning, match="saved on another device type"):
        other.load(tmp_path / "cuda.mtd")
    assert other.updates == 1 and _same_params(a, other) and other.seed == 3
    want = torch.Generator("cpu").manual_seed(3 + TRAIN_SEED_OFFSET + 1).get_state()
    assert torch.equal(other.generator.get_state(), want)


@pytest.mark.parametrize("precision,preset", [("fp32", "test"), ("bf16", "laptop")])
def test_same_seed_gives_the_same_updates_in_another_process(precision, preset, monkeypatch):
    """Two updates of a seeded agent on a fixed batch give bit-identical metrics here and in
    a fresh interpreter, with every fused kernel applying (size thresholds lowered). The seed
    fixes initialisation and noise, and both processes run numba's cached kernels. The bf16
    case at laptop size is where a process that compiled the kernels itself differed from
    one that loaded them (docs/model.md): with ``MTD_NUMBA_PRECOMPILE=0`` and an empty
    ``NUMBA_CACHE_DIR`` this test fails."""
    import json

    from mtd.model import fused

    try:
        from model_helpers import fresh_python
    except ImportError:  # tests imported as a package
        from tests.model_helpers import fresh_python

    monkeypatch.setattr(fused, "MIN_ELEMENTS", 1)
    overrides = [f"run.precision={precision}"] + (SMALL if preset == "test" else [])
    img = IMG if preset == "test" else (64, 64, 3)
    setup = f"""
from mtd.config import load_config
from mtd.model import Agent, random_batch
cfg = load_config({preset!r}, {overrides!r})
agent = Agent(cfg, {K}, {A}, {img!r}, device="cpu", seed=0)
batch = random_batch(cfg.replay.batch, cfg.replay.length, {K}, {A}, {img!r}, seed=0)
"""
    there = json.loads(fresh_python(
        "import json, torch\ntorch.set_num_threads(1)\nfrom mtd.model import fused\n"
        "fused.MIN_ELEMENTS = 1\n" + setup +
        "print(json.dumps([agent.train_step(batch) for _ in range(2)]))").strip().splitlines()[-1])
    scope = {}
    exec(setup, scope)
    here = [scope["agent"].train_step(scope["batch"]) for _ in range(2)]
    assert here == there
    assert here[0] != here[1]


def test_checkpoint_restores_global_rng_states(tmp_path):
    a = _agent()
    torch.manual_seed(5)
    np.random.seed(5)
    a.save(tmp_path / "a.mtd")
    t, n = torch.rand(3), np.random.rand(3)
    a.load(tmp_path / "a.mtd")
    assert torch.equal(torch.rand(3), t) and np.array_equal(np.random.rand(3), n)


def test_a_bad_loss_scaler_is_refused_before_the_agent_changes(tmp_path):
    """fp16 checkpoints (CUDA): the scaler check took any numbers, so an inf growth interval
    or an empty state raised inside GradScaler.load_state_dict after every parameter had been
    overwritten; check_file (the resume check) never looked at the scalers at all."""
    from mtd import records
    from mtd.model.checkpoint import check_file

    def with_scalers(agent):  # as an fp16 agent has them (CPU scalers: no CUDA needed)
        agent.scalers = {k: torch.amp.GradScaler("cpu") for k in ("model", "actor", "critic")}
        return agent

    a = with_scalers(_agent())
    path = tmp_path / "a.mtd"
    a.save(path)
    cases = {"inf-interval": lambda s: s["model"].__setitem__("growth_interval", float("inf")),
             "empty": lambda s: s["actor"].clear(),
             "nan-scale": lambda s: s["critic"].__setitem__("scale", float("nan")),
             "half-tracker": lambda s: s["model"].__setitem__("_growth_tracker", 0.5),
             "missing": lambda s: s.pop("model")}
    target = with_scalers(_agent(seed=4))
    before = _params_of(target)
    for name, change in cases.items():
        data = records.decode(path.read_bytes())
        data = {**data, "scaler": {k: dict(v) for k, v in data["scaler"].items()}}
        change(data["scaler"])
        bad = tmp_path / f"{name}.mtd"
        bad.write_bytes(records.encode(data))
        with pytest.raises(ValueError, match="loss scaler 'model'|loss scaler 'actor'|loss "
                                             "scaler 'critic'"):
            target.load(bad)
        if name != "missing":  # (an fp32 agent has no scalers to miss)
            with pytest.raises(ValueError, match="is not a GradScaler state"):
                check_file(bad, _cfg().model, K, A, IMG)
        assert all(torch.equal(before[k], v) for k, v in _params_of(target).items()), name
    target.load(path)
    assert target.scalers["model"].state_dict() == a.scalers["model"].state_dict()
    plain = tmp_path / "plain.mtd"  # an fp32 / bf16 run's checkpoint, resumed as fp16:
    _agent(seed=6).save(plain)      # it has no scalers, and the agent keeps fresh ones
    target.load(plain)
    assert target.scalers["actor"].state_dict() == torch.amp.GradScaler("cpu").state_dict()


def test_checkpoint_errors_name_the_path(tmp_path):
    a = _agent()
    missing = tmp_path / "nope.mtd"
    with pytest.raises(FileNotFoundError, match="nope.mtd"):
        a.load(missing)
    (tmp_path / "dir.mtd").mkdir()  # "does not exist", said of a directory that does
    with pytest.raises(ValueError, match="'.*dir.mtd' is a directory, not a checkpoint file"):
        a.load(tmp_path / "dir.mtd")
    path = tmp_path / "a.mtd"
    a.save(path)
    data = bytearray(path.read_bytes())
    corrupt = tmp_path / "corrupt.mtd"
    data[len(data) // 2] ^= 0xFF
    corrupt.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="corrupt.mtd"):
        a.load(corrupt)
    truncated = tmp_path / "short.mtd"
    truncated.write_bytes(path.read_bytes()[:100])
    with pytest.raises(ValueError, match="short.mtd"):
        a.load(truncated)
    garbage = tmp_path / "garbage.mtd"
    garbage.write_bytes(b"hello world, not a checkpoint")
    with pytest.raises(ValueError, match="garbage.mtd"):
        a.load(garbage)
    bigger = Agent(_cfg("model.deter=32"), K, A, IMG, device="cpu")
    with pytest.raises(ValueError, match=r"a\.mtd.*model\.deter"):
        bigger.load(path)
    more_tasks = Agent(_cfg(), K + 1, A, IMG, device="cpu")
    with pytest.raises(ValueError, match="num_tasks"):
        more_tasks.load(path)
    # a failed load leaves the agent usable
    assert np.isfinite(bigger.train_step(random_batch(2, 4, K, A, IMG))["model_loss"])


def _params_of(agent):
    return {k: v.clone() for k, v in agent.wm.state_dict().items()}


def test_a_checkpoint_with_a_valid_checksum_but_wrong_contents_is_refused_whole(tmp_path):
    """check_file (the resume pre-check, no agent built) and load refuse every part load
    reads, before the agent changes: they checked the meta only (check_file) or the
    parameters only (load raised a bare KeyError after overwriting them, and swapped Adam
    moments failed inside the next update)."""
    from mtd import records
    from mtd.model.checkpoint import check_file

    a = _agent()
    a.train_step(_batch())
    path = tmp_path / "a.mtd"
    a.save(path)
    cfg = _cfg()
    assert check_file(path, cfg.model, K, A, IMG) == 1
    data = records.decode(path.read_bytes())
    first = "exp_avg"  # an Adam moment: the shape of its parameter
    shapes = {i: s[first].shape for i, s in data["optim"]["model"].items()}
    i, j = next((i, j) for i in shapes for j in shapes if shapes[i] != shapes[j])
    key = next(k for k in data["params"] if k.startswith("wm.") and data["params"][k].ndim)

    def variant(name, change):
        d = records.decode(path.read_bytes())
        change(d)
        out = tmp_path / f"{name}.mtd"
        out.write_bytes(records.encode(d))
        return out

    cases = {
        "reshaped": (lambda d: d["params"].__setitem__(key, d["params"][key].reshape(-1)[:3]),
                     rf"tensor {re.escape(repr(key))} has shape \(3,\)"),
        "missing": (lambda d: d["params"].pop(key), f"lacks tensor {re.escape(repr(key))}"),
        "extra": (lambda d: d["params"].__setitem__("wm.ghost", np.zeros(2, np.float32)),
                  r"has tensor\(s\) the agent lacks: \['wm.ghost'\]"),
        "no-optim": (lambda d: d.pop("optim"), "malformed: missing 'optim'"),
        "no-rng": (lambda d: d.pop("rng"), "malformed: missing 'rng'"),
        "no-numpy-rng": (lambda d: d["rng"]["numpy"].pop("keys"), "malformed: missing 'keys'"),
        "swapped-moments": (
            lambda d: d["optim"]["model"].update({i: d["optim"]["model"][j],
                                                  j: d["optim"]["model"][i]}),
            rf"optimiser 'model' state '{first}' of parameter {i} has shape"),
        "stray-moment": (lambda d: d["optim"]["actor"].update({"999": {}}),
                         "optimiser 'actor' has state for parameter '999'"),
        "no-updates": (lambda d: d["meta"].pop("updates"), "malformed: .*'updates'"),
        # read "malformed: missing 'int' object has no attribute 'get'"
        "meta-int": (lambda d: d.__setitem__("meta", 5),
                     "malformed: a section holds the wrong kind of value"),
        "bad-seed": (lambda d: d["meta"].__setitem__("seed", "x"), "its seed is 'x', not a"),
        # (a review's crafted files: each changed the agent before failing, or loaded)
        "act-rng-size": (lambda d: d["rng"].__setitem__("act", np.zeros(10, np.uint8)),
                         r"random state 'act' has shape \(10,\), a generator's state has"),
        "train-rng-size": (lambda d: d["rng"].__setitem__("train", np.zeros(20, np.uint8)),
                           r"random state 'train' has shape \(20,\)"),
        "torch-rng-dtype": (lambda d: d["rng"].__setitem__(
            "torch", d["rng"]["torch"].astype(np.float32)),
            "random state 'torch' is float32, not uint8"),
        "numpy-rng-keys": (lambda d: d["rng"]["numpy"].__setitem__(
            "keys", d["rng"]["numpy"]["keys"][:5]), "NumPy random state is not an MT19937"),
        "moment-str": (lambda d: d["optim"]["model"][i].__setitem__("exp_avg", "x"),
                       rf"optimiser 'model' state 'exp_avg' of parameter {i} is str, not "
                       "float32"),
        "no-second-moment": (lambda d: d["optim"]["critic"]["0"].pop("exp_avg_sq"),
                             r"optimiser 'critic' state of parameter 0 holds \['exp_avg', "
                             r"'step'\], not \['step', 'exp_avg', 'exp_avg_sq'\]"),
        "param-int64": (lambda d: d["params"].__setitem__(key, d["params"][key].astype(
            np.int64)), f"tensor {re.escape(repr(key))} is int64, not float32"),
        "param-complex": (lambda d: d["params"].__setitem__(key, d["params"][key].astype(
            np.complex64)), f"tensor {re.escape(repr(key))} is complex64, not float32"),
    }
    target = _agent(seed=5)
    before = _params_of(target)
    for name, (change, match) in cases.items():
        bad = variant(name, change)
        with pytest.raises(ValueError, match=match):
            check_file(bad, cfg.model, K, A, IMG)
        with pytest.raises(ValueError, match=f"{name}.mtd.*{match}"):
            target.load(bad)
        after = _params_of(target)
        assert all(torch.equal(before[k], after[k]) for k in before), name  # untouched
    target.load(path)  # and the good file still loads
    assert target.updates == 1


@pytest.mark.parametrize("precision,fused_norm", [("fp32", False), ("bf16", False),
                                                  ("bf16", True)])
def test_policy_matches_agent_policy_given_the_same_weights(precision, fused_norm, monkeypatch):
    # bf16: the Policy stores its matrix weights in bf16, the agent casts under autocast;
    # fused_norm: every LayerNorm + ELU takes mtd.model.fused's kernel (the test model's
    # tensors are below its size threshold otherwise)
    if precision == "bf16" and not cpu_has_bf16():
        pytest.skip("no bf16 matrix instructions on this CPU")
    fused_calls = []
    if fused_norm:
        from mtd.model import fused

        monkeypatch.setattr(fused, "MIN_ELEMENTS", 0)
        real = fused.ln_elu
        monkeypatch.setattr(fused, "ln_elu", lambda *a: fused_calls.append(1) or real(*a))
    agent = _agent(f"run.precision={precision}", seed=3)
    agent.train_step(_batch())
    pol = Policy(_cfg(f"run.precision={precision}"), K, A, IMG, seed=3)
    assert pol.precision.name == agent.precision.name == precision
    weight_dtype = pol.rssm.gru.linear.weight.dtype
    assert weight_dtype == (torch.bfloat16 if precision == "bf16" else torch.float32)
    assert pol.rssm.gru.norm.weight.dtype == torch.float32
    assert pol.version == -1
    weights = agent.get_weights()
    pol.set_weights(weights)
    assert pol.version == agent.updates == 1
    rng_a, rng_p = np.random.default_rng(0), np.random.default_rng(0)
    sa = sp = None
    for t in range(6):
        first = [t == 0, t in (0, 3), t == 0]
        for greedy in (True, False):
            oa, op = _obs(rng_a, 3, first), _obs(rng_p, 3, first)
            aa, sa = agent.policy(oa, sa, greedy=greedy)
            ap, sp = pol(op, sp, greedy=greedy)
            assert aa.dtype == np.int64 and aa.shape == (3,)
            assert np.array_equal(aa, ap), (t, greedy)
            for key in sa:
                assert torch.equal(sa[key], sp[key]), key
    assert bool(fused_calls) == fused_norm


@pytest.mark.parametrize("name,change,match", [
    ("float image in [0, 1]", lambda o: o.update(image=o["image"] / 255.0), "uint8 pixels"),
    ("image 2 px too large", lambda o: o.update(image=np.zeros((3, 34, 34, 3), np.uint8)),
     r"shape \(3, 34, 34, 3\).*\(B, 32, 32, 3\)"),
    ("channels first", lambda o: o.update(image=o["image"].transpose(0, 3, 1, 2)), "shape"),
    ("int image past 255", lambda o: o.update(image=o["image"].astype(np.int32) + 1), "uint8"),
    ("task not one-hot", lambda o: o.update(task=np.full((3, K), 0.5, np.float32)), "one-hot"),
    ("task all zero", lambda o: o.update(task=np.zeros((3, K), np.float32)), "one-hot"),
    ("task NaN", lambda o: o["task"].__setitem__((0, 0), np.nan), "one-hot"),
    ("task of K + 1", lambda o: o.update(task=np.eye(K + 1, dtype=np.float32)[:3]),
     rf"\(3, {K + 1}\).*\(3, {K}\)"),
    ("is_first of 1 env", lambda o: o.update(is_first=np.array([True])), "is_first"),
    ("is_first 0.5", lambda o: o.update(is_first=np.full(3, 0.5)), "is_first"),
    ("no is_first", lambda o: o.pop("is_first"), "lacks 'is_first'"),
])
def test_policy_refuses_observations_it_would_misread(name, change, match):
    """policy() cast or broadcast these into actions without a word (a float image became all
    zeros, a NaN task made every env take the last action, one env's is_first applied to all);
    now each is a ValueError naming the key, for the agent and the env actors' Policy alike."""
    agent = _agent(seed=1)
    pol = Policy(_cfg(), K, A, IMG, seed=1)
    pol.set_weights(agent.get_weights())
    obs = _obs(np.random.default_rng(0), 3, [True, False, True])
    change(obs)
    for act in (agent.policy, pol):
        with pytest.raises(ValueError, match=match):
            act(obs, None)


def test_policy_refuses_a_state_of_other_envs():
    agent = _agent(seed=1)
    rng = np.random.default_rng(0)
    _, state = agent.policy(_obs(rng, 1, [True]), None)  # the state of one env
    with pytest.raises(ValueError, match="'deter' is for 1 envs, the obs for 3"):
        agent.policy(_obs(rng, 3, [False] * 3), state)  # was broadcast to all three
    with pytest.raises(ValueError, match="lacks 'action'"):
        agent.policy(_obs(rng, 1, [False]), {k: v for k, v in state.items() if k != "action"})
    actions, _ = agent.policy(_obs(rng, 1, [False]), state)  # the right state still works
    assert actions.shape == (1,)


def test_sampled_actions_follow_the_actor_and_greedy_ones_are_its_mode():
    n = 4000
    one = _obs(np.random.default_rng(0), 1, [True])
    obs = {k: np.repeat(v, n, axis=0) for k, v in one.items()}  # one observation, n envs
    task = torch.as_tensor(obs["task"])
    for greedy, state_mean in ((False, False), (True, False), (True, True)):
        agent = _agent(f"run.eval_state_mean={str(state_mean).lower()}", seed=2)
        with torch.no_grad():  # a peaked, far from uniform actor
            last = [m for m in agent.actor.modules() if isinstance(m, torch.nn.Linear)][-1]
            last.weight.mul_(40.0)
        acts, state = agent.policy(obs, None, greedy=greedy)
        with torch.no_grad():
            logits = agent.actor(torch.cat([state["deter"], state["stoch"], task], -1))
        latents = len(np.unique(state["stoch"].numpy(), axis=0))
        if greedy:  # the actor's mode, on a sampled latent unless run.eval_state_mean
            assert np.array_equal(acts, logits.argmax(-1).numpy())
            if state_mean:  # the same observation, the same modes
                assert latents == 1 and len(set(acts.tolist())) == 1
            else:  # DreamerV2's evaluation (eval_state_mean: False)
                assert latents > 1 and len(set(acts.tolist())) > 1
            continue
        # each env samples its own latent and then its action from pi(. | h, z, tau)
        probs = torch.softmax(logits.double(), -1).mean(0).numpy()
        freq = np.bincount(acts, minlength=A) / n
        assert probs.max() < 0.95 and (probs > 0.02).sum() >= 2, probs
        assert np.abs(freq - probs).max() < 4 * np.sqrt(0.25 / n), (freq, probs)
        assert len(np.unique(state["stoch"].numpy(), axis=0)) > 1  # the latents are sampled


def test_sampling_and_log_probabilities_run_in_float32_under_bf16(monkeypatch):
    if not cpu_has_bf16():
        pytest.skip("no bf16 matrix instructions on this CPU")
    from torch.overrides import TorchFunctionMode

    from mtd.model import observe_loop

    watched = {torch.softmax: "softmax", torch.log_softmax: "log_softmax",
               torch.searchsorted: "searchsorted", torch.sigmoid: "sigmoid",
               torch.Tensor.cumsum: "cumsum",
               torch.nn.functional.binary_cross_entropy_with_logits: "bce"}
    calls = []

    class Watch(TorchFunctionMode):
        def __torch_function__(self, func, types, args=(), kwargs=None):
            if func in watched:
                calls.append((watched[func], args[0].dtype))
            return func(*args, **(kwargs or {}))

    agent = _agent("run.precision=bf16")
    assert agent.precision.dtype == torch.bfloat16
    for fused_loop in (True, False):  # the reference loop samples with PyTorch ops
        monkeypatch.setattr(observe_loop, "_ENABLED", fused_loop)
        with Watch():
            agent.train_step(_batch())
            agent.policy(_obs(np.random.default_rng(0), 3, [True] * 3), None)
    names = {name for name, _ in calls}
    assert {"log_softmax", "softmax", "searchsorted", "cumsum", "sigmoid", "bce"} <= names
    assert {dtype for _, dtype in calls} == {torch.float32}, sorted(set(calls), key=str)


def test_is_first_resets_the_latent_and_previous_action():
    agent = _agent("run.eval_state_mean=true")  # greedy acting without sampling
    agent.train_step(_batch())
    rng = np.random.default_rng(0)
    state = None
    for t in range(4):  # build up a non-trivial state
        _, state = agent.policy(_obs(rng, 2, [t == 0, t == 0]), state, greedy=True)
    obs = _obs(rng, 2, [True, False])
    act_reset, s_reset = agent.policy(obs, state, greedy=True)
    act_fresh, s_fresh = agent.policy(obs, None, greedy=True)
    assert act_reset[0] == act_fresh[0]
    for key in s_reset:
        assert torch.equal(s_reset[key][0], s_fresh[key][0]), key
    # env 1 kept its history: its state differs from a fresh start
    assert not torch.equal(s_reset["deter"][1], s_fresh["deter"][1])


def test_get_and_set_weights():
    agent = _agent("run.eval_state_mean=true")
    w = agent.get_weights()
    assert all(isinstance(v, np.ndarray) for v in w.values())
    assert all(v.dtype == np.float32 for k, v in w.items() if k != "_version")
    assert any(k.startswith("encoder.") for k in w) and any(k.startswith("actor.") for k in w)
    assert any(k.startswith("rssm.post_") for k in w) and any(k.startswith("rssm.gru") for k in w)
    assert not any(k.startswith(("decoder", "critic", "rssm.prior", "reward", "task"))
                   for k in w)
    n_actor_side = sum(v.size for v in w.values())
    n_all = sum(p.numel() for p in agent.wm.parameters())
    assert n_actor_side < n_all
    snapshot = {k: v.copy() for k, v in w.items()}
    agent.train_step(_batch())
    assert all(np.array_equal(w[k], snapshot[k]) for k in w)  # a copy, not a view
    other = _agent("run.eval_state_mean=true", seed=5)  # greedy acting: no sampling
    other.set_weights(agent.get_weights())
    obs = _obs(np.random.default_rng(0), 3, [True] * 3)
    assert np.array_equal(agent.policy(obs, None, greedy=True)[0],
                          other.policy(obs, None, greedy=True)[0])
    bad = dict(w)
    bad["actor.out.weight"] = np.zeros((2, 2), np.float32)
    with pytest.raises(ValueError, match="actor.out.weight"):
        other.set_weights(bad)
    with pytest.raises(ValueError, match="lack"):
        other.set_weights({k: v for k, v in w.items() if not k.startswith("actor.")})
    import pickle
    assert pickle.loads(pickle.dumps(w)).keys() == w.keys()  # crosses process boundaries


def test_set_weights_refuses_non_float_weights_and_versions_before_copying():
    """Int, bool and string arrays of the right shape were cast to float32 silently (or, a
    string last, failed after the other tensors were overwritten), and a policy kept weights
    whose ``_version`` then failed to parse: all refused before a tensor changes."""
    from mtd.model import Policy

    agent = _agent()
    w = agent.get_weights()
    last = list(k for k in w if k != "_version")[-1]
    policy = Policy(agent.cfg, K, A, IMG)
    for target in (agent, policy):
        before = {k: v.clone() for k, v in target.state_keys().items()} \
            if target is policy else {k: v.copy() for k, v in agent.get_weights().items()}
        for dtype in (np.int64, np.bool_, np.str_):
            bad = dict(w)
            bad[last] = w[last].astype(dtype)
            with pytest.raises(ValueError, match=f"weight {last!r} is .*, not a float array"):
                target.set_weights(bad)
        # NaN, inf, float64 beyond float32 (inf once cast): a diverged learner's weights made
        # every env take the last action (the sampler's clamp on NaN logits)
        for value in (np.nan, np.inf, 1e300):
            bad = dict(w)
            bad[last] = np.full(w[last].shape, value, np.float64)
            with pytest.raises(ValueError, match=f"weight {last!r} holds non-finite values"):
                target.set_weights(bad)
        for version in (np.array([1, 2]), np.float64(3.0), "7", np.int64(-5)):
            bad = {**w, "_version": version}  # the agent took these too
            with pytest.raises(ValueError, match="_version must be one integer >= 0"):
                target.set_weights(bad)
        after = {k: v.clone() for k, v in target.state_keys().items()} \
            if target is policy else agent.get_weights()
        assert all(np.array_equal(np.asarray(before[k]), np.asarray(after[k])) for k in before)
    assert policy.version == -1
    policy.set_weights(w)
    assert policy.version == int(w["_version"])


def test_agent_rejects_bad_arguments():
    with pytest.raises(ValueError, match="horizon"):
        _agent("behavior.horizon=1")
    with pytest.raises(ValueError, match="num_tasks"):
        Agent(_cfg(), 0, A, IMG, device="cpu")
    with pytest.raises(KeyError, match="mask"):
        _agent().train_step({k: v for k, v in _batch().items() if k != "mask"})


def _changed(**arrays):
    batch = _batch()
    for key, fn in arrays.items():
        batch[key] = fn(batch[key])
    return batch


@pytest.mark.parametrize("batch, match", [
    # a (B, L, 1) reward broadcast silently into a wrong reward loss when B == L
    (lambda: _changed(reward=lambda r: r[..., None]), r"'reward' has shape \(8, 16, 1\); must "
                                                      r"be \(B, L\) = \(8, 16\)"),
    (lambda: _changed(task=lambda t: t[..., 0]), r"'task' has shape \(8, 16\); must be "
                                                 r"\(B, L, K\) = \(8, 16, 3\)"),
    (lambda: _changed(task=lambda t: np.concatenate([t, 0 * t[..., :1]], -1)),
     r"\(B, L, K\) = \(8, 16, 3\)"),
    (lambda: _changed(image=lambda x: x[..., :2]), r"\(B, L, H, W, 3\) = \(8, 16, 32, 32, 3\)"),
    (lambda: _changed(task=lambda t: 0 * t), "one-hot label at every step"),
    (lambda: _changed(action=lambda a: a + 0.5), "'action' must hold int64 values, got"),
    (lambda: _changed(action=lambda a: a + A), r"'action' must lie in \[0, 5\)"),
    (lambda: _changed(is_first=lambda f: f * 0.5), "'is_first' must hold bool values"),
    (lambda: _changed(mask=lambda m: m.astype(str)), "'mask' must be float32"),
    (lambda: _changed(reward=lambda r: r + np.inf), "'reward' holds non-finite values"),
    # a cont of 5 gave a negative Bernoulli log-loss, a mask of -1 zero task losses, a mask
    # of 0.5 started imagination as 1 did
    (lambda: _changed(cont=lambda c: c * 5), "'cont' must be 0 or 1 at every step, got 5 "
                                             "at window 0, step 0"),
    (lambda: _changed(mask=lambda m: m - 1), "'mask' must be 0 or 1"),
    (lambda: _changed(mask=lambda m: m * 0.5), "'mask' must be 0 or 1"),
    (lambda: _changed(valid=lambda v: v * 0.5), "'valid' must be 0 or 1"),
    (lambda: {k: v[:0] for k, v in _batch().items()}, "B=0 windows of L=16 steps"),
    (lambda: {k: v[:, :0] for k, v in _batch().items() if k in BATCH_KEYS},
     "B=8 windows of L=0 steps"),
])
def test_train_step_refuses_a_batch_off_the_contract(batch, match):
    agent = _agent()
    before = _params(agent)
    with pytest.raises(ValueError, match=match):
        agent.train_step(batch())
    with pytest.raises(ValueError, match=match):
        agent.loss_metrics(batch())
    assert agent.updates == 0
    assert all(torch.equal(before[k], v) for k, v in _params(agent).items())


def test_train_step_takes_batches_in_other_lossless_dtypes():
    batch = _changed(action=lambda a: a.astype(np.int16), is_first=lambda f: f.astype(np.uint8),
                     reward=lambda r: r.astype(np.float64))
    a, b = _agent(), _agent()
    assert a.train_step(batch) == b.train_step(_batch())


def test_no_ray_in_the_learning_core():
    """docs/runtime.md: mtd/envs, mtd/replay, mtd/model, mtd/metrics and mtd/loop.py never
    import Ray, in their source or through what they import (a fresh interpreter)."""
    import subprocess
    import sys
    from pathlib import Path

    import mtd.model

    core = ["mtd.envs", "mtd.replay", "mtd.model", "mtd.metrics", "mtd.loop"]
    code = f"import sys; import {', '.join(core)}; print('ray' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, cwd=Path(mtd.model.__file__).parents[2])
    assert out.stdout.strip() == "False", out.stdout + out.stderr
    root = Path(mtd.model.__file__).parents[1]
    files = [root / "metrics.py", root / "loop.py"]
    for package in ("envs", "replay", "model"):
        files += sorted((root / package).glob("*.py"))
    assert len(files) > 20
    for path in files:
        text = path.read_text()
        assert "import ray" not in text and "from ray" not in text, path


def test_learner_benchmark_runs(capsys):
    from mtd.bench import learner

    assert learner.main(["--config", "test", "--repeats", "1", "--warmup", "0",
                         "--threads", "0", "--tasks", "3", "--actions", "4"]) == 0
    out = capsys.readouterr().out
    import re

    for mode in ("fp32 eager", "fast path"):
        assert re.search(rf"^  {mode}\s+median\s+\d+\.\d+ s  min\s+\d+\.\d+ s", out, re.M), mode
    assert re.search(r"speed-up of the fast path: \d+\.\d+x \(medians\)", out)
    assert "loss agreement: 7 of 7 losses agree" in out
    assert "gradient agreement" in out and "LayerNorm weights and biases" in out
    assert "machine:" in out
    assert "matrix products alone" not in out  # the test preset's fast path is float32 here


def test_learner_benchmark_judges_the_fast_paths_losses(capsys, monkeypatch):
    """The bench's agreement check runs the timed code (a first train_step of each path from
    the same weights) on a real bf16 fast path, and fails, exit 1, when the fast path computes
    another loss: here its reward head's output layer scaled by 1.5 (a broken kernel would
    look alike), which moves the reward loss far beyond bf16 rounding."""
    from mtd.bench import learner

    argv = ["--config", "test", "--set", "run.precision=bf16", "--repeats", "1", "--warmup",
            "0", "--threads", "0", "--tasks", "3", "--actions", "4", "--nudges", "2"]
    assert learner.main(argv) == 0
    out = capsys.readouterr().out
    assert "precision bf16 -> bf16" in out and "loss agreement: 7 of 7 losses agree" in out
    # what the chip gains from bf16 on products alone, the ceiling of a precision speed-up
    assert re.search(r"^matrix products alone \(768 x 2048 x 3072, .*\): fp32 \d+\.\d+ TFLOPS, "
                     r"bf16 \d+\.\d+ TFLOPS: \d+\.\d+x", out, re.M), out
    real = learner._agent

    def broken(cfg, precision, args):
        agent = real(cfg, precision, args)
        if precision != "fp32":
            with torch.no_grad():
                agent.wm.reward.out.weight.mul_(1.5)
                agent.wm.reward.out.bias.add_(0.5)
        return agent

    monkeypatch.setattr(learner, "_agent", broken)
    assert learner.main(argv) == 1
    out = capsys.readouterr().out
    assert re.search(r"^  reward_loss .* DIFFERS$", out, re.M), out
    assert "losses agree; differ: reward_loss" in out


def test_learner_benchmark_compile_ab(capsys, monkeypatch):
    """``--compile-ab`` times a run.compile=true agent beside the fast path (the compiler
    itself replaced by the identity here: the compiled update is tested above)."""
    from mtd.bench import learner

    compiled = []
    monkeypatch.setattr(torch, "compile", lambda fn, **kw: compiled.append(fn) or fn)
    args = ["--config", "test", "--repeats", "2", "--warmup", "0", "--threads", "0",
            "--tasks", "3", "--actions", "4", "--skip-fp32", "--compile-ab"]
    assert learner.main(args) == 0
    out = capsys.readouterr().out
    assert "first compiled update (compilation):" in out
    assert "fast compiled median" in out and "speed-up of compiling it:" in out
    assert "fp32 eager" not in out and len(compiled) == 4  # encoder, decoder, two steps
    with pytest.raises(SystemExit):
        learner.main(args + ["--set", "run.compile=true"])
    assert "leave run.compile false" in capsys.readouterr().err


def test_weight_decay_is_decoupled_and_not_scaled_by_the_learning_rate():
    # DreamerV2: w <- (1 - wd) w before the Adam step; with zero gradients only the decay acts
    agent = _agent("optim.weight_decay=0.01", "optim.model_lr=0.001")
    w = agent.wm.reward.out.weight
    before = w.detach().clone()
    w.grad = torch.zeros_like(w)
    agent.model_opt.step()
    torch.testing.assert_close(w.detach(), 0.99 * before)


def test_run_compile_compiles_the_recurrent_steps_and_matches_eager(monkeypatch, tmp_path):
    """``run.compile``: the encoder, the decoder, the posterior loop's step (where the fused
    CPU loop does not apply, as on CUDA: turned off here) and the rollout's step run compiled
    (inductor, C++ on CPU, a fresh cache), without graph breaks, and two updates on batches
    with different numbers of imagination starts (the rollout's step recompiles once, with a
    dynamic batch; nothing else recompiles) give the eager float32 path's metrics and
    weights."""
    from torch._dynamo.utils import counters

    from mtd.model import fused, observe_loop

    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "inductor"))
    monkeypatch.setattr(observe_loop, "enabled", lambda: False)
    monkeypatch.setattr(fused, "_AVAILABLE", None)  # as in a fresh process: resolved lazily
    monkeypatch.setattr(fused, "_NUMBA", None)
    torch._dynamo.reset()
    counters.clear()
    try:
        eager = _agent("run.precision=fp32")
        comp = _agent("run.precision=fp32", "run.compile=true")
        assert eager.imagine_step is None and not eager.wm.compiled
        assert set(comp.wm.compiled) == {"encoder", "decoder", "observe_step"}
        # resolved before any tracing (bf16 graphs would guard on them and recompile)
        assert fused._AVAILABLE is not None and fused._NUMBA is not None
        calls = {"observe": 0, "imagine": 0}

        def counted(name, fn):
            def call(*args):
                calls[name] += 1
                return fn(*args)
            return call

        comp.wm.compiled["observe_step"] = counted("observe", comp.wm.compiled["observe_step"])
        comp.imagine_step = counted("imagine", comp.imagine_step)
        starts = []
        for seed in (0, 1):
            batch = _batch(seed)
            batch["mask"][0, : 4 * seed] = 0  # fewer starts in the second
            starts.append(batch["mask"].sum())
            m1, m0 = comp.train_step(batch), eager.train_step(batch)
            assert m0.keys() == m1.keys()
            for k in m0:
                assert m1[k] == pytest.approx(m0[k], rel=1e-4, abs=1e-5), k
        assert starts[0] != starts[1]
        L, H = _batch()["action"].shape[1], eager.cfg.behavior.horizon
        assert calls == {"observe": 2 * (L - 1), "imagine": 2 * H}  # step 0 of a loop: eager
        assert not counters["graph_break"], dict(counters["graph_break"])
        # encoder, decoder, the loop's step, the rollout's step and its dynamic recompilation:
        # nothing else recompiles
        assert counters["stats"]["unique_graphs"] == 5, dict(counters["stats"])
        pe, pc = _params(eager), _params(comp)
        for k in pe:
            assert torch.allclose(pc[k], pe[k], rtol=1e-4, atol=1e-6), k
    finally:
        torch._dynamo.reset()


@pytest.mark.parametrize("onehot", [False, True])
def test_actor_and_critic_losses_match_the_documented_formulas(onehot, monkeypatch):
    """docs/model.md / behavior.py: r_t, d_t = gamma * P(cont | s_t) (d_0 = gamma * real cont),
    R_t = r_t + d_t ((1 - 0.95) v_{t+1} + 0.95 R_{t+1}), R_H = v_H (slow critic),
    w_t = prod_{k<t} d_k; actor on states 0..H-2 with a_t and sg(R_{t+1} - v_t),
    critic on states 0..H-1 against R_t, both weighted by w_t. ``onehot``: the imagined
    states kept as OneHotStates (the size threshold lowered), else as one tensor."""
    import mtd.model.agent as agent_mod
    from mtd.model import Agent, behavior, fused, random_batch

    K, A, IMG = 3, 5, (32, 32, 3)
    cfg = load_config("test", ["model.encoder_kernels=[4,4,4]", "model.decoder_kernels=[5,6,6]",
                               "behavior.horizon=5", "run.precision=fp32"])
    agent = Agent(cfg, K, A, IMG, device="cpu", seed=0)
    seen = {}
    real = agent_mod.imagine_and_losses

    def spy(*args):
        seen["args"] = args
        return real(*args)

    monkeypatch.setattr(agent_mod, "imagine_and_losses", spy)
    agent.train_step(random_batch(8, 16, K, A, IMG, seed=0))
    h, z, task, cont = seen["args"][4:8]
    assert set(cont.tolist()) == {0.0, 1.0}
    torch.manual_seed(1)
    with torch.no_grad():  # rewards, values and a policy far from constant / uniform
        agent.wm.reward.out.bias.add_(1.0)
        agent.wm.reward.out.weight.add_(torch.randn_like(agent.wm.reward.out.weight))
        agent.slow_critic.out.bias.add_(3.0)
        agent.slow_critic.out.weight.add_(torch.randn_like(agent.slow_critic.out.weight))
        agent.critic.out.weight.add_(torch.randn_like(agent.critic.out.weight))
        agent.actor.out.weight.add_(3 * torch.randn_like(agent.actor.out.weight))
    real_imagine = behavior.imagine

    def imagine(*args, **kw):
        seen["inp"], seen["actions"] = real_imagine(*args, **kw)
        return seen["inp"], seen["actions"]

    monkeypatch.setattr(behavior, "imagine", imagine)
    if onehot:
        monkeypatch.setattr(fused, "MIN_ELEMENTS", 0)
    actor_loss, critic_loss, _ = behavior.imagine_and_losses(
        agent.wm, agent.actor, agent.critic, agent.slow_critic, h, z, task, cont, cfg,
        torch.Generator().manual_seed(0), agent.precision)

    assert isinstance(seen["inp"], OneHotStates) == onehot
    inp = seen["inp"].full() if onehot else seen["inp"]  # the losses below: on the tensor
    inp, actions = inp.float(), seen["actions"]
    H, F, gamma, lam, eta = cfg.behavior.horizon, h.shape[1] + z.shape[1], 0.99, 0.95, 3e-3
    assert inp.shape[0] == H + 1 and actions.shape[0] == H
    with torch.no_grad():
        r = agent.wm.reward(inp[..., :F]).squeeze(-1)
        d = gamma * torch.sigmoid(agent.wm.cont(inp[..., :F]).squeeze(-1))
        d[0] = gamma * cont
        v = agent.slow_critic(inp).squeeze(-1)
        R = torch.empty(H, inp.shape[1])
        nxt = v[H]
        for t in reversed(range(H)):
            nxt = R[t] = r[t] + d[t] * ((1 - lam) * v[t + 1] + lam * nxt)
        w = torch.cumprod(torch.cat([torch.ones_like(d[:1]), d[:-1]]), 0)
        logp = torch.log_softmax(agent.actor(inp[:-2]), -1)
        logp_a = logp.gather(-1, actions[:-1, :, None]).squeeze(-1)
        ent = -(logp.exp() * logp).sum(-1)
        actor_want = -(w[:-2] * (logp_a * (R[1:] - v[:-2]) + eta * ent)).mean()
        critic_want = (w[:-1] * 0.5 * (agent.critic(inp[:-1]).squeeze(-1) - R) ** 2).mean()
    torch.testing.assert_close(actor_loss.detach(), actor_want, rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(critic_loss.detach(), critic_want, rtol=1e-4, atol=1e-6)


def test_a_checkpoint_with_a_negative_update_count_is_refused(tmp_path):
    """CK8: _check refuses an update count that is not a count (>= 0), in check_file and in
    load, before the agent changes."""
    from mtd import records
    from mtd.config import load_config
    from mtd.model import Agent
    from mtd.model.checkpoint import check_file

    cfg = load_config("test", ["model.encoder_kernels=[4,4,4]", "model.decoder_kernels=[5,6,6]"])
    agent = Agent(cfg, 3, 5, (32, 32, 3), device="cpu", seed=0)
    path = tmp_path / "a.mtd"
    agent.save(path)
    data = records.decode(path.read_bytes())
    data["meta"]["updates"] = -1
    bad = tmp_path / "bad.mtd"
    bad.write_bytes(records.encode(data))
    with pytest.raises(ValueError, match="update count is -1"):
        check_file(bad, cfg.model, 3, 5, (32, 32, 3))
    with pytest.raises(ValueError, match="update count is -1"):
        agent.load(bad)
    assert agent.updates == 0


_K, _A, _IMG = 3, 5, (32, 32, 3)


def _wm_agent(*overrides, seed=0):
    from mtd.config import load_config
    from mtd.model import Agent

    cfg = load_config("test", ["model.encoder_kernels=[4,4,4]", "model.decoder_kernels=[5,6,6]",
                               *overrides])
    return Agent(cfg, _K, _A, _IMG, device="cpu", seed=seed)


def _wm_batch(seed=0):
    from mtd.model import random_batch

    return random_batch(8, 16, _K, _A, _IMG, seed=seed)


def test_the_reward_head_is_trained_on_tanh_clipped_rewards():
    """WM7: design 7 / docs/model.md: the reward head is a unit Gaussian on tanh(r) under
    behavior.reward_transform=tanh (the default); "none" trains on r itself."""
    b = _wm_batch()
    big, bigger, one = ({k: v.copy() for k, v in b.items()} for _ in range(3))
    big["reward"][:] = 20.0      # tanh(20) == tanh(40) == 1 in float32
    bigger["reward"][:] = 40.0
    one["reward"][:] = 1.0
    tanh_agent = _wm_agent()
    m20, m40 = tanh_agent.loss_metrics(big), tanh_agent.loss_metrics(bigger)
    assert m20["reward_loss"] == m40["reward_loss"]
    raw = _wm_agent("behavior.reward_transform=none")  # same seed: same weights
    assert raw.loss_metrics(one)["reward_loss"] == pytest.approx(m20["reward_loss"], rel=1e-6)
    assert raw.loss_metrics(big)["reward_loss"] > 50 * m20["reward_loss"]


def test_the_world_model_state_resets_at_an_episode_start_inside_a_window():
    """WM9: docs/model.md: random_batch has an episode start mid-window (window 1, step L/2);
    "the model handles [it]: the state resets there". So nothing before it changes the
    posterior states from it on."""
    import torch

    agent = _wm_agent()
    b = _wm_batch()
    t = 8
    assert b["is_first"][1, t] and not b["is_first"][1, 1:t].any()
    changed = {k: v.copy() for k, v in b.items()}
    changed["image"][1, :t] = 255 - changed["image"][1, :t]
    changed["action"][1, 1:t] = (changed["action"][1, 1:t] + 1) % _A

    def states(batch):
        with torch.no_grad(), agent.precision.autocast():
            _, _, (h, z) = agent.wm.loss(agent._tensors(batch), None, agent.cfg)
        return h, z

    (h1, z1), (h2, z2) = states(b), states(changed)
    assert not torch.equal(h1[1, :t], h2[1, :t])  # the change reaches the steps before it
    assert torch.equal(h1[1, t:], h2[1, t:]) and torch.equal(z1[1, t:], z2[1, t:])


def test_the_posterior_takes_the_task_label():
    """WM10: design 7 change 2: q(z | h, x, tau). A different label at every real step moves
    the posterior, so the KL and posterior entropy change (the prior takes no task)."""
    b = _wm_batch()
    changed = {k: v.copy() for k, v in b.items()}
    changed["task"] = np.roll(changed["task"], 1, axis=-1)
    agent = _wm_agent()
    m1, m2 = agent.loss_metrics(b), agent.loss_metrics(changed)
    assert m1["kl_loss"] != m2["kl_loss"] and m1["post_entropy"] != m2["post_entropy"]
    assert m1["image_loss"] != m2["image_loss"]


def test_task_accuracy_counts_only_unmasked_steps():
    """WM11: design 6: masked steps (after the label's task-terminal step) carry no weight on
    task prediction; the task_accuracy metric is a mean over the unmasked steps. The task
    head is made to always predict task 0; labels are 0 where mask is 1, 1 elsewhere."""
    import torch

    agent = _wm_agent()
    with torch.no_grad():
        agent.wm.task.out.weight.zero_()
        agent.wm.task.out.bias.copy_(torch.tensor([10.0, 0.0, 0.0]))
    b = _wm_batch()
    assert ((b["mask"] == 0) & (b["valid"] == 1)).any()
    labels = np.where(b["mask"] == 1, 0, 1)
    b["task"] = np.eye(_K, dtype=np.float32)[labels]
    assert agent.loss_metrics(b)["task_accuracy"] == 1.0


def test_the_kl_free_nats_come_from_the_config():
    """WM12: loss.kl_free is the free-nats floor of both KL terms (design 7: 0 for the paper,
    1.0 in configs/tiny.yaml)."""
    b = _wm_batch()
    m0 = _wm_agent("loss.kl_free=0.0").loss_metrics(b)
    assert m0["kl_loss"] == pytest.approx(m0["kl"], rel=1e-5)  # both balance terms equal KL
    assert _wm_agent("loss.kl_free=1000.0").loss_metrics(b)["kl_loss"] == pytest.approx(1000.0)


def _policy(*overrides, seed=0):
    from mtd.config import load_config
    from mtd.model import Policy

    cfg = load_config("test", ["model.encoder_kernels=[4,4,4]", "model.decoder_kernels=[5,6,6]",
                               *overrides])
    return Policy(cfg, 3, 5, (32, 32, 3), seed=seed)


def _one_obs(n, first):
    rng = np.random.default_rng(0)
    one = {"image": rng.integers(0, 256, (1, 32, 32, 3), dtype=np.uint8),
           "task": np.eye(3, dtype=np.float32)[[1]]}
    obs = {k: np.repeat(v, n, axis=0) for k, v in one.items()}
    obs["is_first"] = np.full(n, first)
    return obs


def test_no_state_means_every_env_starts_now_whatever_is_first_says(one_thread):
    """P1 (policy docstring: the state ``None`` stands for "all envs start now": zero state
    and zero previous action, as at is_first)."""
    pol = _policy("run.eval_state_mean=true")  # greedy acting without sampling
    a1, s1 = pol(_one_obs(2, True), None, greedy=True)
    a2, s2 = pol(_one_obs(2, False), None, greedy=True)
    assert np.array_equal(a1, a2)
    for key in s1:
        assert torch.equal(s1[key], s2[key]), key


def test_env_actor_policy_follows_run_eval_state_mean(one_thread):
    """P5: with run.eval_state_mean the Policy's greedy latent is the posterior's mode (the
    same observation gives the same latent in every env), as Agent.policy's; without it the
    latent is sampled (DreamerV2's evaluation)."""
    obs = _one_obs(64, True)
    _, s_mode = _policy("run.eval_state_mean=true")(obs, None, greedy=True)
    _, s_samp = _policy("run.eval_state_mean=false")(obs, None, greedy=True)
    assert len(np.unique(s_mode["stoch"].numpy(), axis=0)) == 1
    assert len(np.unique(s_samp["stoch"].numpy(), axis=0)) > 1


def test_is_first_clears_a_non_finite_carried_state(one_thread):
    """The reset at is_first was a product (NaN * 0 = NaN): a state that bad weights had made
    NaN survived every later reset and every good set of weights, and the env actor acted
    with the sampler's clamp (the last action) until restarted."""
    pol = _policy("run.eval_state_mean=true")
    obs = _one_obs(2, True)
    _, fresh = pol(obs, None, greedy=True)
    poisoned = {"deter": torch.full_like(fresh["deter"], float("nan")),
                "stoch": torch.full_like(fresh["stoch"], float("inf")),
                "action": fresh["action"].clone()}
    _, reset = pol(obs, poisoned, greedy=True)
    for key in fresh:
        assert torch.equal(reset[key], fresh[key]), key
    obs["is_first"] = np.array([True, False])  # only where the episode starts
    _, half = pol(obs, poisoned, greedy=True)
    assert torch.isfinite(half["deter"][0]).all() and torch.isnan(half["deter"][1]).all()


def test_is_first_zeroes_the_carried_previous_action(one_thread):
    """P6 (policy docstring: ``h_t = GRU(h_{t-1}, [z_{t-1}, a_{t-1}])``, state *and action*
    zeroed where is_first). The carried action here is 3, not the 0 of a fresh state, so a
    previous action that leaks through shows."""
    pol = _policy("run.eval_state_mean=true")
    obs = _one_obs(2, True)
    _, fresh = pol(obs, None, greedy=True)
    g = torch.Generator().manual_seed(0)
    carried = {"deter": torch.randn(2, fresh["deter"].shape[1], generator=g),
               "stoch": fresh["stoch"].flip(-1).clone(),
               "action": torch.tensor([3, 3])}
    _, reset = pol(obs, carried, greedy=True)
    for key in fresh:
        assert torch.equal(reset[key], fresh[key]), key


def _task_columns(x, k):
    """The last ``k`` columns of an actor / critic input (a tensor, or OneHotStates)."""
    full = x.full() if isinstance(x, OneHotStates) else x
    return full[..., -k:].float()


@pytest.mark.parametrize("onehot_states", [False, True])
def test_actor_and_critic_see_the_start_states_label_at_every_imagined_step(monkeypatch,
                                                                             onehot_states):
    """pi(a | h, z, tau) and v(h, z, tau) with the window's label held fixed (issue 4, design
    7): every input the actor, critic and slow critic get during an update carries, row by
    row, the label of its start state. (An audit zeroed the label in imagination and every
    test passed: the label also reaches behaviour through the posterior's z.)"""
    from mtd.model import fused

    if onehot_states:  # the one-hot state form (OneHotStates) at this size too
        monkeypatch.setattr(fused, "MIN_ELEMENTS", 0)
    from mtd.model import behavior

    agent = _agent()
    names = {id(agent.actor): "actor", id(agent.critic): "critic",
             id(agent.slow_critic): "slow_critic"}
    seen = []
    for name in ("actor", "critic", "slow_critic"):  # the rollout's calls (tensor states)
        getattr(agent, name).register_forward_pre_hook(
            lambda mod, args, name=name: seen.append((name, args[0])))
    heads = behavior._heads

    def spy(mlp, inp, width=None):  # the losses' calls, tensor or one-hot states
        if width is None and id(mlp) in names:
            seen.append((names[id(mlp)], inp))
        return heads(mlp, inp, width)

    monkeypatch.setattr(behavior, "_heads", spy)
    b = _batch()
    agent.train_step(b)
    starts = torch.from_numpy(b["task"].reshape(-1, K)[b["mask"].reshape(-1) > 0])
    assert {name for name, _ in seen} == {"actor", "critic", "slow_critic"}
    kinds = set()
    for name, x in seen:
        kinds.add(type(x).__name__)
        cols = _task_columns(x, K)
        assert cols.shape[-2:] == starts.shape, (name, cols.shape)
        assert torch.equal(cols, starts.expand_as(cols)), name
    assert ("OneHotStates" in kinds) == onehot_states, kinds
    # and the heads use it: another label with the same (h, z) moves both
    x = seen[0][1]
    x = (x.full() if isinstance(x, OneHotStates) else x).float().clone()
    y = x.clone()
    y[..., -K:] = torch.roll(y[..., -K:], 1, dims=-1)
    with torch.no_grad():
        assert not torch.allclose(agent.actor(x), agent.actor(y))
        assert not torch.allclose(agent.critic(x), agent.critic(y))


def test_the_acting_posterior_takes_the_task():
    """Acting runs q(z | h, x, tau) too: with the same images, resets and weights, another
    task gives another latent (greedy, the posterior's mean: no sampling in between)."""
    agent = _agent("run.eval_state_mean=true")
    obs = _obs(np.random.default_rng(0), 6, [True] * 6)
    other = {**obs, "task": np.roll(obs["task"], 1, axis=-1)}
    seen = []
    agent.actor.register_forward_pre_hook(lambda mod, args: seen.append(args[0]))
    _, s1 = agent.policy(obs, None, greedy=True)
    _, s2 = agent.policy(other, None, greedy=True)
    assert torch.equal(s1["deter"], s2["deter"])  # h_1 comes before x_1 and tau
    assert not torch.allclose(s1["stoch"], s2["stoch"])
    # and pi(a | h, z, tau) acts on the task too
    assert len(seen) == 2
    for x, o in zip(seen, (obs, other)):
        assert torch.equal(x[:, -K:].float(), torch.from_numpy(o["task"]))


def _record_stepped_norms(agent) -> dict:
    """{optimiser: the global gradient norm its step() sees}, filled as the agent trains."""
    stepped = {}
    for name, opt in agent.optimizers.items():
        def step(*args, _opt=opt, _name=name, _step=opt.step, **kwargs):
            grads = [p.grad for g in _opt.param_groups for p in g["params"] if p.grad is not None]
            stepped[_name] = float(torch.linalg.vector_norm(
                torch.stack([torch.linalg.vector_norm(g) for g in grads])))
            return _step(*args, **kwargs)
        opt.step = step
    return stepped


def test_each_optimiser_clips_its_own_gradient_norm():
    """optim.grad_clip (100 in the paper preset): the norm each optimiser steps with is at
    most the clip, and train_step reports the norm before clipping."""
    clip = 1e-3
    agent = _agent(f"optim.grad_clip={clip}")
    stepped = _record_stepped_norms(agent)
    m = agent.train_step(_batch())
    assert set(stepped) == {"model", "actor", "critic"}
    for name in stepped:
        assert m[f"{name}_grad_norm"] > 10 * clip  # clipping had work to do
        assert stepped[name] == pytest.approx(clip, rel=1e-4), name
    loose = _agent("optim.grad_clip=1e9")
    stepped = _record_stepped_norms(loose)
    m = loose.train_step(_batch())
    for name in stepped:  # nothing to clip: the norm stepped with is the reported one
        assert stepped[name] == pytest.approx(m[f"{name}_grad_norm"], rel=1e-4), name
