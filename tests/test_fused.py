"""agent.compile=true on CartPole: DQN's whole env step as one compiled graph (rl_lab/batched/fused.py).

The graph reads and writes the eager path's own state and makes the eager path's draws, so the
two paths differ only in float rounding: the same episodes (CartPole's rewards are whole
numbers), the same replay contents, and weights within a stated tolerance. On the fused path a
seed repeats itself and resumes bit for bit."""

from __future__ import annotations

import logging
import pickle

import numpy as np
import pytest
import torch

from rl_lab.agents.dqn import DQN
from rl_lab.batched.fused import FusedDQNStep
from rl_lab.config import DQNConfig
from rl_lab.envs.cartpole import PerRunCartPoleVectorEnv
from rl_lab.runner import Runner
from rl_lab.schedules import make_schedule

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tests/conftest.py

RUNS = 4
# ~300 Adam steps of a 16 x 16 MLP at lr 5e-4: the paths' weights drift apart by float32 roundings of
# reordered sums (a few 1e-8 here); a wrong gradient, a missed step or another run's row moves a
# weight by 1e-4 or more
ATOL, RTOL = 1e-6, 1e-5


def cartpole_dqn(compile: bool, episodes: int = 30, runs: int = RUNS, **overrides):
    """A runner of ``runs`` DQN runs on CartPole (one env per run), the path chosen by ``compile``."""
    cfg = DQNConfig(**{"hidden": [16, 16], "workers": 1, "compile": compile, **overrides})
    env = PerRunCartPoleVectorEnv(num_envs=runs)
    agent = DQN(config=cfg, observation_space=env.single_observation_space, action_space=env.single_action_space,
                num_runs=runs, rngs=[np.random.default_rng(100 + k) for k in range(runs)])
    return Runner(env=env, agent=agent, schedule=make_schedule(0.1, "schedule"), episodes=episodes,
                  seeds=np.arange(runs), env_seeds=list(range(10, 10 + runs)))


def counting(runner: Runner) -> list[int]:
    """The number of live runs at each step the fused graph takes."""
    calls, step = [], runner._fused.step

    def counted(*args):
        calls.append(int(args[-1].sum()))
        return step(*args)

    runner._fused.step = counted
    return calls


def test_cartpole_as_tensors_steps_as_the_numpy_env_does():
    """From the numpy env's own state, step by step over random actions and its autoresets: the same
    rewards, terminations, truncations and resets, and the observations within float32's last bit."""
    N, rng = 6, np.random.default_rng(0)
    env = PerRunCartPoleVectorEnv(num_envs=N, max_episode_steps=40)  # truncations too
    twin = PerRunCartPoleVectorEnv(num_envs=N, max_episode_steps=40)
    env.reset(seed=list(range(N)))
    twin.reset(seed=list(range(N)))
    starts, ends, worst = np.zeros((4, N)), 0, 0.0
    for _ in range(3000):
        action = rng.integers(2, size=N)
        twin.set_state(env.get_state())
        twin.draw_resets(starts)
        state, steps, prev_done = (torch.from_numpy(np.ascontiguousarray(a)) for a in (twin.state, twin.steps, twin.prev_done))
        out = twin.step_tensors(state, steps, prev_done, torch.from_numpy(starts), torch.from_numpy(action))
        obs, reward, term, trunc, _ = env.step(action)
        for got, want in zip(out[1:], (reward, term, trunc)):
            np.testing.assert_array_equal(got.numpy(), want)
        np.testing.assert_array_equal(steps.numpy(), env.steps)
        np.testing.assert_array_equal(prev_done.numpy(), env.prev_done)
        np.testing.assert_allclose(out[0].numpy(), obs, rtol=2 ** -23, atol=1e-30)
        worst = max(worst, float(np.abs(state.numpy() - env.state).max()))
        ends += int(term.sum() + trunc.sum())
    assert ends > 300  # hundreds of episode ends and autoresets were compared
    assert worst <= 1e-15  # float64 state: at most a last-bit difference


@pytest.mark.slow  # the tail's compacted graph compiled (up to a minute cold): make e2e
def test_the_fused_step_equals_the_eager_one_within_float_tolerance():
    """Whole runs on both paths: the same episodes and replay, the weights within ATOL/RTOL, the same
    counters; the graph took every step, those after the first run's last episode compacted."""
    eager, fused = cartpole_dqn(False), cartpole_dqn(True)
    assert eager._fused is None and isinstance(fused._fused, FusedDQNStep)
    calls = counting(fused)
    a, b = eager.run(), fused.run()
    assert len(calls) == b.vector_steps and calls[0] == RUNS
    assert {1, 2, 3} <= set(calls)  # the tail: the compacted graph at 3, 2 and 1 live runs
    np.testing.assert_array_equal(a.lengths_RE, b.lengths_RE)
    np.testing.assert_array_equal(a.returns_RE, b.returns_RE)
    ea, fa = eager.agent, fused.agent
    np.testing.assert_array_equal(ea.replay.action, fa.replay.action)
    np.testing.assert_array_equal(ea.replay.obs, fa.replay.obs)
    np.testing.assert_array_equal(ea.updates_R, fa.updates_R)
    assert ea.updates_R.min() > 200 and torch.equal(ea.adam_t, fa.adam_t)
    assert (ea.online - ea.target).abs().max() > 1e-3  # the weights moved: the comparison means something
    torch.testing.assert_close(fa.online, ea.online, atol=ATOL, rtol=RTOL)
    torch.testing.assert_close(fa.target, ea.target, atol=ATOL, rtol=RTOL)
    torch.testing.assert_close(fa.adam_v, ea.adam_v, atol=1e-12, rtol=1e-4)
    np.testing.assert_allclose(fa.last_loss_R, ea.last_loss_R, rtol=1e-4)


