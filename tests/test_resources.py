"""Memory estimated before allocating (rl_lab.resources): the estimate covers what the agents
and the runner then allocate, and an experiment that would not fit is refused in one line."""

from __future__ import annotations

import pytest

from rl_lab import registry
from rl_lab.config import ConfigError
from rl_lab.experiment import build, make_env, with_space_bounds
from rl_lab.kit.replay import FIELDS
from rl_lab.resources import check_memory, experiment_bytes
from rl_lab.runner import Runner
from tests.conftest import make_cfg


def estimate(cfg):
    env = make_env(cfg.env, 1)
    space = env.single_observation_space
    return experiment_bytes(cfg, registry.agents.load(cfg.agent.name), space, env.single_action_space,
                            with_space_bounds(cfg.env, space))


def runner_bytes(built, episodes):
    runner = Runner(env=built.env, agent=built.agent, schedule=built.schedule, episodes=episodes, seeds=built.seeds,
                    env_seeds=built.env_seeds)
    return sum(getattr(runner, name).nbytes for name in ("returns_RE", "lengths_RE", "epsilon_RE", "env_steps_RE"))


@pytest.mark.parametrize("overrides, arrays", [
    (("agent=tabular_q",), lambda a: a.q_RSA.nbytes + a._explore._buf.nbytes),
    (("agent=dqn", "agent.workers=1"),
     lambda a: sum(getattr(a.replay, f).nbytes for f in FIELDS) + a._slots_u._buf.nbytes + a._explore._buf.nbytes + sum(t.nbytes for t in (a.online, a.target, a.adam_m, a.adam_v, a.grad))),
    (("agent=ppo",), lambda a: sum(v.nbytes for v in a.rollout.data.values()) + a._shuffle_u._buf.nbytes
     + sum(t.nbytes for t in (a.params, a.grads, a.exp_avg, a.exp_avg_sq))),
])
def test_the_estimate_covers_the_big_arrays_and_is_near_them(overrides, arrays):
    cfg = make_cfg(*overrides, "runner.runs=40", "runner.episodes=500")
    built = build(cfg)
    allocated = arrays(built.agent) + runner_bytes(built, 500)
    assert allocated <= estimate(cfg) <= 1.5 * allocated
    assert estimate(make_cfg(*overrides, "runner.runs=80", "runner.episodes=500")) == pytest.approx(2 * estimate(cfg))


def test_an_experiment_that_does_not_fit_is_refused_naming_runner_runs():
    cfg = make_cfg("runner.runs=40")
    env = make_env(cfg.env, 1)
    args = (cfg, registry.agents.load("tabular_q"), env.single_observation_space, env.single_action_space,
            with_space_bounds(cfg.env, env.single_observation_space))
    need = check_memory(*args, available=10**12)
    with pytest.raises(ConfigError, match=r"^runner\.runs=40: the experiment's arrays would take about [0-9.]+ MiB, "
                                          r"more than the [0-9.]+ MiB of memory free on this machine; use at most "
                                          r"about (19|20) runs"):
        check_memory(*args, available=need // 2)
