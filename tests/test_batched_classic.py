"""What every batched classic-control env owes (rl_lab.envs.gym.NATIVE: CartPole's aside, Acrobot-v1,
MountainCar-v0, MountainCarContinuous-v0, Pendulum-v1): env.vectorization picks it or Gymnasium's
SyncVectorEnv with the same numbers, it renders Gymnasium's frames, and side_by_side starts each
episode where episodes one after another would. Each env's own file tests its physics against
gymnasium.make step for step."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest

from rl_lab.envs.acrobot import AcrobotVectorEnv
from rl_lab.envs.gym import SnapshotSyncVectorEnv
from rl_lab.envs.mountain_car import MountainCarContinuousVectorEnv, MountainCarVectorEnv
from rl_lab.envs.pendulum import PendulumVectorEnv
from rl_lab.experiment import build, train
from tests.conftest import make_cfg

# each id's batched env and an agent that fits it (a tabular one where the episodes end within the limit)
ENVS = {"Acrobot-v1": (AcrobotVectorEnv, "random"), "MountainCar-v0": (MountainCarVectorEnv, "tabular_q"),
        "MountainCarContinuous-v0": (MountainCarContinuousVectorEnv, "random"),
        "Pendulum-v1": (PendulumVectorEnv, "random")}


@pytest.mark.parametrize("env_id", ENVS)
def test_env_gym_picks_the_batched_env_and_sync_still_gives_gymnasiums(env_id):
    """env.vectorization=auto (the default) builds the batched env, =sync Gymnasium's SyncVectorEnv
    (with snapshots); training on either gives the same numbers."""
    cls, agent = ENVS[env_id]
    base = ["env=gym", f"env.id={env_id}", f"agent={agent}", "runner.runs=3", "runner.envs_per_run=2",
            "runner.episodes=3", "env.max_episode_steps=60"]
    auto, sync = build(make_cfg(*base)), build(make_cfg(*base, "env.vectorization=sync"))
    assert isinstance(auto.env, cls) and auto.env.num_envs == 6 and auto.env.max_episode_steps == 60
    assert isinstance(sync.env, SnapshotSyncVectorEnv)
    a, s = train(auto, 3), train(sync, 3)
    np.testing.assert_array_equal(a.returns_RE, s.returns_RE)
    np.testing.assert_array_equal(a.lengths_RE, s.lengths_RE)


@pytest.mark.parametrize("env_id", ENVS)
def test_renders_gymnasiums_frames(env_id):
    """render() (rgb_array) returns one frame per sub-env, Gymnasium's frame of the same state."""
    pytest.importorskip("pygame")
    cls = ENVS[env_id][0]
    env, single = cls(2, render_mode="rgb_array"), gymnasium.make(env_id, render_mode="rgb_array")
    env.reset(seed=[4, 5])
    single.reset(seed=5)
    single.action_space.seed(5)
    frames, want = [env.render()[1]], [single.render()]
    for _ in range(3):
        a = single.action_space.sample()
        env.step(np.array([a, a]))
        single.step(a)
        frames.append(env.render()[1])
        want.append(single.render())
    env.close()
    single.close()
    np.testing.assert_array_equal(np.array(frames), np.array(want))
    with pytest.raises(NotImplementedError, match="env.vectorization=sync"):
        cls(1, render_mode="human")


@pytest.mark.parametrize("env_id", ENVS)
def test_side_by_side_starts_each_episode_where_one_after_another_would(env_id):
    env = ENVS[env_id][0](2, max_episode_steps=10)
    wide, obs = env.side_by_side([7, 8], episodes=3)
    assert wide.num_envs == 6 and wide.max_episode_steps == 10
    for k, seed in enumerate([7, 8]):
        single = gymnasium.make(env_id, max_episode_steps=10)
        for m in range(3):
            want, _ = single.reset(seed=seed if m == 0 else None)
            np.testing.assert_array_equal(obs[k * 3 + m], want)
