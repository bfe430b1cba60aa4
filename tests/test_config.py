"""Config loading: presets, layering, typed overrides, errors, derived values, TOML round-trip."""

from __future__ import annotations

import json
import tomllib
from dataclasses import asdict, replace
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st
from typer.testing import CliRunner

from common import config as config_module
from common.config import (
    PRESETS_DIR,
    Config,
    ConfigError,
    RunConfig,
    available_presets,
    config_from_dict,
    config_to_dict,
    dump_toml,
    load_config,
    resolve_derived,
    validate,
)
from services.cli.main import app


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "user.toml"
    path.write_text(text)
    return path


# --- presets -------------------------------------------------------------------------------------


def test_available_presets() -> None:
    assert available_presets() == ["cpu", "gpu", "paper", "smoke"]


def test_the_gpu_preset_is_the_papers_task_with_central_inference_on_all_but_two_cores(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr("common.config.usable_cores", lambda: 16)
    gpu, paper = load_config("gpu"), load_config("paper")
    assert gpu.cluster.actors == 14 and gpu.cluster.inference == "central"
    assert gpu.model.width == 1.0 and gpu.learner.precision == "auto"
    assert (gpu.run.max_height, gpu.run.env_steps) == (paper.run.max_height, paper.run.env_steps)
    assert gpu.learner == replace(paper.learner, precision="auto")
    monkeypatch.setattr("common.config.usable_cores", lambda: 2)
    assert load_config("gpu").cluster.actors == 1
    assert load_config("gpu", overrides=["cluster.actors=3"]).cluster.actors == 3


@pytest.mark.parametrize("name", ["cpu", "gpu", "paper", "smoke"])
def test_every_preset_loads_validates_and_is_resolved(name: str) -> None:
    cfg = load_config(name)
    validate(cfg)
    assert cfg.run.env_steps > 0
    assert cfg.policy.eps_anneal_steps == cfg.run.env_steps
    assert (
        cfg.replay.samples_per_insert == cfg.learner.batch_size * cfg.learner.updates_per_env_step
    )


def test_paper_preset_values() -> None:
    cfg = load_config("paper")
    assert cfg.model.width == 1.0
    assert cfg.env.num_envs == 5
    assert cfg.replay.capacity_episodes == 30_000
    assert cfg.learner.updates_per_env_step == 0.4
    assert cfg.learner.learning_starts == 320
    assert cfg.learner.batch_size == 32
    assert cfg.learner.lr == 1e-4
    assert cfg.learner.gamma == 1.0
    assert cfg.learner.target_update_period == 1000
    assert cfg.run.max_height == 5
    assert cfg.run.env_steps == 250_000
    assert cfg.policy.eps_anneal_steps == 250_000
    assert cfg.eval.trials == 100


def test_paper_preset_lists_the_paper_knobs_explicitly() -> None:
    listed = tomllib.loads((PRESETS_DIR / "paper.toml").read_text())
    keys = {f"{s}.{k}" for s, table in listed.items() for k in table}
    assert {
        "run.env_steps",
        "run.max_height",
        "env.num_envs",
        "model.width",
        "learner.batch_size",
        "learner.lr",
        "learner.gamma",
        "learner.target_update_period",
        "learner.updates_per_env_step",
        "learner.learning_starts",
        "replay.capacity_episodes",
        "policy.eps_start",
        "policy.eps_end",
        "policy.subgoal_max_steps",
    } <= keys
    assert listed["run"]["env_steps"] == 0


def test_cpu_preset_values() -> None:
    cfg = load_config("cpu")
    assert (cfg.model.width, cfg.env.num_envs, cfg.replay.capacity_episodes) == (0.25, 2, 5000)
    assert (cfg.run.env_steps, cfg.run.max_height, cfg.run.torch_threads) == (20_000, 1, 0)
    assert cfg.run.stop_at_success == 0.95
    assert (cfg.eval.trials, cfg.eval.every_env_steps, cfg.env.settle_steps) == (20, 2500, 40)
    paper = load_config("paper")
    assert cfg.learner == replace(
        paper.learner, precision="auto", target_update_period=500, publish_every_updates=10
    )
    assert cfg.replay.samples_per_insert == 32 * 0.4
    assert cfg.policy == replace(paper.policy, eps_anneal_steps=20_000)


def test_smoke_preset_values() -> None:
    cfg = load_config("smoke")
    assert (cfg.model.width, cfg.env.num_envs, cfg.run.env_steps, cfg.run.max_height) == (
        0.125,
        1,
        400,
        1,
    )
    assert cfg.learner.learning_starts == 40
    assert cfg.learner.target_update_period == 50
    assert cfg.learner.publish_every_updates == 5
    assert cfg.learner.checkpoint_every_s == 10.0
    assert cfg.eval.trials == 2


@pytest.mark.parametrize("name", ["cpu", "smoke"])
def test_small_presets_list_only_what_differs_from_defaults(name: str) -> None:
    defaults = config_to_dict(Config())
    listed = tomllib.loads((PRESETS_DIR / f"{name}.toml").read_text())
    for section, table in listed.items():
        for key, value in table.items():
            assert defaults[section][key] != value, f"{name}.toml repeats {section}.{key}"


def test_no_preset_gives_the_defaults() -> None:
    assert load_config(None) == resolve_derived(Config())


# --- layering and overrides ----------------------------------------------------------------------


def test_overrides_are_parsed_by_the_field_type() -> None:
    cfg = load_config(
        "paper",
        overrides=[
            "learner.lr=3e-4",
            "run.seed=7",
            "learner.grad_clamp=2",
            "cluster.zenoh_router=tcp/10.0.0.2:7447",
            " run.name = exp_1 ",
        ],
    )
    assert cfg.learner.lr == 3e-4
    assert cfg.run.seed == 7 and type(cfg.run.seed) is int
    assert cfg.learner.grad_clamp == 2.0 and type(cfg.learner.grad_clamp) is float
    assert cfg.cluster.zenoh_router == "tcp/10.0.0.2:7447"
    assert cfg.run.name == "exp_1"


def test_layers_apply_in_order(tmp_path: Path) -> None:
    path = write(tmp_path, "[model]\nwidth = 0.5\n[run]\nseed = 3\n")
    cfg = load_config("smoke", path)
    assert cfg.model.width == 0.5  # the file beats the preset
    assert cfg.learner.learning_starts == 40  # the preset beats the defaults
    cfg = load_config("smoke", path, ["model.width=0.75", "run.seed=4", "run.seed=5"])
    assert (cfg.model.width, cfg.run.seed) == (0.75, 5)  # overrides beat the file; last wins


def test_file_int_is_accepted_for_a_float(tmp_path: Path) -> None:
    cfg = load_config(None, write(tmp_path, "[learner]\nlr = 1\n"))
    assert cfg.learner.lr == 1.0 and type(cfg.learner.lr) is float


def test_bool_text_parsing() -> None:
    parse = config_module._parse_text
    assert [parse(w, bool, "x.y") for w in ("true", "False", "1", "0")] == [
        True,
        False,
        True,
        False,
    ]
    with pytest.raises(ConfigError, match=r"x\.y: expected bool, got 'yes'"):
        parse("yes", bool, "x.y")


# --- errors --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("learner.lrr=1", "unknown key 'learner.lrr' (did you mean 'learner.lr'?)"),
        ("run.batch_size=1", "unknown key 'run.batch_size' (did you mean 'learner.batch_size'?)"),
        ("lerner.lr=1", "unknown section 'lerner' in 'lerner.lr' (did you mean 'learner.lr'?)"),
        ("learner.lr=fast", "learner.lr: expected float, got 'fast'"),
        ("run.seed=1.5", "run.seed: expected int, got '1.5'"),
        ("env.num_envs=", "env.num_envs: expected int, got ''"),
        ("learner.lr=nan", "learner.lr: expected a finite float, got nan"),
    ],
)
def test_bad_override_names_the_key(override: str, message: str) -> None:
    with pytest.raises(ConfigError) as info:
        load_config("paper", overrides=[override])
    assert str(info.value) == message


