"""Typed configs: presets, overrides, and errors that name the key."""

import pytest
import yaml

from mtd.config import (CONFIG_DIR, PRESETS, Config, ConfigError, apply_overrides,
                        config_from_dict, config_to_dict, load_config)

# design section 7: the table configs/paper.yaml must hold
PAPER_TABLE = {
    "model.deter": 1024, "model.hidden": 1024, "model.stoch": 32, "model.classes": 32,
    "model.act": "elu", "model.norm": "layer", "model.cnn_depth": 48,
    "model.encoder_kernels": (4, 4, 4, 4), "model.decoder_kernels": (5, 5, 6, 6),
    "model.mlp_layers": 4, "model.mlp_units": 400,
    "behavior.actor_grad": "reinforce", "behavior.actor_entropy": 3e-3,
    "loss.kl_balance": 0.8, "loss.kl_free": 0.0, "loss.kl_scale": 1.0,
    "optim.model_lr": 1e-4, "optim.actor_lr": 1e-4, "optim.critic_lr": 1e-4, "optim.eps": 1e-5,
    "optim.grad_clip": 100.0, "optim.weight_decay": 1e-6,
    "behavior.discount": 0.999, "behavior.lambda_": 0.95, "behavior.horizon": 15,
    "behavior.slow_target_every": 100, "behavior.reward_transform": "tanh",
    "replay.batch": 16, "replay.length": 50, "replay.capacity": 2_000_000,
    "replay.prefill": 10000, "run.train_every": 5, "env.size": (64, 64),
    # "16-bit mixed": auto picks bf16 or fp16 autocast where the chip has 16-bit products (every
    # CUDA GPU, CPUs with AMX or AVX-512-BF16) and float32 elsewhere (docs/model.md)
    "run.precision": "auto",
}


def get(cfg, key):
    section, name = key.split(".")
    return getattr(getattr(cfg, section), name)


def test_paper_preset_is_design_table():
    cfg = load_config("paper")
    for key, value in PAPER_TABLE.items():
        assert get(cfg, key) == value, key
    raw = yaml.safe_load((CONFIG_DIR / "paper.yaml").read_text())
    listed = {f"{s}.{k}" for s, v in raw.items() for k in v}
    # the file holds the table and, named here, only what the table leaves to other sections
    # of the design: Multi-Task Crafter's own settings (section 3), DreamerV2's window
    # weighting (section 6 is silent; docs/replay.md) and the acting batch (section 8)
    beyond = {"env.kind", "env.length", "env.health_reward", "env.area",
              "replay.prioritize_ends", "run.envs_per_actor"}
    assert listed == set(PAPER_TABLE) | beyond, sorted(listed ^ (set(PAPER_TABLE) | beyond))


def test_replay_window_weighting_per_preset():
    # DreamerV2's prioritize_ends where the presets follow DreamerV2 (the default); the tiny
    # world's 11-entry episodes keep uniform windows (its last start would get 9 of 12 shares)
    assert Config().replay.prioritize_ends is True
    assert load_config("paper").replay.prioritize_ends is True
    assert load_config("laptop").replay.prioritize_ends is True
    assert load_config("tiny").replay.prioritize_ends is False
    assert load_config("paper", ["replay.prioritize_ends=false"]).replay.prioritize_ends is False


@pytest.mark.parametrize("preset", PRESETS)
def test_presets_load(preset):
    cfg = load_config(preset)
    assert isinstance(cfg, Config)
    assert load_config(CONFIG_DIR / f"{preset}.yaml") == cfg


def test_small_presets_are_small():
    paper, laptop, test = (load_config(p) for p in ("paper", "laptop", "test"))
    assert test.model.deter < laptop.model.deter < paper.model.deter
    assert test.model.cnn_depth < laptop.model.cnn_depth < paper.model.cnn_depth


def test_overrides_and_types():
    cfg = load_config("test", ["model.deter=96", "optim.model_lr=3e-4", "run.compile=true",
                               "model.encoder_kernels=[3, 3]", "optim.grad_clip=50"])
    assert cfg.model.deter == 96 and cfg.optim.model_lr == 3e-4 and cfg.run.compile is True
    assert cfg.model.encoder_kernels == (3, 3) and cfg.optim.grad_clip == 50.0
    assert isinstance(cfg.optim.grad_clip, float)
    base = load_config("test")
    assert base.model.deter != 96  # overrides do not touch the preset's object
    assert apply_overrides(base, []) == base


