"""The DPOAC paper's linear decay and the constant schedule, on hand-computed values."""

from __future__ import annotations

import numpy as np
import pytest

from rl_lab.schedules import ConstantSchedule, LinearSchedule, make_schedule
from tests.conftest import make_cfg


@pytest.mark.parametrize(
    "start,end,horizon,n,expected",
    [
        (1.0, 0.1, 100, 0, 1.0),
        (1.0, 0.1, 100, 50, 0.55),  # r = 0.5: 0.9 * 0.5 + 0.1
        (1.0, 0.1, 100, 100, 0.1),
        (1.0, 0.1, 100, 250, 0.1),  # r = max(-1.5, 0) = 0
        (0.5, 0.05, 10, 3, 0.365),  # r = 0.7: 0.45 * 0.7 + 0.05
        (1.0, 0.0, 4, 1, 0.75),
    ],
)
def test_linear_matches_paper_formula(start, end, horizon, n, expected):
    eps = LinearSchedule(start=start, end=end, horizon=horizon)(np.array([n]))
    assert eps[0] == pytest.approx(expected, abs=1e-12)


def test_linear_is_per_run():
    eps = LinearSchedule(start=1.0, end=0.0, horizon=10)(np.array([0, 5, 10]))
    np.testing.assert_allclose(eps, [1.0, 0.5, 0.0])


def test_constant():
    np.testing.assert_array_equal(ConstantSchedule(start=0.1)(np.arange(4)), [0.1] * 4)


def test_make_schedule_from_config_uses_registry():
    s = make_schedule(make_cfg("schedule.start=0.8", "schedule.end=0.2", "schedule.horizon=6").schedule)
    assert isinstance(s, LinearSchedule)
    assert s(np.array([3]))[0] == pytest.approx(0.5)
    c = make_schedule(make_cfg("schedule=constant", "schedule.start=0.3").schedule)
    assert c(np.array([99]))[0] == 0.3


def test_a_scheduled_setting_is_a_number_or_a_schedule_of_the_one_shape():
    """agent.lr as a number is that value held; as a mapping, the shape of the schedule group,
    over the counter its unit names."""
    held = make_schedule(3e-4, "agent.lr")
    assert isinstance(held, ConstantSchedule) and held(np.array([0, 10**6])).tolist() == [3e-4, 3e-4]
    decay = make_schedule({"name": "linear", "start": 1e-3, "end": 0.0, "horizon": 100, "unit": "updates"}, "agent.lr")
    assert decay.unit == "updates" and decay(np.array([0, 25, 100, 400])).tolist() == pytest.approx([1e-3, 7.5e-4, 0, 0])
    cfg = make_cfg("agent=ppo", "agent.lr={name:linear,start:0.001,end:0.0,horizon:50}", "runner.steps=50",
                   "runner.episodes=null")
    assert make_schedule(cfg.agent.lr, "agent.lr")(np.array([25]))[0] == pytest.approx(5e-4)


@pytest.mark.parametrize("overrides,message", [
    (["agent=ppo", "agent.lr=0"], r"^agent\.lr=0\.0 is out of range: allowed 0\.0 < value$"),
    (["agent=ppo", "agent.lr={name:linear,start:0.001,end:-1.0,horizon:9}"], r"^agent\.lr\.end=-1\.0 .*0\.0 <= value"),
    (["agent=ppo", "agent.lr={name:linear,start:0.001,horizon:9,unit:updates}"], r"^agent\.lr\.unit='updates' .*'steps'"),
    (["agent=dqn", "agent.lr={name:linear,start:0.001,horizn:9}"], r"^agent\.lr\.horizn is not a schedule setting; known: name"),
    (["agent=dqn", "agent.lr={name:cosine,start:0.001}"], r"cosine.*linear"),
    (["agent=dqn", "agent.per_beta={start:0.4,end:1.5}"], r"^agent\.per_beta\.end=1\.5 .*<= 1\.0"),
    (["schedule.unit=updates"], r"^schedule\.unit='updates' .*'steps', 'episodes'"),
])
def test_a_bad_schedule_names_its_key_and_range(overrides, message):
    from rl_lab.config import ConfigError

    with pytest.raises(ConfigError, match=message):
        make_cfg(*overrides)


@pytest.mark.parametrize("override,new", [
    ("agent.lr_end=0", "agent.lr.end"), ("agent.lr_schedule=linear", "agent.lr={name:linear"),
    ("agent.decay_steps=100", "agent.lr.horizon"), ("agent.clip_end_fraction=0", "agent.clip_range.end"),
    ("agent.per_beta_steps=10", "agent.per_beta.horizon"), ("schedule.value=0.1", "schedule.start"),
])
def test_an_old_key_is_refused_in_one_line_naming_the_new_one(override, new):
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-m", "rl_lab.cli", "agent=ppo", override], capture_output=True, text=True)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1, proc.stderr
    assert proc.stderr.startswith(f"rl-lab: error: {override.split('=')[0]} is gone: use {new}"), proc.stderr


@pytest.mark.parametrize("agent", ["ppo", "a2c", "reinforce"])
def test_a_policy_agents_entropy_weight_and_step_size_follow_each_runs_env_steps(agent):
    """The loss gets each run's own values at its env steps so far (a (R,) argument)."""
    from rl_lab.experiment import build
    from rl_lab.runner import Runner

    built = build(make_cfg(f"agent={agent}", "runner.runs=2", "runner.steps=64", "runner.episodes=null",
                           "agent.n_steps=8", "agent.ent_coef={name:linear,start:0.02,end:0.0,horizon:64}",
                           "agent.lr={name:linear,start:0.001,end:0.0005,horizon:32}"))
    Runner(env=built.env, agent=built.agent, schedule=built.schedule, episodes=None, steps=64, seeds=built.seeds,
           env_seeds=built.env_seeds).run()
    steps_R = built.agent.env_steps_R
    assert (steps_R > 0).all()
    np.testing.assert_allclose(built.agent.per_run("ent_coef").numpy(), 0.02 * np.maximum(64 - steps_R, 0) / 64,
                               rtol=1e-6)
    np.testing.assert_allclose(built.agent.scheduled("lr"), 5e-4 + 5e-4 * np.maximum(32 - steps_R, 0) / 32)
