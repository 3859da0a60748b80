"""agent.workers: helper processes that share DQN's gradient step (rl_lab/batched/workers.py).

The numbers must not depend on how many processes computed them; a helper's
failure must surface in the main process; bad settings are refused by key."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import gymnasium
import numpy as np
import pandas as pd
import pytest
import torch

from rl_lab.agents.base import DivergenceError, Transitions
from rl_lab.agents.dqn import DQN
from rl_lab.config import ConfigError, DQNConfig
from tests.conftest import rl_lab_cli

OBS = 3


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tests/conftest.py


def make_agent(runs=8, **overrides):
    cfg = DQNConfig(**{"hidden": [16, 16], "batch_size": 4, "buffer_size": 40, "target_every": 3, **overrides})
    return DQN(config=cfg, observation_space=gymnasium.spaces.Box(-1.0, 1.0, shape=(OBS,)),
               action_space=gymnasium.spaces.Discrete(2), num_runs=runs,
               rngs=[np.random.default_rng(100 + k) for k in range(runs)])


def transitions(rng, R, mask):
    return Transitions(rng.normal(size=(R, OBS)).astype(np.float32), rng.integers(2, size=R), rng.normal(size=R),
                       rng.normal(size=(R, OBS)).astype(np.float32), rng.random(R) < 0.2, np.zeros(R, bool), mask)


def drive(agent, steps=120, seed=0):
    """learn / act / episode ends as the runner calls them; late on, most runs are
    masked (finished), so each process's share takes its compacted path too."""
    rng = np.random.default_rng(seed)
    R = agent.num_runs
    actions = []
    for t in range(steps):
        live = np.ones(R, bool) if t < steps // 2 else np.isin(np.arange(R), [1, 6])
        batch = transitions(rng, R, live & (rng.random(R) < 0.95))
        actions.append(agent.act(batch.obs_RO, np.full(R, 0.2)))
        agent.learn(batch)
        agent.end_episodes(batch.mask_R & (rng.random(R) < 0.1))
    return np.array(actions)


def test_two_processes_compute_exactly_what_one_does():
    one, two = make_agent(workers=1), make_agent(workers=2)
    acts_one, acts_two = drive(one), drive(two)
    assert two.shared_step.pool is not None and len(two.shared_step.pool.procs) == 1 and one.shared_step.pool is None
    assert two.shared_step.pool.bounds.tolist() == [0, 4, 8]  # this process: runs 0-3, the helper: 4-7
    np.testing.assert_array_equal(acts_two, acts_one)
    assert two.updates_R.tolist() == one.updates_R.tolist() and one.updates_R.min() > 40
    for name in ("online", "target", "adam_m", "adam_v", "adam_t"):  # bit for bit
        assert torch.equal(getattr(two, name), getattr(one, name)), name
    np.testing.assert_array_equal(two.last_loss_R, one.last_loss_R)
    two.close()
    assert not two.shared_step.pool  # closed; the agent still acts in this process
    two.act(np.zeros((8, OBS), np.float32), np.zeros(8))


class RowCounter:
    """A RunRangeStep that is not DQN: each run's row of a shared tensor adds lr * t when
    active, and records the process that computed it; its "loss" is its rows' sum."""

    def __init__(self, runs):
        self.acc = torch.zeros(runs, dtype=torch.float64).share_memory_()
        self.pid = torch.zeros(runs, dtype=torch.int64).share_memory_()

    def step(self, lo, hi, rows_RB, active_R, lr_R, t_R, loss_R):
        self.acc[lo:hi] += torch.as_tensor(np.where(active_R[lo:hi], lr_R[lo:hi] * t_R[lo:hi], 0.0))
        self.pid[lo:hi] = os.getpid()
        loss_R[lo:hi] = rows_RB[lo:hi].sum(axis=1)


def test_the_pool_runs_any_run_range_step_handed_to_its_forked_helpers():
    """workers.py knows no agent: the learner object itself reaches the forked helper, whose
    writes to its shared tensors are seen here, and the losses of its share come back."""
    from rl_lab.batched.workers import UpdatePool

    R, B = 6, 3
    alone, shared = RowCounter(R), RowCounter(R)
    pool = UpdatePool(shared, num_runs=R, workers=2, batch_size=B, name="toy")
    rng = np.random.default_rng(0)
    try:
        for t in range(1, 5):
            rows, active, lr = rng.integers(100, size=(R, B)), rng.random(R) < 0.7, rng.random(R)
            t_R = np.full(R, float(t))
            loss_alone, loss_shared = np.full(R, np.nan), np.full(R, np.nan)
            alone.step(0, R, rows, active, lr, t_R, loss_alone)
            pool.step(rows, active, lr, t_R, loss_shared)
            np.testing.assert_array_equal(loss_shared, loss_alone)
        assert torch.equal(shared.acc, alone.acc)
        assert pool.bounds.tolist() == [0, 3, 6] and pool.procs[0].name == "rl-lab-toy-update-1"
        # each step splits the runs where the active ones divide evenly (the last step's split here)
        mid = int(pool.ctl["bounds"][1])
        assert abs(int(active[:mid].sum()) - int(active[mid:].sum())) <= 1
        assert (shared.pid[:mid] == os.getpid()).all()
        assert (shared.pid[mid:] == pool.procs[0].pid).all()  # computed in the helper
        # all active: the even split; the first two only: one each
        pool.step(rows, np.ones(R, bool), lr, t_R, loss_shared)
        assert pool.ctl["bounds"].tolist() == [0, 3, 6]
        pool.step(rows, np.arange(R) < 2, lr, t_R, loss_shared)
        assert pool.ctl["bounds"].tolist() == [0, 1, 6]
        assert shared.pid[0] == os.getpid() and shared.pid[1] == pool.procs[0].pid
    finally:
        pool.close()