@pytest.mark.parametrize("override", ["learner.lr", "lr=1", "a.b.c=1", ".lr=1", "learner.=1", "=1"])
def test_malformed_override(override: str) -> None:
    with pytest.raises(ConfigError, match="malformed override") as info:
        load_config("paper", overrides=[override])
    assert repr(override) in str(info.value)


def test_malformed_override_suggests_the_dotted_key() -> None:
    with pytest.raises(ConfigError, match=r"did you mean 'learner\.lr'"):
        load_config("paper", overrides=["lr=1"])


@pytest.mark.parametrize(
    ("override", "key"),
    [
        ("run.method=hindsight", "run.method"),
        ("run.device=tpu", "run.device"),
        ("run.max_height=0", "run.max_height"),
        ("run.max_height=6", "run.max_height"),
        ("run.seed=-1", "run.seed"),
        ("run.name=a/b", "run.name"),
        ("run.name=", "run.name"),
        ("policy.eps_start=1.5", "policy.eps_start"),
        ("policy.random_pixel_prob=-0.1", "policy.random_pixel_prob"),
        ("run.method=random", "run.method"),
        ("eval.policy=noisy", "eval.policy"),
        ("replay.relabel_prob=2", "replay.relabel_prob"),
        ("replay.capacity_episodes=0", "replay.capacity_episodes"),
        ("learner.lr=0", "learner.lr"),
        ("learner.batch_size=-32", "learner.batch_size"),
        ("learner.gamma=1.1", "learner.gamma"),
        ("model.width=0", "model.width"),
        ("env.num_envs=0", "env.num_envs"),
        ("env.max_settle_steps=50", "env.max_settle_steps"),
        ("cluster.metrics_port=0", "cluster.metrics_port"),
        ("cluster.metrics_port=65536", "cluster.metrics_port"),
        ("cluster.zenoh_listen=tcp/127.0.0.1:70000", "cluster.zenoh_listen"),
        ("cluster.zenoh_listen=127.0.0.1:7447", "cluster.zenoh_listen"),
        ("cluster.zenoh_router=tcp/host", "cluster.zenoh_router"),
        ("eval.trials=0", "eval.trials"),
    ],
)
def test_bad_value_names_the_key(override: str, key: str) -> None:
    with pytest.raises(ConfigError, match=rf"^{key}: must ") as info:
        load_config("paper", overrides=[override])
    assert "; " not in str(info.value)