# every branch of the update's arithmetic in the graph: Double DQN, Huber, clipping, target sync by steps
OPTIONS = {"double": True, "loss": "huber", "max_grad_norm": 0.5, "target_update": "steps", "target_every": 5}


@pytest.mark.parametrize("options", [{}, pytest.param(OPTIONS, marks=pytest.mark.slow, id="options")],
                         ids=lambda o: "defaults" if not o else "options")  # options: graphs of their own, make e2e
def test_one_fused_update_equals_the_eager_one(options):
    """The first gradient steps (learning starts at batch_size transitions)."""
    runners = [cartpole_dqn(c, **options) for c in (False, True)]
    for runner in runners:
        runner.obs_NO, _ = runner.env.reset(seed=runner.env_seeds)
        while runner.agent.updates_R.min() < 1:
            runner._step()
    eager, fused = (r.agent for r in runners)
    # a run whose first episode ended later reached batch_size transitions sooner: a few steps ahead
    assert eager.updates_R.tolist() == fused.updates_R.tolist() and fused.updates_R.min() == 1
    torch.testing.assert_close(fused.online, eager.online, atol=1e-7, rtol=1e-5)
    torch.testing.assert_close(fused.target, eager.target, atol=1e-7, rtol=1e-5)
    np.testing.assert_allclose(fused.last_loss_R, eager.last_loss_R, rtol=1e-5)


def test_a_configuration_outside_the_graph_keeps_the_eager_step_and_says_why(caplog):
    with caplog.at_level(logging.INFO, logger="rl_lab.batched.fused"):
        runner = cartpole_dqn(True, prioritized=True)
    assert runner._fused is None
    assert "agent.prioritized and agent.n_step > 1 are not in the graph" in caplog.text


def checkpoint_after(steps: int, compile: bool) -> dict:
    """A 20-episode run's checkpoint after ``steps`` steps, pickled and loaded as a checkpoint file holds it."""
    runner = cartpole_dqn(compile, episodes=20)
    runner.obs_NO, _ = runner.env.reset(seed=runner.env_seeds)
    for _ in range(steps):
        runner._step()
    return pickle.loads(pickle.dumps(runner.checkpoint_state()))


@pytest.mark.slow  # two more fused agents compiled: make e2e
def test_the_fused_path_repeats_itself_and_resumes_bit_for_bit():
    """A run, and the same seed checkpointed mid-run and restored into a new runner: the same episodes
    and weights, bit for bit."""
    whole, resumed = (cartpole_dqn(True, episodes=20) for _ in range(2))
    reference = whole.run()
    resumed.restore(checkpoint_after(300, compile=True))
    again = resumed.run()
    np.testing.assert_array_equal(again.returns_RE, reference.returns_RE)
    assert torch.equal(resumed.agent.online, whole.agent.online)
    assert torch.equal(resumed.agent.adam_m, whole.agent.adam_m)
    np.testing.assert_array_equal(resumed.agent.replay.obs, whole.agent.replay.obs)


@pytest.mark.slow  # graphs of another batch size compiled: make e2e
def test_a_fused_run_does_not_depend_on_its_neighbours():
    """Runs 0-1 of a 4-run batch and the same runs alone as a 2-run batch: bit for bit, the tail's
    compacted graphs (other numbers of live runs in each batch) included."""
    four, two = cartpole_dqn(True, episodes=20), cartpole_dqn(True, episodes=20, runs=2)
    a, b = four.run(), two.run()
    np.testing.assert_array_equal(a.returns_RE[:2], b.returns_RE)
    assert torch.equal(four.agent.online[:2], two.agent.online)
    assert torch.equal(four.agent.adam_v[:2], two.agent.adam_v)


@pytest.mark.slow  # make e2e, beside the other whole-run comparisons
def test_an_eager_checkpoint_resumes_on_the_fused_path():
    """The paths keep one state: an eager run checkpointed mid-run and restored with agent.compile=true
    finishes as the eager run does (the same episodes, weights within ATOL/RTOL)."""
    whole, resumed = cartpole_dqn(False, episodes=20), cartpole_dqn(True, episodes=20)
    reference = whole.run()
    resumed.restore(checkpoint_after(300, compile=False))
    again = resumed.run()
    np.testing.assert_array_equal(again.returns_RE, reference.returns_RE)
    torch.testing.assert_close(resumed.agent.online, whole.agent.online, atol=ATOL, rtol=RTOL)
    np.testing.assert_array_equal(resumed.agent.updates_R, whole.agent.updates_R)
