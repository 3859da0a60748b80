"""agent.workers for PPO: each minibatch's gradient step shared between processes by runs
(rl_lab/kit/on_policy.py MinibatchStep, rl_lab/batched/workers.py UpdatePool).

The numbers must not depend on how the runs are split, a one-run share included (a
batch of one run rounds otherwise), nor on whether a helper computed them."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rl_lab.experiment import build
from rl_lab.runner import Runner
from tests.conftest import make_cfg

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tests/conftest.py

SMALL = ["agent=ppo", "agent.n_steps=16", "agent.batch_size=16", "agent.n_epochs=3", "runner.envs_per_run=2",
         "runner.episodes=null", "agent.ent_coef=0.01", "agent.clip_range_vf=0.3"]


def trained(*overrides, runs=3, steps=300):
    cfg = make_cfg(*SMALL, f"runner.runs={runs}", f"runner.steps={steps}", *overrides)
    built = build(cfg)
    result = Runner(env=built.env, agent=built.agent, schedule=built.schedule, episodes=None, steps=steps,
                    seeds=built.seeds, env_seeds=built.env_seeds).run()
    return built.agent, result


STATE = ("params", "exp_avg", "exp_avg_sq", "adam_steps")


@pytest.mark.parametrize("target_kl", ["null", "1e-5"])
def test_two_processes_train_exactly_what_one_does(target_kl):
    """3 runs on 2 processes: the helper's share is one run (computed as a pair, see
    MinibatchStep.step); with a target KL, runs stop on their own and the split follows
    the runs still stepping."""
    one, res_one = trained("agent.workers=1", f"agent.target_kl={target_kl}")
    two, res_two = trained("agent.workers=2", f"agent.target_kl={target_kl}")
    assert one.shared_step.pool is None and two.shared_step.pool is not None and len(two.shared_step.pool.procs) == 1
    np.testing.assert_array_equal(res_two.returns_RE, res_one.returns_RE)
    for name in STATE:  # bit for bit
        assert torch.equal(getattr(two, name), getattr(one, name)), name
    np.testing.assert_array_equal(two.kl_stops_R, one.kl_stops_R)
    if target_kl != "null":  # the veto came back from the helper's run too
        assert (one.kl_stops_R > 0).all() and len(set(one.kl_stops_R.tolist())) > 1  # each run its own stops
    two.close()
    assert two.shared_step.pool is None


def test_any_split_of_the_runs_computes_the_whole_stacks_numbers():
    agent, _ = trained("agent.workers=1", runs=4, steps=100)
    learner, R = agent.learner, agent.num_runs
    idx = agent.shuffled()[:, :16]
    lr, active = np.full(R, 1e-3), np.array([True, True, False, True])
    before = [getattr(agent, n).clone() for n in STATE]

    def stepped(bounds):
        for t, b in zip((getattr(agent, n) for n in STATE), before):
            t.copy_(b)
        loss = np.zeros(R)
        for lo, hi in zip(bounds[:-1], bounds[1:]):
            learner.step(lo, hi, idx, active, lr, None, loss)
        return [getattr(agent, n).clone() for n in STATE], agent.grads.clone(), loss

    whole, grads, loss = stepped([0, R])
    assert np.isnan(loss[2]) and np.isfinite(loss[[0, 1, 3]]).all()
    assert torch.equal(whole[0][2], before[0][2]) and not torch.equal(whole[0][0], before[0][0])
    for bounds in ([0, 1, 4], [0, 3, 4], [0, 1, 2, 3, 4], [0, 2, 4]):
        state, g, l = stepped(bounds)
        assert all(torch.equal(a, b) for a, b in zip(state, whole)), bounds
        np.testing.assert_array_equal(l, loss)
        for k in np.flatnonzero(active):
            assert torch.equal(g[k], grads[k]), (bounds, k)


def test_auto_workers_take_the_jobs_cores_with_four_runs_each(monkeypatch):
    monkeypatch.setenv("RL_LAB_JOB_CORES", "2")  # what the CLI sets (rl_lab.cli.limit_threads)
    assert build(make_cfg(*SMALL, "runner.runs=8", "runner.steps=32")).agent.workers == 2
    assert build(make_cfg(*SMALL, "runner.runs=7", "runner.steps=32")).agent.workers == 1  # < 4 runs each
    monkeypatch.setenv("RL_LAB_JOB_CORES", "1")  # a parallel launcher's job on one core
    assert build(make_cfg(*SMALL, "runner.runs=8", "runner.steps=32")).agent.workers == 1
    monkeypatch.setenv("RL_LAB_JOB_CORES", "2")
    a2c = build(make_cfg("agent=a2c", "runner.runs=8", "runner.steps=32", "runner.episodes=null")).agent
    assert a2c.workers == 1  # one process: A2C's step on 8 x 5 cells is too small to share