def test_eps_end_above_eps_start() -> None:
    with pytest.raises(
        ConfigError, match=r"policy\.eps_end: must be <= policy\.eps_start \(0\.2\)"
    ):
        load_config("paper", overrides=["policy.eps_start=0.2", "policy.eps_end=0.5"])


def test_all_bad_values_are_reported_together() -> None:
    with pytest.raises(ConfigError) as info:
        load_config("paper", overrides=["model.width=0", "cluster.metrics_port=0"])
    assert str(info.value).split("; ") == [
        "model.width: must be > 0, got 0.0",
        "cluster.metrics_port: must be in [1, 65535], got 0",
    ]


def test_valid_endpoints_pass() -> None:
    cfg = load_config(
        "paper",
        overrides=["cluster.zenoh_listen=tcp/[::1]:7448", "cluster.zenoh_router=udp/10.1.2.3:7447"],
    )
    assert cfg.cluster.zenoh_listen == "tcp/[::1]:7448"


def test_unknown_preset_lists_the_available_ones() -> None:
    with pytest.raises(ConfigError) as info:
        load_config("tpu")
    assert str(info.value) == "unknown preset 'tpu'; available presets: cpu, gpu, paper, smoke"


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (
            "[lerner]\nlr = 1\n",
            "unknown section 'lerner' in 'lerner.lr' (did you mean 'learner.lr'?)",
        ),
        ("[lerner]\n", "unknown section 'lerner' (did you mean 'learner'?)"),
        ("[learner]\nbatch = 1\n", "unknown key 'learner.batch'"),
        ("seed = 3\n", "'seed' is not a section; keys belong in a [section] table"),
        ("run = 3\n", "run: expected a [run] table, got 3"),
        ("[run]\nseed = 1.5\n", "run.seed: expected int, got 1.5"),
        ("[run]\nmethod = 1\n", "run.method: expected str, got 1"),
        ("[learner]\nlr = true\n", "learner.lr: expected float, got True"),
        ("[run\n", "invalid TOML"),
    ],
)
def test_bad_file_names_the_file_and_the_key(tmp_path: Path, text: str, message: str) -> None:
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_config("paper", path)
    assert str(info.value).startswith(f"{path}: ")
    assert message in str(info.value)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="config file not found"):
        load_config("paper", tmp_path / "nope.toml")


def test_validate_rejects_a_hand_built_config_of_the_wrong_type() -> None:
    with pytest.raises(ConfigError, match=r"run\.seed: expected int, got '3'"):
        validate(Config(run=RunConfig(seed="3")))  # type: ignore[arg-type]


def test_config_from_dict_checks_keys() -> None:
    with pytest.raises(ConfigError, match=r"unknown key 'model\.depth'"):
        config_from_dict({"model": {"depth": 3}})
    assert config_from_dict({"model": {"width": 0.5}}).model.width == 0.5


def test_every_key_has_a_validation_rule() -> None:
    assert set(config_module._RULES) == set(config_module._DOTTED_KEYS)


# --- derived values ------------------------------------------------------------------------------


def test_env_steps_zero_is_fifty_thousand_per_unit_of_height() -> None:
    for height in range(1, 6):
        cfg = load_config("paper", overrides=[f"run.max_height={height}"])
        assert cfg.run.env_steps == 50_000 * height
        assert cfg.policy.eps_anneal_steps == 50_000 * height