def test_a_diverged_run_in_the_helpers_share_stops_only_that_run():
    agent = make_agent(workers=2, batch_size=2)
    rng = np.random.default_rng(0)
    agent.learn(transitions(rng, 8, np.ones(8, bool)))
    agent.learn(transitions(rng, 8, np.ones(8, bool)))  # both processes have stepped every run
    updates = agent.updates_R.copy()
    with torch.no_grad():
        agent.online[5] = float("inf")
    before = agent.online.clone()
    with pytest.raises(DivergenceError, match="dqn loss") as info:
        agent.learn(transitions(rng, 8, np.ones(8, bool)))
    assert info.value.runs == [5]
    assert agent.updates_R[5] == updates[5] and (np.delete(agent.updates_R - updates, 5) == 1).all()
    moved = ~(agent.online == before).all(dim=1)
    assert moved.tolist() == [True] * 5 + [False] + [True] * 2  # run 5 took no step; the others did
    agent.close()


def test_a_helper_that_dies_is_reported_in_the_main_process():
    agent = make_agent(workers=2, batch_size=2)
    rng = np.random.default_rng(0)
    for _ in range(3):
        agent.learn(transitions(rng, 8, np.ones(8, bool)))
    helper = agent.shared_step.pool.procs[0]
    helper.kill()
    helper.join(timeout=10)
    with pytest.raises(RuntimeError, match=r"rl-lab-dqn-update-1 exited .*agent\.workers=1"):
        agent.learn(transitions(rng, 8, np.ones(8, bool)))
    agent.close()


def test_workers_setting_is_checked_and_auto_follows_the_threads():
    with pytest.raises(ConfigError, match=r"agent\.workers=9 must be at most runner\.runs=8"):
        make_agent(workers=9)
    assert make_agent().shared_step.workers == 1  # auto, one torch thread (the fixture): one process
    torch.set_num_threads(2)
    assert make_agent().shared_step.workers == 2  # auto: two threads, 8 runs
    assert make_agent(runs=7).shared_step.workers == 1  # under 4 runs a process: not worth a helper
    assert make_agent(runs=7, workers=2).shared_step.workers == 2  # asked for: granted
    assert make_agent().shared_step.workers == 2 and make_agent().shared_step.pool is None  # helpers start at the first update


ARGS = ["agent=dqn", "agent.hidden=[16,16]", "agent.batch_size=8", "runner.runs=8", "runner.episodes=60",
        "env.max_episode_steps=100", "runner.eval_episodes=0", "runner.progress=none", "runner.threads=1"]


@pytest.mark.slow  # two rl-lab commands and a real Ctrl-C: make e2e
def test_cli_with_a_helper_gives_the_same_curves_and_survives_ctrl_c(tmp_path):
    """A real CLI run with agent.workers=2 equals agent.workers=1; Ctrl-C reaches the whole
    process group, the helper ignores it and the main process checkpoints and stops;
    re-running the same command resumes and completes with the same curves."""
    one = tmp_path / "one"
    one.mkdir()
    done = rl_lab_cli(*ARGS, "agent.workers=1", f"tracking.uri=sqlite:///{one / 'm.db'}", cwd=one)
    assert done.returncode == 0, done.stderr[-3000:]
    reference = pd.read_csv(next(one.rglob("curves.csv")))

    two = tmp_path / "two"
    two.mkdir()
    cmd = [str(Path(sys.executable).with_name("rl-lab")), *ARGS, "agent.workers=2", "runner.checkpoint_every=5", f"tracking.uri=sqlite:///{two / 'm.db'}"]
    proc = subprocess.Popen(cmd, cwd=two, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    deadline = time.time() + 120
    while not list((two / "outputs").rglob("checkpoint.pt")):
        assert proc.poll() is None and time.time() < deadline, proc.communicate()[1][-3000:]
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGINT)  # what a terminal's Ctrl-C does
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + signal.SIGINT, err[-3000:]
    assert "Re-run the same command to resume" in err
    again = subprocess.run(cmd, cwd=two, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr[-3000:]
    pd.testing.assert_frame_equal(pd.read_csv(next(two.rglob("curves.csv"))), reference)


def test_the_number_of_workers_is_not_part_of_an_experiments_identity():
    """A run checkpointed with 2 processes may resume with 1 (same numbers), not with another lr."""
    from rl_lab.checkpoint import config_hash

    def resolved(**agent):
        return {"env": {"name": "cartpole"}, "agent": {"name": "dqn", "lr": 5e-4, "workers": None, **agent},
                "schedule": {"name": "constant"}, "runner": {"runs": 8}, "tracking": {"experiment": "x"}}

    assert config_hash(resolved(workers=2)) == config_hash(resolved(workers=1)) == config_hash(resolved())
    assert config_hash(resolved(lr=1e-3)) != config_hash(resolved())