def test_round_trip_dict():
    cfg = load_config("laptop")
    assert config_from_dict(config_to_dict(cfg)) == cfg


@pytest.mark.parametrize("override,match", [
    ("model.dter=3", r"unknown config key 'model.dter'; did you mean model.deter"),
    ("deter=3", r"unknown config key 'deter'; did you mean model.deter"),
    ("run=3", r"config section 'run' needs a key: give run.NAME=VALUE \(e.g. run\."),
    ("modle.deter=3", r"unknown config key 'modle.deter'.*model.deter"),
    ("model.deter=abc", r"config key 'model.deter' expects int, got 'abc'"),
    ("model.deter=1.5", r"'model.deter' expects int"),
    ("model.deter=true", r"'model.deter' expects int"),
    ("run.compile=3", r"'run.compile' expects bool"),
    ("optim.model_lr=fast", r"'optim.model_lr' expects float"),
    ("model.encoder_kernels=4",
     r"'model.encoder_kernels' expects a list of int, e.g. \[4, 4, 4\], got 4"),
    ("env.size=[64]", r"'env.size' expects a list of 2 \(int, int\), got \[64\]"),
    ("run.precision=fp8", r"'run.precision' must be one of auto, fp32, bf16, fp16"),
    ("model.deter=0", r"'model.deter' must be positive"),
    ("replay.prefill=-1", r"'replay.prefill' must be >= 0"),
    ("run.learner_threads=-1", r"'run.learner_threads' must be >= 0 \(0: run.learner_cpus\)"),
    ("model.deter", r"must look like section.key=value"),
])
def test_override_errors(override, match):
    with pytest.raises(ConfigError, match=match):
        load_config("test", [override])


