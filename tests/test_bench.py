"""The benchmarks' command lines: bad numbers are usage errors (exit 2) before any work, and
the system bench's report line survives a run too short to have learned weights."""

import re

import pytest


@pytest.mark.parametrize("module,argv,message", [
    ("env", ["--steps", "0"], "--steps must be at least 1, got 0"),  # divided by it
    ("env", ["--block", "0"], "--block must be at least 1, got 0"),
    ("env", ["--resets", "0"], "--resets must be at least 1, got 0"),  # median of nothing
    ("replay", ["--repeats", "1"], "--repeats must be at least 2, got 1"),  # quantiles
    ("strategies", ["--seeds", "0"], "--seeds must be at least 1, got 0"),
    ("learner", ["--config", "test", "--repeats", "0"], "--repeats must be at least 1, got 0"),
    ("learner", ["--config", "test", "--compile-ab", "--set", "run.compile=true"],
     "--compile-ab compares against run.compile=true"),  # after minutes of checks, before
    ("learner", ["--config", "test", "--device", "tpu"], "--device 'tpu'"),
    ("training", ["--config", "tiny", "--device", "tpu"], "--device 'tpu'"),
    ("training", ["--config", "tiny", "--strategy", "bogus"], "--strategy: unknown strategy"),
    ("training", ["--config", "tiny", "--strategy", " "], "--strategy: strategy ' ' is empty"),
    ("peer", ["--config", "test", "--repeats", "0"], "--repeats must be at least 1, got 0"),
    ("peer", ["--config", "test", "--precisions", "64-true"], "invalid choice: '64-true'"),
    ("peer", ["--config", "test", "--set", "model.encoder_kernels=[3,3,3,3]"],
     "sheeprl's DreamerV2 has the kernels [4, 4, 4, 4] / [5, 5, 6, 6] only"),
    ("peer", ["--config", "test", "--set", "run.device=cuda"], "runs on the CPU only"),
    # a bad preset or key reads as mtd.launch says it, not as a ConfigError traceback
    ("training", ["--config", "nope"], "unknown config 'nope': give a preset name"),
    ("learner", ["--config", "test", "--set", "replay.bach=2"],
     "unknown config key 'replay.bach'; did you mean replay.batch"),
    ("peer", ["--config", "nope"], "unknown config 'nope'"),
    ("strategies", ["--strategies", "nr,bogus"], "--strategies: unknown strategy 'bogus'"),
    ("strategies", ["--strategies", ","], "--strategies ',' names no strategy"),
    ("strategies", ["--set", "model.deter=x"], "config key 'model.deter' expects int"),
    # budgets that cannot train: an untrained agent's scores, or a traceback after minutes
    ("strategies", ["--steps", "100"], "--steps 100 must be at least 502: the prefill of 500"),
    ("system", ["--run-steps", "509"], "--run-steps 509 must be at least 510"),
    ("system", ["--seconds", "0"], "--seconds must be positive, got 0.0"),  # divided by it
    ("env", ["--seed", "-1"], "--seed must be an integer in [0, 2**32), got -1"),
    ("replay", ["--seed", str(2**32)], "--seed must be an integer in [0, 2**32)"),
    ("training", ["--config", "tiny", "--seed", "-1"], "--seed must be an integer in"),
    ("training", ["--config", "tiny", "--json", "/no/such/folder/t.json"],
     "--json '/no/such/folder/t.json': its folder does not exist"),  # after the whole run
    ("system", ["--skip", "fleet,bogus"], "--skip: unknown part 'bogus'; the parts are fleet"),
    ("system", ["--act-envs", "8,x"], "--act-envs '8,x': give a comma list"),
    ("system", ["--skip", "fleet,act", "--run-config", "nope"], "unknown config 'nope'"),
    ("replay", ["--persist-steps", "-1"], "--persist-steps must be at least 0, got -1"),
    ("replay", ["--cores", "4096"], "--cores 4096: this process may use"),
])
def test_bad_numbers_are_usage_errors_before_any_work(capsys, module, argv, message):
    import importlib

    main = importlib.import_module(f"mtd.bench.{module}").main
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    captured = capsys.readouterr()
    assert message in captured.err, captured.err
    assert "machine:" not in captured.out  # nothing was measured (each prints it first)


@pytest.mark.skipif(__import__("torch").cuda.is_available(),
                    reason="needs a machine without CUDA")
@pytest.mark.parametrize("module,config", [("learner", "test"), ("training", "tiny")])
def test_device_cuda_without_cuda_is_a_usage_error(capsys, module, config):
    """It was a ValueError traceback (exit 1) after the bench's first lines."""
    test_bad_numbers_are_usage_errors_before_any_work(
        capsys, module, ["--config", config, "--device", "cuda"],
        "--device 'cuda': device 'cuda' requested but CUDA is not available")


@pytest.mark.parametrize("module", ["env", "replay", "learner", "system", "strategies",
                                    "training", "peer"])
