"""Composition and validation: every option composes, bad input names its key."""

from __future__ import annotations

from pathlib import Path

import pytest
from hydra.errors import ConfigCompositionException
from omegaconf import OmegaConf

from rl_lab.config import ConfigError, validate
from tests.conftest import REPO, compose_cfg, make_cfg

GROUPS = ["env", "agent", "schedule", "runner", "tracking", "experiment"]


def options(group: str) -> list[str]:
    return sorted(p.stem for p in (REPO / "conf" / group).glob("*.yaml"))


@pytest.mark.parametrize(
    "group,option", [(g, o) for g in GROUPS for o in options(g)], ids=lambda v: str(v)
)
def test_every_option_composes_and_validates(group, option):
    overrides = [f"{group}={option}"]
    if group == "agent" and option == "lqr":
        overrides.append("env=dpoac")  # the controller is for DPOAC
    if group == "env" and option == "gym":
        overrides.append("env.id=Acrobot-v1")  # env=gym needs an id (tested in test_cli's bad-input table)
    cfg = make_cfg(*overrides)
    if group in ("env", "agent", "schedule"):
        assert getattr(cfg, group).name == option  # option name == registry name


def test_every_group_has_options():
    for group in GROUPS:
        assert options(group), f"conf/{group} is empty"


def test_defaults_are_the_documented_experiment():
    cfg = make_cfg()
    assert (cfg.env.name, cfg.agent.name, cfg.schedule.name) == ("cartpole", "tabular_q", "linear")
    assert (cfg.runner.runs, cfg.runner.episodes) == (20, 1000)
    assert cfg.tracking.uri == "sqlite:///outputs/mlflow.db"


def test_override_reaches_the_typed_config():
    cfg = make_cfg("schedule.end=0.05", "agent.alpha=0.3", "runner.runs=3")
    assert cfg.schedule.end == 0.05 and cfg.agent.alpha == 0.3 and cfg.runner.runs == 3
    assert type(cfg.agent).__name__ == "TabularQConfig"


@pytest.mark.parametrize(
    "override,key",
    [("agent.alhpa=0.1", "agent.alhpa"), ("runner.episodes=abc", "runner.episodes"), ("agent.bins=x", "agent.bins")],
)
def test_mistyped_key_or_wrong_type_fails_at_composition(override, key):
    with pytest.raises(ConfigCompositionException) as info:
        compose_cfg(override)
    text = str(info.value) + str(info.value.__cause__)
    assert key in text


def test_appended_unknown_key_is_rejected_not_dropped():
    with pytest.raises(ConfigError, match=r"runner\.epsiodes is not a setting of runner .*episodes"):
        make_cfg("+runner.epsiodes=3")


@pytest.mark.parametrize(
    "override,key",
    [
        ("runner.episodes=0", "runner.episodes"),
        ("runner.episodes=-5", "runner.episodes"),
        ("runner.runs=0", "runner.runs"),
        ("schedule.end=1.5", "schedule.end"),
        ("schedule.start=-0.1", "schedule.start"),
        ("schedule.horizon=0", "schedule.horizon"),
        ("schedule.unit=hours", "schedule.unit"),
        ("agent.bins=[3,0,8,10]", "agent.bins"),
        ("agent.alpha=0", "agent.alpha"),
        ("agent.gamma=1.5", "agent.gamma"),
        ("agent.bounds=[[0.0,1.0],[1.0,1.0],[0.0,1.0],[0.0,1.0]]", "agent.bounds"),
        ("env.bounds=[[1.0,0.0]]", "env.bounds"),
        ("runner.ci=1.0", "runner.ci"),
    ],
)
def test_out_of_range_value_names_key_and_range(override, key):
    with pytest.raises(ConfigError) as info:
        make_cfg(override)
    message = str(info.value)
    assert message.startswith(key), message
    assert "allowed" in message or "low < high" in message


@pytest.mark.parametrize(
    "override,key",
    [
        ("env.force_levels=1", "env.force_levels"),
        ("env.dt=0", "env.dt"),
        ("env.m1=-0.5", "env.m1"),
        ("env.L2=0", "env.L2"),
        ("env.force_max=0", "env.force_max"),
        ("env.substeps=0", "env.substeps"),
        ("env.integrator=euler", "env.integrator"),
        ("env.reward=bonus", "env.reward"),
    ],
)
def test_dpoac_bad_parameters_name_key_and_range(override, key):
    with pytest.raises(ConfigError) as info:
        make_cfg("env=dpoac", override)
    assert str(info.value).startswith(key) and "allowed" in str(info.value)


def test_constant_schedule_range_checked():
    with pytest.raises(ConfigError, match=r"schedule\.start=1\.2 .*0\.0 <= value <= 1\.0"):
        make_cfg("schedule=constant", "schedule.start=1.2")