def test_file_errors(tmp_path):
    with pytest.raises(ConfigError, match="unknown config 'nope'.*paper, laptop, test"):
        load_config("nope")
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("model: [1, 2\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(bad)
    bad.write_text("model:\n  detr: 3\n")
    with pytest.raises(ConfigError, match="did you mean model.deter"):
        load_config(bad)
    bad.write_text("model: 3\n")
    with pytest.raises(ConfigError, match="section 'model' must be a mapping"):
        load_config(bad)
    # wrongly typed values in a file: named like overrides' (YAML gives them typed)
    for text, match in (("model:\n  deter: abc\n", r"'model.deter' expects int, got 'abc'"),
                        ("model:\n  deter: 1.5\n", r"'model.deter' expects int"),
                        ("run:\n  compile: 3\n", r"'run.compile' expects bool"),
                        ("env:\n  size: [64]\n", r"'env.size' expects"),
                        ("run:\n  precision: fp8\n", r"'run.precision' must be one of")):
        bad.write_text(text)
        with pytest.raises(ConfigError, match=match):
            load_config(bad)


@pytest.mark.parametrize("text,match", [
    # a second section or key was dropped silently (the first run: block's train_every)
    ("run:\n  train_every: 2\nreplay:\n  batch: 4\nrun:\n  num_shards: 3\n",
     "key 'run' appears twice in one mapping .* line 5"),
    ("run:\n  train_every: 2\n  train_every: 3\n", "key 'train_every' appears twice"),
    ("modle: {}\n", "unknown config section 'modle'; did you mean section 'model'"),  # passed
    ("rn: {}\n", "unknown config section 'rn'; did you mean section 'run'"),  # named no match
    ("bogus: {}\n", r"unknown config section 'bogus' \(sections: env"),  # no far-off guess
    ("[]\n", "must hold a mapping of sections, got \\[\\]"),  # these three read as {}
    ("false\n", "must hold a mapping of sections, got False"),
    ("0\n", "must hold a mapping of sections, got 0"),
])
def test_files_that_would_lose_or_invent_keys_are_refused(tmp_path, text, match):
    bad = tmp_path / "bad.yaml"
    bad.write_text(text)
    with pytest.raises(ConfigError, match=match) as info:
        load_config(bad)
    assert "\n" not in str(info.value)  # one line, for mtd.launch's error line


def test_yaml_merge_keys_still_load_and_odd_keys_are_one_line_errors(tmp_path):
    """The duplicate-key check leaves YAML's own merge (``<<: *anchor``, whose keys a
    mapping may override) alone, and a complex key is a ConfigError, not a TypeError."""
    with_merge = tmp_path / "with_merge.yaml"
    with_merge.write_text("optim:\n  <<: {model_lr: 3.0e-4, actor_lr: 3.0e-4}\n"
                          "  actor_lr: 1.0e-4\n")
    cfg = load_config(with_merge)
    assert (cfg.optim.model_lr, cfg.optim.actor_lr) == (3.0e-4, 1.0e-4)
    odd = tmp_path / "odd.yaml"
    odd.write_text("optim:\n  ? [1, 2]\n  : 3\n")
    with pytest.raises(ConfigError, match="not valid YAML: .*unhashable"):
        load_config(odd)


def test_checks_run_on_the_finished_config_not_on_each_base(tmp_path):
    """A base whose values are completed by the file on it, or by --set, is fine: only the
    result must hold (fp16 on cpu in the base, the device set to cuda after)."""
    (tmp_path / "empty.yaml").write_text("")
    assert load_config(tmp_path / "empty.yaml") == Config()
    base = tmp_path / "base.yaml"
    base.write_text("run:\n  precision: fp16\n  device: cpu\n")
    (tmp_path / "child.yaml").write_text("base: base.yaml\nrun:\n  device: cuda\n")
    assert load_config(tmp_path / "child.yaml").run.device == "cuda"
    assert load_config(base, ["run.device=cuda"]).run.precision == "fp16"
    with pytest.raises(ConfigError, match="fp16, which needs CUDA"):
        load_config(base)


def test_base_presets(tmp_path):
    tiny, test = load_config("tiny"), load_config("test")
    assert tiny.model.deter == test.model.deter and tiny.env.kind == "tiny"
    assert tiny.replay.batch == 32 and tiny.env.size == (32, 32)
    child = tmp_path / "child.yaml"
    child.write_text("base: test\nmodel:\n  deter: 80\n")
    cfg = load_config(child)
    assert cfg.model.deter == 80 and cfg.model.hidden == test.model.hidden
    loop = tmp_path / "loop.yaml"
    loop.write_text("base: loop.yaml\n")
    with pytest.raises(ConfigError, match="its own base"):
        load_config(loop)
    (tmp_path / "a.yaml").write_text("base: b.yaml\n")  # the message named a.yaml only
    (tmp_path / "b.yaml").write_text("base: a.yaml\n")
    with pytest.raises(ConfigError, match=r"a cycle of 'base:': .*a\.yaml -> .*b\.yaml -> "
                                          r".*a\.yaml\)"):
        load_config(tmp_path / "a.yaml")
    # a base's bad value is named with the file that has it, not read as the user's own
    (tmp_path / "s.yaml").write_text("replay:\n  batch: eight\n")
    (tmp_path / "t.yaml").write_text("base: s.yaml\nmodel:\n  deter: 80\n")
    with pytest.raises(ConfigError, match=r"config file '.*s\.yaml': config key 'replay.batch' "
                                          "expects int"):
        load_config(tmp_path / "t.yaml")
    (tmp_path / "u.yaml").write_text("modle:\n  deter: 80\n")
    with pytest.raises(ConfigError, match=r"config file '.*u\.yaml': .*modle"):
        load_config(tmp_path / "u.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("base: nope\n")
    with pytest.raises(ConfigError, match="unknown config 'nope'") as err:
        load_config(bad)
    assert f"config file {str(bad)!r}, base: 'nope': unknown config 'nope'" in str(err.value)


def test_learner_threads_default_to_learner_cpus():
    from mtd.config import learner_threads

    assert learner_threads(load_config("test").run) == 1  # 0: run.learner_cpus
    assert learner_threads(load_config("test", ["run.learner_cpus=3"]).run) == 3
    assert learner_threads(load_config("laptop").run) == 2  # on its 1 reserved CPU
    assert load_config("laptop").run.learner_cpus == 1


@pytest.mark.parametrize("override, match", [
    ("optim.model_lr=-1", "'optim.model_lr' must be > 0, got -1.0"),
    ("optim.eps=0", "'optim.eps' must be > 0"),
    ("optim.grad_clip=-1", "'optim.grad_clip' must be > 0"),
    ("optim.weight_decay=-1", "'optim.weight_decay' must be >= 0"),
    ("optim.model_lr=nan", "'optim.model_lr' must be a finite number, got nan"),
    ("optim.actor_lr=infinity", "'optim.actor_lr' must be a finite number, got inf"),
    ("env.health_reward=nan", "'env.health_reward' must be a finite number"),
    ("behavior.discount=2", r"'behavior.discount' must be in \(0, 1\], got 2.0"),
    ("behavior.discount=0", r"'behavior.discount' must be in \(0, 1\]"),
    ("behavior.lambda_=3", r"'behavior.lambda_' must be in \[0, 1\]"),
    ("behavior.actor_entropy=-1", "'behavior.actor_entropy' must be >= 0"),
    ("behavior.horizon=1", "'behavior.horizon' must be >= 2, got 1"),
    ("loss.kl_free=-1", "'loss.kl_free' must be >= 0"),
    ("loss.task_scale=-1", "'loss.task_scale' must be >= 0"),
    ("model.mlp_layers=0", "'model.mlp_layers' must be >= 1"),
    ("run.ratio_tolerance=0", r"'run.ratio_tolerance' must be in \(0, 1\), got 0.0"),
    ("run.ratio_tolerance=1.5", r"'run.ratio_tolerance' must be in \(0, 1\)"),
    ("run.eval_every=-3", "'run.eval_every' must be >= 0, got -3"),
    ("run.eval_episodes=0", "'run.eval_episodes' must be >= 1, got 0"),
    ("env.size=[0,0]", r"'env.size' must be two positive sizes, got \[0, 0\]"),
    ("env.area=[-64,64]", "'env.area' must be two positive sizes"),
])
def test_values_that_would_break_a_run_later_are_refused(override, match):
    """Values of the right type that would fail inside an actor after Ray started (Adam
    refusing a learning rate, the rate limiter its tolerance) or train on NaN."""
    with pytest.raises(ConfigError, match=match):
        load_config("test", [override])
    for ok in ("behavior.discount=1", "behavior.lambda_=0", "loss.kl_scale=0",
               "run.eval_every=0"):
        load_config("test", [ok])


def test_a_folder_named_like_a_preset_does_not_hide_it(tmp_path, monkeypatch):
    (tmp_path / "paper").mkdir()
    (tmp_path / "test").mkdir()
    monkeypatch.chdir(tmp_path)
    assert load_config("paper").model.deter == 1024
    assert load_config("tiny").env.kind == "tiny"  # its base: test, a preset too
    (tmp_path / "mine.yaml").write_text("base: paper\nmodel:\n  deter: 512\n")
    assert load_config("mine.yaml").model.deter == 512  # paths still work


@pytest.mark.parametrize("preset", ["laptop", "test", "tiny"])
def test_presets_keep_the_papers_method_constants(preset):
    # laptop.yaml: "everything not listed keeps the paper's value"; alpha and lambda are the
    # method's constants (design section 7: KL balance 0.8, lambda 0.95), listed by no preset.
    cfg = load_config(preset)
    assert cfg.loss.kl_balance == 0.8
    assert cfg.behavior.lambda_ == 0.95


def test_laptop_preset_keeps_the_papers_value_for_every_key_it_does_not_list():
    listed = yaml.safe_load((CONFIG_DIR / "laptop.yaml").read_text())
    paper, laptop = config_to_dict(load_config("paper")), config_to_dict(load_config("laptop"))
    for section, values in paper.items():
        for key, value in values.items():
            if key not in (listed.get(section) or {}):
                assert laptop[section][key] == value, f"{section}.{key}"


def test_kl_balance_outside_0_1_is_refused():  # mutant C4
    for bad in ("loss.kl_balance=1.5", "loss.kl_balance=-0.1"):
        with pytest.raises(ConfigError, match=r"'loss.kl_balance' must lie in \[0, 1\]"):
            load_config("test", [bad])
    for ok in ("loss.kl_balance=0", "loss.kl_balance=1"):
        load_config("test", [ok])


def test_learner_threads_wins_over_learner_cpus_when_set():  # mutant C7
    from mtd.config import learner_threads

    run = load_config("test", ["run.learner_cpus=4", "run.learner_threads=1"]).run
    assert learner_threads(run) == 1


def test_config_to_dict_is_plain_yaml_and_lists():  # mutant C8
    d = config_to_dict(load_config("paper"))
    assert d["model"]["encoder_kernels"] == [4, 4, 4, 4]
    assert type(d["model"]["encoder_kernels"]) is list and type(d["env"]["size"]) is list
    # what run.json / a sweep compares: the dict survives a safe YAML (and JSON) round trip
    assert yaml.safe_load(yaml.safe_dump(d)) == d
    assert config_from_dict(d) == load_config("paper")


@pytest.mark.parametrize("override", ["optim.model_lr=true", "loss.kl_scale=false"])
def test_a_bool_is_not_a_float(override):  # mutant C10
    with pytest.raises(ConfigError, match="expects float"):
        load_config("test", [override])


def test_prefill_zero_is_allowed():  # mutant C11
    assert load_config("test", ["replay.prefill=0"]).replay.prefill == 0


def test_an_empty_kernel_list_is_a_config_error():  # mutant C12
    with pytest.raises(ConfigError, match="'model.encoder_kernels' must be a non-empty list"):
        load_config("test", ["model.encoder_kernels=[]"])


def test_range_boundaries():  # mutants C1, C3 (killed today only by the messages' bracket text)
    assert load_config("test", ["behavior.lambda_=1"]).behavior.lambda_ == 1.0
    assert load_config("test", ["behavior.horizon=2"]).behavior.horizon == 2
    with pytest.raises(ConfigError, match="ratio_tolerance"):
        load_config("test", ["run.ratio_tolerance=1"])


@pytest.mark.parametrize("override,match", [
    ("model.deter=1e10", "'model.deter' must be at most 2,147,483,647, got 10000000000"),
    ("replay.batch=1e30", "'replay.batch' must be at most 2,147,483,647, got 1000000000000"),
    ("model.encoder_kernels=[4,4,4,99999999999]",
     r"'model.encoder_kernels' must be at most 2,147,483,647 in each entry, got \[4, 4, 4, 9"),
    ("env.area=[100000,100000]", r"'env.area' must be at most 4,096 in each entry"),
    ("run.num_env_actors=1e30", "'run.num_env_actors' must be at most 4,096, got 1"),
])
def test_integers_too_large_to_run_are_config_errors(override, match):
    """They gave C++ overflow tracebacks, a 37 GiB allocation in the env check, or reached
    ray.init with 1e30 CPUs."""
    with pytest.raises(ConfigError, match=match):
        load_config("test", [override])
    assert load_config("test", ["env.area=[4096,4096]", "run.num_env_actors=4096",
                                "replay.capacity=2147483647"]).env.area == (4096, 4096)


def test_a_value_that_is_not_yaml_is_named_in_one_line():
    with pytest.raises(ConfigError) as info:
        load_config("test", ["model.deter=[1"])
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith("override 'model.deter=[1': value is not valid YAML")


def test_an_empty_config_name_or_a_directory_is_named(tmp_path):
    with pytest.raises(ConfigError, match="config name is empty"):
        load_config("")
    (tmp_path / "d.yaml").mkdir()
    for path in (tmp_path, tmp_path / "d.yaml"):  # it said: does not exist
        with pytest.raises(ConfigError, match="is a directory, not a YAML file"):
            load_config(path)


@pytest.mark.parametrize("override,match", [
    ("replay.batch=yes", "'replay.batch' expects int, got 'yes'"),  # it said: got True
    ("model.act=off", "'model.act' must be one of elu, relu, silu; got 'off'"),  # got False
    ("run.compile=on", "'run.compile' expects bool, got 'on'"),  # taken as True, silently
    ("replay.prioritize_ends=no", "'replay.prioritize_ends' expects bool, got 'no'"),
])
def test_booleans_are_yaml_1_2_true_and_false_only(override, match, tmp_path):
    with pytest.raises(ConfigError, match=match):
        load_config("test", [override])
    key, _, text = override.partition("=")
    section, name = key.split(".")
    f = tmp_path / "b.yaml"
    f.write_text(f"{section}:\n  {name}: {text}\n")  # files alike
    with pytest.raises(ConfigError, match=match):
        load_config(f)
    for text, want in (("true", True), ("False", False), ("TRUE", True)):
        assert load_config("test", [f"run.compile={text}"]).run.compile is want


def test_a_config_file_that_is_not_utf8_text_is_a_config_error(tmp_path):
    """It was a UnicodeDecodeError traceback (exit 1) instead of a one-line error."""
    f = tmp_path / "latin1.yaml"
    f.write_bytes(b"replay:\n  batch: 4 # caf\xe9\n")
    with pytest.raises(ConfigError, match=r"latin1.yaml' cannot be read as UTF-8 text"):
        load_config(f)


def test_numbers_are_yaml_1_2_not_octal_or_base_60(tmp_path):
    """PyYAML's YAML 1.1 read 0100 as octal 64 and 1:00 as base-60 60, silently, in files and
    in --set; now 0100 is 100 (YAML 1.2) and 1:00 is refused. Plain numbers, floats with and
    without a dot, booleans and lists load as before."""
    f = tmp_path / "n.yaml"
    f.write_text("replay:\n  capacity: 0100\n  batch: 0x10\noptim:\n  model_lr: 3e-4\n"
                 "  grad_clip: 1.5E+2\nrun:\n  compile: true\n")
    cfg = load_config(f)
    assert (cfg.replay.capacity, cfg.replay.batch) == (100, 16)
    assert cfg.optim.model_lr == 3e-4 and cfg.optim.grad_clip == 150.0 and cfg.run.compile
    f.write_text("replay:\n  length: 1:00\n")
    with pytest.raises(ConfigError, match="'replay.length' expects int, got '1:00'"):
        load_config(f)
    cfg = load_config("test", ["replay.batch=010", "model.encoder_kernels=[4, 4, 4, 04]"])
    assert cfg.replay.batch == 10 and cfg.model.encoder_kernels[-1] == 4
    with pytest.raises(ConfigError, match="'replay.batch' expects int, got '1:30'"):
        load_config("test", ["replay.batch=1:30"])


@pytest.mark.parametrize("override,value", [
    ("replay.capacity=2e6", 2_000_000),  # as the design table writes it
    ("replay.capacity=2.0e+6", 2_000_000),
    ("replay.capacity=+3000", 3000),
    ("replay.capacity=1_000_000", 1_000_000),
])
def test_whole_numbers_in_exponent_notation_are_ints(override, value):
    """``2e6`` (no dot) is a string to YAML: a float key took it, an int key refused it."""
    assert load_config("test", [override]).replay.capacity == value


@pytest.mark.parametrize("override,match", [
    ("replay.capacity=2.5e0", "'replay.capacity' expects int, got 2.5"),
    ("replay.capacity=1e400", "'replay.capacity' expects int, got '1e400'"),
    ("replay.capacity=nan", "'replay.capacity' expects int, got 'nan'"),
    ("optim.grad_clip=1" + "0" * 400, "'optim.grad_clip' expects float, got 1000"),
])
def test_numbers_an_int_or_float_key_cannot_hold_are_config_errors(override, match):
    """A float key given an int past float's range raised OverflowError (a traceback)."""
    with pytest.raises(ConfigError, match=match):
        load_config("test", [override])


def test_shard_resource_names_a_custom_resource():
    assert load_config("paper", ["run.shard_resource=replay"]).run.shard_resource == "replay"
    assert load_config("paper").run.shard_resource == ""
    for bad in ("CPU", "GPU", "memory", "two words", "-x"):  # CPU would ask for 0.01 CPU
        with pytest.raises(ConfigError, match="'run.shard_resource' must be '' or the name of"):
            load_config("paper", [f"run.shard_resource={bad}"])