def test_every_bench_help_shows_the_defaults(capsys, module):
    """A bare ``python -m mtd.bench training`` runs the paper-size model: --help says so."""
    import importlib

    with pytest.raises(SystemExit) as exit_info:
        importlib.import_module(f"mtd.bench.{module}").main(["--help"])
    assert exit_info.value.code == 0
    out = " ".join(capsys.readouterr().out.split())
    assert "(default: " in out
    if module in ("learner", "training", "peer"):
        assert "--config CONFIG preset name or YAML path (default: paper)" in out
    assert "(default: None)" not in out and "(default: False)" not in out


@pytest.mark.parametrize("lag,shown", [(None, "no episode with learned weights"),
                                       (2.25, "2.2 updates")])
def test_system_bench_reports_a_run_without_learned_episodes(monkeypatch, capsys, lag, shown):
    """policy_lag_mean is null when no finished episode had learned weights (a short run):
    the report line raised a TypeError formatting it."""
    from mtd.bench import system

    summary = {"env_steps": 600, "updates": 10, "learner_updates_per_s": 3.0,
               "learner_wait_fraction": 0.1, "train_ratio_achieved": 0.1,
               "train_ratio_target": 0.1, "policy_lag_mean": lag}
    monkeypatch.setattr(system, "short_run", lambda *a: summary)
    assert system.main(["--skip", "fleet,act", "--run-steps", "600"]) == 0
    out = capsys.readouterr().out
    assert f"episodes' policy lag {shown}" in out, out


def test_peer_bench_without_sheeprl_says_how_to_install_it(monkeypatch, capsys):
    """sheeprl is not a dependency: without it the peer bench exits 2 naming the make target,
    before building anything."""
    import sys

    from mtd.bench import peer

    monkeypatch.setitem(sys.modules, "sheeprl", None)  # import sheeprl raises ImportError
    assert peer.main(["--config", "test"]) == 2
    captured = capsys.readouterr()
    assert "needs sheeprl 0.8.4 importable" in captured.err
    assert "make peer-site" in captured.err
    assert "machine:" not in captured.out


def test_peer_overrides_size_sheeprl_as_our_config():
    from mtd.bench.peer import peer_overrides
    from mtd.config import apply_overrides, load_config

    cfg = apply_overrides(load_config("paper"), ["model.hidden=768", "replay.length=40"])
    ov = peer_overrides(cfg, "bf16-mixed")
    assert ov[0] == "exp=dreamer_v2_crafter" and "algo.mlp_keys.encoder=[]" in ov
    for item in ("fabric.precision=bf16-mixed", "algo.compile.enabled=False",
                 "algo.per_rank_batch_size=16", "algo.per_rank_sequence_length=40",
                 "algo.horizon=15", "algo.gamma=0.999", "algo.lmbda=0.95",
                 "algo.layer_norm=True", "algo.dense_units=400", "algo.mlp_layers=4",
                 "algo.world_model.stochastic_size=32", "algo.world_model.discrete_size=32",
                 "algo.world_model.recurrent_model.recurrent_state_size=1024",
                 "algo.world_model.transition_model.hidden_size=768",
                 "algo.world_model.representation_model.hidden_size=768",
                 "algo.world_model.encoder.cnn_channels_multiplier=48",
                 "algo.world_model.use_continues=True"):
        assert item in ov, item
    laptop = peer_overrides(load_config("laptop"), "32-true", compile_=True)
    assert "algo.world_model.stochastic_size=16" in laptop
    assert "algo.compile.enabled=True" in laptop
    with pytest.raises(ValueError, match="peer precision 'fp32'; valid: 32-true"):
        peer_overrides(cfg, "fp32")


def test_peer_batch_is_our_batch_in_sheeprls_layout():
    import numpy as np

    from mtd.bench.peer import peer_batch
    from mtd.model import random_batch

    batch = random_batch(3, 7, 4, 5, (64, 64, 3), seed=1)
    data = peer_batch(batch, 5)
    assert data["rgb"].shape == (7, 3, 3, 64, 64) and data["rgb"].dtype.is_floating_point
    assert np.array_equal(data["rgb"][2, 1].permute(1, 2, 0).numpy(),
                          batch["image"][1, 2].astype(np.float32))  # time-major, CHW, 0..255
    assert data["actions"].shape == (7, 3, 5)
    assert np.array_equal(data["actions"].argmax(-1).numpy(), batch["action"].T)
    assert data["actions"].sum(-1).eq(1).all()
    for key in ("rewards", "terminated", "truncated", "is_first"):
        assert data[key].shape == (7, 3, 1), key
    assert np.array_equal(data["terminated"][..., 0].numpy(), 1 - batch["cont"].T)
    assert np.array_equal(data["is_first"][..., 0].numpy(), batch["is_first"].T.astype(np.float32))
    assert np.array_equal(data["rewards"][..., 0].numpy(), batch["reward"].T)
    assert not data["truncated"].any()