def test_validate_accepts_boundaries():
    cfg = make_cfg("schedule.end=0.0", "schedule.start=1.0", "runner.episodes=1", "agent.alpha=1.0")
    validate(cfg)  # no exception: the boundaries themselves are allowed
    assert cfg.schedule.end == 0.0


def test_preset_is_global_and_overridable():
    cfg = make_cfg("experiment=cartpole_tabular", "runner.runs=2")
    assert cfg.runner.runs == 2 and cfg.runner.episodes == 1000


def test_article_preset_takes_another_schedule():
    """`experiment=cartpole_dqn_article schedule=linear`: the preset's epsilon is the constant
    schedule's default, not a key a linear schedule would refuse."""
    article = make_cfg("experiment=cartpole_dqn_article")
    assert article.schedule.name == "constant" and article.schedule.start == 0.1
    cfg = make_cfg("experiment=cartpole_dqn_article", "schedule=linear", "schedule.horizon=1000")
    assert cfg.schedule.name == "linear" and cfg.schedule.horizon == 1000 and cfg.runner.episodes == 3000


def test_resolved_config_round_trips_to_yaml():
    dcfg = compose_cfg("agent.bins=[2]")
    text = OmegaConf.to_yaml(dcfg)
    assert "bins:\n  - 2" in text or "bins:\n- 2" in text


def test_configs_ship_with_the_package():
    """pkg://rl_lab.conf is what the app loads, so `rl-lab` works from any directory."""
    import importlib.resources

    root = importlib.resources.files("rl_lab.conf")
    assert root.joinpath("config.yaml").is_file()
    assert sorted(p.name for p in root.joinpath("agent").iterdir() if p.name.endswith(".yaml")) == [
        f"{o}.yaml" for o in options("agent")
    ]
    assert Path(str(root)).resolve() == (REPO / "conf").resolve() or "site-packages" in str(root)


@pytest.mark.parametrize(
    "overrides,message",
    [
        (["agent.bins=[3,3]"], "agent.bins has 2 entries but the observation has 4 dimensions"),
        (["agent.bounds=[[0.0,1.0]]"], "agent.bounds has 1 entries but the observation has 4 dimensions"),
        (["agent=lqr"], "agent 'lqr' controls env=dpoac only"),
        (["agent=heuristic", "agent.angle_index=9"], "agent.angle_index=9 is out of range"),
        (["env.name=dpoak"], "unknown env 'dpoak'; known envs: "),
        (["agent.name=tabular"], "Did you mean 'tabular_q'?"),
        (["schedule.name=linaer"], "unknown schedule 'linaer'"),
    ],
)
def test_contradictory_or_unknown_settings_fail_at_build_naming_the_key(overrides, message):
    from rl_lab.experiment import build
    from rl_lab.registry import RegistryError

    with pytest.raises((ConfigError, RegistryError)) as info:
        build(make_cfg(*overrides))
    assert message in str(info.value)


def test_copies_of_the_config_store_are_the_store_and_composing_leaves_it_as_it_was():
    """rl_lab.config.share_config_store_in_copies: Hydra's deep copies of its repository share
    the ConfigStore, and composing (with overrides that change stored schemas' values) leaves
    every stored node as it was."""
    import copy

    from hydra.core.config_store import ConfigStore
    from omegaconf import OmegaConf

    store = ConfigStore.instance()
    assert copy.deepcopy(store) is store

    def snapshot(tree, prefix=""):
        out = {}
        for key, value in tree.items():
            if isinstance(value, dict):
                out |= snapshot(value, f"{prefix}{key}/")
            else:
                out[prefix + key] = OmegaConf.to_yaml(value.node)
        return out

    make_cfg()  # the first composition registers the plugins' configs (launchers, sweepers, plugin agents)
    before = snapshot(store.repo)
    make_cfg("experiment=cartpole_dqn", "agent.lr=0.123", "runner.runs=3", "env.max_episode_steps=7")
    make_cfg("env=dpoac", "agent=linear_q", "agent.order=2", "schedule=constant", "schedule.start=0.3")
    assert snapshot(store.repo) == before


def test_the_composed_config_is_hydras_own_without_the_shared_store(tmp_path):
    """`rl-lab --cfg job` prints the same config with Hydra's deep copies of the store as with
    the shared store."""
    import subprocess
    import sys

    args = ["--cfg", "job", "experiment=cartpole_ppo", "agent.lr=0.01", "env=dpoac"]
    script = ("import sys, rl_lab.config as c; c.share_config_store_in_copies = lambda cls: None; "
              "from rl_lab.cli import main; sys.argv = ['rl-lab', *sys.argv[1:]]; main()")
    unshared = subprocess.run([sys.executable, "-c", script, *args], cwd=tmp_path, capture_output=True, text=True)
    shared = subprocess.run([sys.executable, "-m", "rl_lab.cli", *args], cwd=tmp_path, capture_output=True, text=True)
    assert unshared.returncode == shared.returncode == 0, unshared.stderr + shared.stderr
    assert "lr: 0.01" in shared.stdout and shared.stdout == unshared.stdout
