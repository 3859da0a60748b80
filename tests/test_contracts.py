"""Contracts every registered env and agent must meet (parametrised over the registries)."""

from __future__ import annotations

import numpy as np
import pytest

from rl_lab import registry
from rl_lab.config import ConfigError
from rl_lab.experiment import build, train
from tests.conftest import make_cfg

# every registered env by its name, and env=gym on the classic-control ids (tabular agents get 4 bins
# per dimension: a Gymnasium id gives no default grid)
GYM_IDS = ["Acrobot-v1", "MountainCar-v0", "MountainCarContinuous-v0", "Pendulum-v1", "CartPole-v1"]
ENV_CASES = {name: [f"env={name}"] for name in registry.envs.names() if name != "gym"}
# (short episodes keep the tiny runs tiny: MountainCarContinuous would take 999 steps each)
ENV_CASES.update({f"gym:{i}": ["env=gym", f"env.id={i}", "env.bins=[4]", "env.max_episode_steps=40"] for i in GYM_IDS})
# CartPole's velocities are unbounded in its observation space: discretising agents need env.bounds
ENV_CASES["gym:CartPole-v1"].append("env.bounds=[[-2.4,2.4],[-3.0,3.0],[-0.21,0.21],[-3.5,3.5]]")
ENVS = list(ENV_CASES)
AGENTS = registry.agents.names()
BUILTIN = {e.name for e in registry.envs.entries() if e.provider == "rl-lab"} | {
    a.name for a in registry.agents.entries() if a.provider == "rl-lab"}


def action_kind(env: str) -> str:
    cfg = make_cfg(*ENV_CASES[env])
    vec = registry.envs.load(cfg.env.name)(cfg.env, 1)
    kind = type(vec.single_action_space).__name__.lower()
    vec.close()
    return kind


KIND = {env: action_kind(env) for env in ENVS}


def refusal(agent: str, env: str) -> str | None:
    """Why a built-in pair is refused by design (the error must say it), or None."""
    kind = KIND[env]
    if kind not in getattr(registry.agents.load(agent), "action_spaces", ("discrete",)):
        return f"agent={agent} acts in .* action spaces, but env="
    if agent == "lqr" and env != "dpoac":
        return "controls env=dpoac only"
    if agent == "heuristic" and env.startswith("gym:"):
        return "names no angle"
    return None


PAIRS = [(a, e) for a in AGENTS for e in ENVS if refusal(a, e) is None]
INCOMPATIBLE = {(a, e): refusal(a, e) for a in AGENTS for e in ENVS if a in BUILTIN and refusal(a, e) is not None}


def cfg_for(agent, env, *overrides):
    return make_cfg(f"agent={agent}", *ENV_CASES[env], *overrides)


def build_or_skip(agent, env, overrides):
    """Built-in pairs must build; a plugin's pair may refuse with a ConfigError (printed as the skip reason)."""
    try:
        return build(cfg_for(agent, env, *overrides))
    except ConfigError as exc:
        if agent in BUILTIN and (env.startswith("gym:") or env in BUILTIN):
            raise
        pytest.skip(f"{agent} on {env} refused by design: {exc}")


def make_env(name, n):
    cfg = make_cfg(*ENV_CASES[name])
    return registry.envs.load(cfg.env.name)(cfg.env, n)


def random_actions(space, rng, n):
    """n random actions of the single-env ``space`` (Discrete or Box)."""
    if hasattr(space, "n"):
        return rng.integers(space.n, size=n)
    return rng.uniform(space.low, space.high, size=(n, *space.shape)).astype(space.dtype)


def rollout(env, seeds, steps=60, action_seed=0):
    obs, _ = env.reset(seed=seeds)
    rng = np.random.default_rng(action_seed)
    out = [obs]
    for _ in range(steps):
        obs, r, term, trunc, _ = env.step(random_actions(env.single_action_space, rng, env.num_envs))
        out.append(obs)
    env.close()
    return np.array(out)


@pytest.mark.parametrize("name", ENVS)
def test_env_is_a_next_step_autoreset_vector_env(name):
    import gymnasium

    env = make_env(name, 3)
    assert isinstance(env, gymnasium.vector.VectorEnv)
    assert env.metadata["autoreset_mode"] == gymnasium.vector.AutoresetMode.NEXT_STEP
    obs, _ = env.reset(seed=[1, 2, 3])
    assert obs.shape == (3, *env.single_observation_space.shape)
    assert all(env.single_observation_space.contains(o) for o in obs)
    env.close()