def test_peer_bench_counts_an_updates_products():
    """The work line: torch's flop counter over one train_step, 2 m k n per product."""
    import torch

    from mtd.bench.peer import _counted_flops

    class Fake:
        def train_step(self, batch):
            return batch @ batch.T  # (6 x 4) @ (4 x 6): 2 * 6 * 4 * 6

    assert _counted_flops(Fake(), torch.ones(6, 4)) == 2 * 6 * 4 * 6


def test_peer_check_finds_a_network_the_updates_left_alone():
    """Every parameter tensor of sheeprl's three networks must move: one frozen tensor (a
    gradient that never reached it, an optimiser not stepped) names its network."""
    import torch

    from mtd.bench.peer import PeerAgent

    peer = PeerAgent.__new__(PeerAgent)  # the check only, without sheeprl
    peer.wm, peer.actor, peer.critic = (torch.nn.Linear(3, 2) for _ in range(3))
    snap = peer.snapshot()
    with torch.no_grad():
        for net in (peer.wm, peer.actor, peer.critic):
            for p in net.parameters():
                p.add_(1e-4)  # an Adam step's size
        peer.actor.bias.sub_(1e-4 - 1e-10)  # as weight decay alone would move it
    assert peer.unmoved(snap) == ["actor"]


def test_learner_speedups_use_only_the_rounds_both_paths_ran():
    """With --fp32-repeats below --repeats the fast path's extra rounds ran alone, under
    another load: the medians and minima took them (2.29x by medians against 2.15x by pairs
    in one documented run); every ratio now comes from the paired rounds."""
    from mtd.bench.learner import _speedup

    line = _speedup([4.0, 4.0], [1.0, 2.0, 0.1])  # the third fast round ran alone
    assert line == "2.67x (medians), 4.00x (minima), 3.00x (median of 2 interleaved pairs)"


def test_strategies_bench_evaluates_every_run_on_the_same_worlds_apart_from_training(
        monkeypatch, capsys):
    """Each run was evaluated on env seeds 10_000 + seed onward (seed s and s + 1 shared all
    but one world, seed 10 trained on seed 0's): now one set for all runs and the random
    policy, none of them a training env's seed (the real evaluation, with training replaced:
    the worlds are the seeds make_env gets)."""
    from types import SimpleNamespace

    import mtd.loop
    from mtd.bench import strategies

    made, trained = [], []
    real_make_env = mtd.loop.make_env
    scores = {"overall_score": 1.0, "assigned_score": 1.0, "assigned_rates": [1.0]}

    def fake_train(cfg, strategy, steps, seed=0):
        trained.append(set(mtd.loop.train_env_seeds(seed, cfg.run.envs_per_actor)))
        made.append(set())
        return SimpleNamespace(policy=None), SimpleNamespace(scores=lambda: scores)

    def recording_make_env(cfg, seed):
        made[-1].add(seed)
        return real_make_env(cfg, seed=seed)

    made.append(set())  # the random policy's evaluation comes first
    monkeypatch.setattr(mtd.loop, "train", fake_train)
    monkeypatch.setattr(mtd.loop, "make_env", recording_make_env)
    assert strategies.main(["--strategies", "ac", "--seeds", "11", "--eval-episodes", "20",
                            "--steps", "600"]) == 0
    assert len(trained) == 11 and len(made) == 12  # 11 runs and the random policy
    assert len(made[0]) == 20 and all(worlds == made[0] for worlds in made)
    assert not made[0] & set().union(*trained)
    assert "ac " in capsys.readouterr().out


def test_env_and_replay_benches_run_end_to_end(capsys):
    """The lines docs/benchmarks.md and docs/replay.md quote, from short runs: figures are
    positive numbers, the compiled world generation makes Crafter's worlds, every strategy
    and weighting is timed."""
    from mtd.bench import env, replay

    assert env.main(["--steps", "200", "--block", "100", "--resets", "1"]) == 0
    out = capsys.readouterr().out
    rates = re.search(r"plain crafter.Env ([\d.]+) steps/s, MultiTaskCrafter ([\d.]+) steps/s",
                      out)
    assert rates and all(float(r) > 0 for r in rates.groups()), out
    assert "(same worlds)" in out and "without numba" in out, out
    assert replay.main(["--steps", "2000", "--repeats", "2", "--persist-steps", "500",
                        "--cores", "0"]) == 0
    out = capsys.readouterr().out
    timed = re.findall(r"^  (\S+) +([\d.]+) ms", out, re.M)
    names = [name for name, _ in timed]
    assert names == [s + w for w in ("", "+ends") for s in ("nr", "fc", "cpa", "aa", "ac", "all")]
    assert all(float(ms) > 0 for _, ms in timed)
    assert "fallbacks: 0" in out and re.search(r"reload [\d,]+ steps/s", out), out