def test_explicit_values_are_not_derived() -> None:
    cfg = load_config(
        "paper",
        overrides=[
            "run.env_steps=1234",
            "policy.eps_anneal_steps=1000",
            "replay.samples_per_insert=8",
        ],
    )
    assert (cfg.run.env_steps, cfg.policy.eps_anneal_steps) == (1234, 1000)
    assert cfg.replay.samples_per_insert == 8.0


def test_samples_per_insert_derived_from_batch_and_update_rate() -> None:
    cfg = load_config(
        "paper", overrides=["learner.batch_size=64", "learner.updates_per_env_step=0.5"]
    )
    assert cfg.replay.samples_per_insert == 32.0


def test_resolve_is_idempotent() -> None:
    cfg = load_config("cpu")
    assert resolve_derived(cfg) == cfg


# --- TOML round-trip -----------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["cpu", "gpu", "paper", "smoke"])
def test_dump_and_load_round_trip(tmp_path: Path, name: str) -> None:
    cfg = load_config(name, overrides=["run.name=resume.me", "learner.lr=3.3e-5"])
    path = tmp_path / "config.toml"
    path.write_text(dump_toml(cfg))
    assert load_config(None, path) == cfg
    assert load_config("smoke", path) == cfg  # a saved config fixes every key
    assert config_from_dict(tomllib.loads(dump_toml(cfg))) == cfg


@given(name=st.text(), lr=st.floats(allow_nan=False), seed=st.integers())
def test_dump_toml_writes_any_value_exactly(name: str, lr: float, seed: int) -> None:
    cfg = Config()
    cfg = replace(cfg, run=replace(cfg.run, name=name, seed=seed))
    cfg = replace(cfg, learner=replace(cfg.learner, lr=lr))
    assert tomllib.loads(dump_toml(cfg)) == asdict(cfg)


# --- CLI -----------------------------------------------------------------------------------------

runner = CliRunner()


def test_cli_show_json_is_the_resolved_config() -> None:
    result = runner.invoke(app, ["config", "show", "--preset", "smoke", "--json"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout) == config_to_dict(load_config("smoke"))


def test_cli_show_toml_with_file_and_overrides(tmp_path: Path) -> None:
    path = write(tmp_path, "[run]\nseed = 9\n")
    args = ["config", "show", "-p", "cpu", "--config", str(path), "--set", "learner.lr=0.001"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    cfg = config_from_dict(tomllib.loads(result.stdout))
    assert cfg == load_config("cpu", path, ["learner.lr=0.001"])
    assert (cfg.run.seed, cfg.learner.lr) == (9, 0.001)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--set", "lerner.lr=1"], "'lerner.lr'"),
        (["--set", "learner.lr=fast"], "learner.lr: expected float, got 'fast'"),
        (["--set", "learner.lr"], "malformed override"),
        (["--preset", "tpu"], "available presets: cpu, gpu, paper, smoke"),
    ],
)
def test_cli_bad_input_exits_2_with_the_message(args: list[str], message: str) -> None:
    result = runner.invoke(app, ["config", "show", "--json", *args])
    assert result.exit_code == 2
    assert message in result.stderr
    assert result.stdout == ""


def test_heightmap_range_is_derived_from_max_height_and_never_too_small() -> None:
    assert load_config("cpu").model.heightmap_max_m == pytest.approx(0.04)
    assert load_config("paper").model.heightmap_max_m == pytest.approx(0.16)
    taller = load_config("cpu", overrides=["model.heightmap_max_m=0.1"])
    assert taller.model.heightmap_max_m == 0.1
    with pytest.raises(
        ConfigError,
        match=r"model.heightmap_max_m: .*0..0.05 m, but goals of height 2 need 0..0.07 m",
    ):
        load_config("smoke", overrides=["run.max_height=2", "model.heightmap_max_m=0.05"])


def test_configs_saved_with_prioritized_replay_off_still_load(tmp_path):
    """Runs and checkpoints saved before prioritized replay was retired hold its keys."""
    saved = config_to_dict(load_config("smoke"))
    saved["replay"].update(priority_exponent=0.0, importance_exponent=0.4)
    assert config_from_dict(saved).replay == load_config("smoke").replay
    path = tmp_path / "config.toml"
    text = dump_toml(load_config("smoke")).replace(
        "[replay]\n", "[replay]\npriority_exponent = 0.0\n"
    )
    path.write_text(text)
    assert load_config(None, path).replay == load_config("smoke").replay
    saved["replay"]["priority_exponent"] = 0.6
    with pytest.raises(
        ConfigError, match=r"replay\.priority_exponent: prioritized replay is retired"
    ):
        config_from_dict(saved)