@pytest.mark.parametrize("name", ENVS)
def test_env_same_seed_same_rollout_different_seed_differs(name):
    a = rollout(make_env(name, 2), [5, 6])
    b = rollout(make_env(name, 2), [5, 6])
    c = rollout(make_env(name, 2), [7, 8])
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a[0], c[0])


@pytest.mark.parametrize("name", ENVS)
def test_env_sub_env_depends_only_on_its_seed(name):
    """Sub-env 1 seeded 9 behaves the same next to any neighbours (actions fixed)."""
    space = make_env(name, 1).single_action_space
    actions = random_actions(space, np.random.default_rng(3), 150)
    def trace(seeds):
        env = make_env(name, len(seeds))
        obs, _ = env.reset(seed=seeds)
        out = [obs[-1]]
        for a in actions:
            obs, *_ = env.step(np.repeat(a[None], len(seeds), axis=0))
            out.append(obs[-1])
        env.close()
        return np.array(out)
    np.testing.assert_array_equal(trace([9]), trace([100, 200, 9]))


@pytest.mark.parametrize("agent,env", PAIRS)
def test_agent_tiny_run_is_reproducible(agent, env):
    overrides = ["runner.runs=2", "runner.episodes=3", "schedule.horizon=100"]
    res_a = train(build_or_skip(agent, env, overrides), 3)
    res_b = train(build(cfg_for(agent, env, *overrides)), 3)
    assert res_a.returns_RE.shape == (2, 3) and not np.isnan(res_a.returns_RE).any()
    np.testing.assert_array_equal(res_a.returns_RE, res_b.returns_RE)


def assert_same_state(got, want, path="state"):
    """Equal nested state: dicts key by key, arrays and tensors element by element."""
    if isinstance(want, dict):
        assert isinstance(got, dict) and got.keys() == want.keys(), path
        for key in want:
            assert_same_state(got[key], want[key], f"{path}.{key}")
    else:
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want), err_msg=path)


@pytest.mark.parametrize("agent,env", PAIRS)
def test_agent_state_dict_round_trips_exactly(agent, env):
    """numpy arrays or torch tensors, whatever the agent keeps: a fresh agent loaded with
    a trained one's state has the same state and acts the same. And the state_dict contract:
    every top-level array has the R rows (3 here, a count no layer or buffer shares by chance),
    and a state put together from each run's rows is the state."""
    from rl_lab.agents.base import per_run_entries, run_rows, stack_rows

    overrides = ["runner.runs=3", "runner.episodes=2"]
    built = build_or_skip(agent, env, overrides)
    train(built, 2)
    state = built.agent.state_dict()
    names = per_run_entries(state, 3)  # raises StateLayoutError naming a shared top-level array
    assert names or not state or agent in ("random", "heuristic", "lqr"), "no per-run state"
    assert_same_state(stack_rows([run_rows(state, k, 3) for k in range(3)], state), state)
    built2 = build(cfg_for(agent, env, *overrides))
    built2.agent.load_state_dict(state)
    assert_same_state(built2.agent.state_dict(), state)
    low, high = np.broadcast_arrays(*(np.nan_to_num(b, posinf=1.0, neginf=-1.0).clip(-1, 1) for b in
                                      (built.env.single_observation_space.low, built.env.single_observation_space.high)))
    obs = np.random.default_rng(0).uniform(low, high, size=(16, 3, *low.shape)).astype(np.float32)
    for o in obs:
        np.testing.assert_array_equal(built.agent.greedy(o), built2.agent.greedy(o))


@pytest.mark.parametrize("pair,reason", INCOMPATIBLE.items())
def test_incompatible_pair_fails_clearly(pair, reason):
    agent, env = pair
    with pytest.raises(ConfigError, match=reason):
        build(cfg_for(agent, env))


def test_a_shared_top_level_array_is_an_error_naming_it():
    """Not a guess by shape: an array without the R rows at the top level is refused, by name."""
    from rl_lab.agents.base import StateLayoutError, per_run_entries

    assert per_run_entries({"w": np.zeros((3, 2)), "stream": {"buf": np.zeros(5)}, "t": 4}, 3) == ["w"]
    with pytest.raises(StateLayoutError, match=r"'edges' has shape \(5,\).*3 rows.*nested dict"):
        per_run_entries({"w": np.zeros((3, 2)), "edges": np.zeros(5)}, 3)
    with pytest.raises(StateLayoutError, match=r"'t' has shape \(\)"):
        per_run_entries({"t": np.array(4)}, 3)
