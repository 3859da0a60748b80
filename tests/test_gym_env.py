"""env=gym: any Gymnasium id through rl-lab's generic vector env (rl_lab/envs/gym.py)."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest

from rl_lab import checkpoint as ckpt
from rl_lab.envs.classic import ClassicVectorEnv
from rl_lab.envs.gym import SnapshotSyncVectorEnv, make_gym_vector
from rl_lab.envs.pendulum import PendulumVectorEnv
from rl_lab.experiment import build, solved_return, time_limit, train
from rl_lab.runner import Runner
from tests.conftest import RecordedCheckpoints, make_cfg

ACROBOT = ["env=gym", "env.id=Acrobot-v1"]


def runner_for(cfg, **kw):
    built = build(cfg)
    return Runner(env=built.env, agent=built.agent, schedule=built.schedule, episodes=cfg.runner.episodes,
                  steps=cfg.runner.steps, seeds=built.seeds, env_seeds=built.env_seeds, **kw)


def test_sub_env_k_is_gymnasium_make_seeded_with_its_seed():
    """Sub-env k of the vector env steps exactly as gymnasium.make(id) reset with seed k, through
    autoresets (which continue that sub-env's own generator)."""
    env = make_gym_vector("MountainCar-v0", 3, max_episode_steps=20)
    single = gymnasium.make("MountainCar-v0", max_episode_steps=20)
    obs, _ = env.reset(seed=[4, 5, 6])
    want, _ = single.reset(seed=5)
    actions = np.random.default_rng(0).integers(3, size=(70, 3))
    np.testing.assert_array_equal(obs[1], want)
    done, episodes = False, 0
    for a in actions:
        obs, reward, term, trunc, _ = env.step(a)
        if done:  # the step after an episode end only resets (next-step autoreset)
            episodes += 1
            want, _ = single.reset()
            np.testing.assert_array_equal(obs[1], want)
            assert reward[1] == 0.0
        else:
            want, r, t, tr, _ = single.step(a[1])
            np.testing.assert_array_equal(obs[1], want)
            assert (reward[1], term[1], trunc[1]) == (r, t, tr)
        done = term[1] or trunc[1]
    assert episodes == 3  # 20-step episodes: the autoreset path was exercised


def test_time_limit_and_threshold_come_from_the_spec_and_can_be_overridden():
    cfg = make_cfg(*ACROBOT)
    assert time_limit(cfg.env) == 500 and solved_return(cfg) == -100.0  # Acrobot-v1's registration
    cfg = make_cfg(*ACROBOT, "env.max_episode_steps=50", "env.reward_threshold=-60")
    assert time_limit(cfg.env) == 50 and solved_return(cfg) == -60.0
    res = train(build(make_cfg(*ACROBOT, "env.max_episode_steps=50", "agent=random", "runner.runs=2")), 3)
    assert (res.lengths_RE == 50).all()  # a random policy never swings up within 50 steps: truncated at 50
    assert make_cfg(*ACROBOT, "runner.threshold=-80").runner.threshold == -80
    assert solved_return(make_cfg(*ACROBOT, "runner.threshold=-80")) == -80.0


def test_bounds_come_from_the_observation_space():
    built = build(make_cfg(*ACROBOT, "agent=tabular_q", "env.bins=[3]", "runner.runs=1"))
    space = gymnasium.make("Acrobot-v1").observation_space
    np.testing.assert_allclose(built.agent.discretize.low, space.low)
    np.testing.assert_allclose(built.agent.discretize.low + built.agent.discretize.width, space.high, rtol=1e-6)


def test_cartpole_id_uses_rl_labs_per_run_vector_env_and_equals_env_cartpole():
    gym_cfg = make_cfg("env=gym", "env.id=CartPole-v1", "agent=random", "runner.runs=3", "runner.episodes=4")
    built = build(gym_cfg)
    assert type(built.env).__name__ == "PerRunCartPoleVectorEnv"
    res = train(built, 4)
    ref = train(build(make_cfg("env=cartpole", "agent=random", "runner.runs=3", "runner.episodes=4")), 4)
    np.testing.assert_array_equal(res.returns_RE, ref.returns_RE)


@pytest.mark.parametrize("agent", ["tabular_q", "dqn"])
def test_same_seed_same_numbers_and_a_run_does_not_depend_on_its_neighbours(agent):
    """Run k (seed + k) of a 3-run experiment equals the same seed trained alone, E = 2 envs per run."""
    base = [*ACROBOT, f"agent={agent}", "env.bins=[4]", "runner.envs_per_run=2", "runner.episodes=4",
            "env.max_episode_steps=120", "schedule.horizon=300", "agent.hidden=[16]" if agent == "dqn" else "agent.alpha=0.2"]
    built3, again, alone = (build(make_cfg(*base, f"runner.runs={r}", f"runner.seed={s}"))
                            for r, s in ((3, 10), (3, 10), (1, 12)))
    three, twice, one = train(built3, 4), train(again, 4), train(alone, 4)
    np.testing.assert_array_equal(three.returns_RE, twice.returns_RE)
    np.testing.assert_array_equal(three.lengths_RE[2], one.lengths_RE[0])
    # what each run learned, probed on random observations: run 2 is the lone run, runs 0 and 1 differ
    obs = np.random.default_rng(1).uniform(-1, 1, size=(200, 1, 6)).astype(np.float32)
    greedy3 = np.array([built3.agent.greedy(np.repeat(o, 3, axis=0)) for o in obs])
    greedy1 = np.array([alone.agent.greedy(o) for o in obs])
    np.testing.assert_array_equal(greedy3[:, 2], greedy1[:, 0])
    assert not np.array_equal(greedy3[:, 0], greedy3[:, 1])


@pytest.mark.parametrize("env_id,agent,vectorization", [
    ("Acrobot-v1", "dqn", "auto"), ("Pendulum-v1", "ppo", "auto"), ("MountainCarContinuous-v0", "a2c", "auto"),
    ("MountainCar-v0", "tabular_q", "auto"), ("MountainCar-v0", "tabular_q", "sync")])
def test_restore_continues_bit_for_bit(env_id, agent, vectorization, tmp_path, one_torch_thread):
    """Physics state, TimeLimit counters and every sub-env's generator are in the checkpoint
    (the batched envs' snapshots, and SyncVectorEnv's of Gymnasium's envs)."""
    extra = {"dqn": ["agent.hidden=[16]", "agent.batch_size=8"], "ppo": ["agent.n_steps=32", "agent.batch_size=16"],
             "a2c": [], "tabular_q": ["env.bins=[6]"]}[agent]
    cfg = make_cfg("env=gym", f"env.id={env_id}", f"agent={agent}", *extra, "runner.runs=2", "runner.episodes=6",
                   "env.max_episode_steps=60", "schedule.horizon=200", f"env.vectorization={vectorization}")
    reference = runner_for(cfg).run()
    checkpoints = RecordedCheckpoints(tmp_path, every=2)
    runner_for(cfg, callbacks=[checkpoints]).run()
    # auto: rl-lab's batched envs (rl_lab.envs.pendulum, .acrobot, .mountain_car), their own snapshots
    assert isinstance(runner_for(cfg).env, SnapshotSyncVectorEnv if vectorization == "sync"
                      else (ClassicVectorEnv, PendulumVectorEnv))
    saved = ckpt.load_file(ckpt.save(tmp_path / "file", checkpoints.saved[1]))  # through the file format
    resumed = runner_for(cfg)
    resumed.restore(saved)
    assert resumed.episodes_R.min() == 4
    result = resumed.run()
    np.testing.assert_array_equal(result.returns_RE, reference.returns_RE)
    np.testing.assert_array_equal(result.lengths_RE, reference.lengths_RE)


def test_an_env_that_cannot_be_snapshotted_trains_without_checkpoints():
    """DPOACEnv (rl-lab's own, not classic control, no get_state) through the generic path."""
    env = make_gym_vector("rl_lab/DPOAC-v0", 2)
    assert not hasattr(env, "get_state")
    res = train(build(make_cfg("env=gym", "env.id=rl_lab/DPOAC-v0", "agent=random", "runner.runs=2",
                               "runner.episodes=2")), 2)
    assert (res.lengths_RE > 0).all()


def test_async_vectorization_gives_the_sync_numbers():
    base = [*ACROBOT, "agent=random", "runner.runs=2", "runner.episodes=2", "env.max_episode_steps=80"]
    sync = train(build(make_cfg(*base, "env.vectorization=sync")), 2)
    built = build(make_cfg(*base, "env.vectorization=async"))
    assert isinstance(built.env, gymnasium.vector.AsyncVectorEnv) and not hasattr(built.env, "get_state")
    np.testing.assert_array_equal(train(built, 2).returns_RE, sync.returns_RE)


def test_env_kwargs_reach_gymnasium_make():
    env = make_gym_vector("Pendulum-v1", 1, kwargs={"g": 3.0}, vectorization="sync")
    assert env.envs[0].unwrapped.g == 3.0
    cfg = make_cfg("env=gym", "env.id=Pendulum-v1", "+env.kwargs.g=3.0", "agent=ppo", "runner.runs=1")
    assert build(cfg).env.g == 3.0  # rl-lab's batched Pendulum (env.vectorization=auto) takes them too


def test_rl_lab_info_says_which_agents_fit_which_spaces():
    from rl_lab.info import env_spaces, space_rows

    spaces = env_spaces()
    assert spaces["env=gym env.id=Pendulum-v1"] == ("box", "Box(-2.0, 2.0, (1,), float32)")
    assert spaces["env=dpoac env.force_levels=null"][0] == "box" and spaces["env=dpoac"][0] == "discrete"
    rows = {r["agent"]: r for r in space_rows()}
    assert rows["ppo"]["actions"] == "Discrete, Box" and "Pendulum-v1" in rows["ppo"]["fits"].split(", ")
    assert rows["dqn"]["actions"] == "Discrete" and "Pendulum-v1" not in rows["dqn"]["fits"].split(", ")
    assert rows["lqr"]["fits"] == "dpoac, dpoac env.force_levels=null"
    assert "env.bounds" in rows["tabular_q"]["observations"]
    assert rows["sarsa"]["actions"].startswith("?")  # a plugin's row needs its import (--check)


def test_random_agent_plays_uniform_points_of_a_box():
    built = build(make_cfg("env=gym", "env.id=Pendulum-v1", "agent=random", "runner.runs=3"))
    again = build(make_cfg("env=gym", "env.id=Pendulum-v1", "agent=random", "runner.runs=3"))
    obs = np.zeros((3, 3), np.float32)
    a = np.array([built.agent.act(obs, np.ones(3)) for _ in range(4000)])
    assert a.shape == (4000, 3, 1) and a.dtype == np.float32
    np.testing.assert_array_equal(a[:5], np.array([again.agent.act(obs, np.ones(3)) for _ in range(5)]))
    assert a.min() >= -2.0 and a.max() <= 2.0 and not np.array_equal(a[:, 0], a[:, 1])
    np.testing.assert_allclose(a.mean(axis=0), 0.0, atol=0.1)  # uniform on [-2, 2]: mean 0, sd 2/sqrt(3)/sqrt(4000)
    np.testing.assert_allclose(a.std(axis=0), 4 / np.sqrt(12), rtol=0.05)
