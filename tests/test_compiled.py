"""agent.compile: DQN's update as one torch.compile graph (rl_lab/batched/compiled.py).

Between the compiled and the eager path the numbers agree within a float tolerance (fused loops
round in another order); on the compiled path a seed repeats itself and resumes bit for bit."""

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

from rl_lab import checkpoint as ckpt
from rl_lab.agents.base import Transitions
from rl_lab.agents.dqn import DQN
from rl_lab.batched.compiled import CompileUnavailable, compile_step
from rl_lab.config import ConfigError, DQNConfig
from tests.conftest import make_cfg

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tests/conftest.py

EXE = str(Path(sys.executable).with_name("rl-lab"))
OBS, RUNS = 3, 4
# one update of a 16 x 16 MLP: a parameter moves by lr ~ 1e-3, so 1e-7 of it is float32's rounding of a
# few reordered sums, and a wrong gradient (a missing term, another run's row) is off by 1e-4 or more
ATOL, RTOL = 1e-7, 1e-5


def make_agent(**overrides):
    cfg = DQNConfig(**{"hidden": [16, 16], "batch_size": 8, "buffer_size": 64, "learning_starts": 40, "lr": 1e-3,
                       "workers": 1, **overrides})
    return DQN(config=cfg, observation_space=gymnasium.spaces.Box(-1.0, 1.0, shape=(OBS,)),
               action_space=gymnasium.spaces.Discrete(2), num_runs=RUNS,
               rngs=[np.random.default_rng(100 + k) for k in range(RUNS)])


def fill(agent, steps, seed=0, live=None):
    """``steps`` stored transitions per run, the same for every agent given the same seed."""
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        mask = np.ones(RUNS, bool) if live is None else live
        agent.learn(Transitions(rng.normal(size=(RUNS, OBS)).astype(np.float32), rng.integers(2, size=RUNS),
                                rng.normal(size=RUNS), rng.normal(size=(RUNS, OBS)).astype(np.float32),
                                rng.random(RUNS) < 0.2, np.zeros(RUNS, bool), mask))


# every branch of the step's arithmetic in one graph: Double DQN's target, the Huber loss, clipping
OPTIONS = {"double": True, "loss": "huber", "max_grad_norm": 0.5}


def test_one_compiled_update_equals_the_eager_one_within_float_tolerance():
    eager, compiled = make_agent(**OPTIONS), make_agent(**OPTIONS, compile=True)
    for agent in (eager, compiled):
        fill(agent, 39)  # the replays, identical, one transition short of the first update
        assert agent.updates_R.sum() == 0
        fill(agent, 1, seed=1)
    assert eager.updates_R.tolist() == compiled.updates_R.tolist() == [1] * RUNS
    moved = (eager.online - eager.target).abs().max().item()
    assert moved > 1e-4  # the update did move the weights, so the comparison below means something
    torch.testing.assert_close(compiled.online, eager.online, atol=ATOL, rtol=RTOL)
    torch.testing.assert_close(compiled.adam_v, eager.adam_v, atol=1e-12, rtol=1e-4)
    np.testing.assert_allclose(compiled.last_loss_R, eager.last_loss_R, rtol=1e-5)


@pytest.mark.slow  # a second and a third graph compiled (20 s cold): make e2e
def test_a_step_of_some_runs_only_keeps_the_others_and_matches_eager():
    """Two of four runs active: the compacted step (a second, dynamic-size graph) leaves the idle
    runs' weights bit for bit and updates the active ones as eager does."""
    live = np.array([True, False, False, True])
    eager, compiled = make_agent(), make_agent(compile=True)
    for agent in (eager, compiled):
        fill(agent, 40)
        before = agent.online.clone()
        fill(agent, 2, seed=1, live=live)
        assert torch.equal(agent.online[~live], before[~live])
    assert eager.updates_R.tolist() == compiled.updates_R.tolist() == [3, 1, 1, 3]
    torch.testing.assert_close(compiled.online, eager.online, atol=ATOL, rtol=RTOL)


def test_without_a_compiler_agent_compile_is_refused_by_key(monkeypatch, tmp_path):
    monkeypatch.setenv("PATH", str(tmp_path))  # no g++ here
    monkeypatch.delenv("CXX", raising=False)
    with pytest.raises(ConfigError, match=r"agent\.compile: needs a C\+\+ compiler.*apt-get install -y g\+\+"):
        make_cfg("agent=dqn", "agent.compile=true")
    with pytest.raises(CompileUnavailable, match="agent.compile=false"):
        compile_step(lambda x: x)
    make_cfg("agent=dqn")  # the eager path needs none


def test_agent_compile_on_a_gpu_is_refused_by_key():
    with pytest.raises(ConfigError, match=r"agent\.compile: compiles the update for agent\.device=cpu only"):
        make_cfg("agent=dqn", "agent.compile=true", "agent.device=cuda")


CLI_ARGS = ["agent=dqn", "agent.compile=true", "runner.runs=2", "runner.episodes=60", "runner.checkpoint_every=10",
            "env.max_episode_steps=100", "runner.eval_episodes=0", "runner.progress=none", "runner.log_every=5"]


@pytest.mark.slow  # rl-lab processes compiled, killed and run again: make e2e
def test_the_compiled_path_repeats_itself_and_resumes_bit_for_bit_after_sigkill(tmp_path):
    """Uninterrupted, then killed after a checkpoint and run again: the same curves, float for float.
    Inductor's kernels land under the launch directory's outputs/compile_cache."""
    ref_dir, kill_dir = tmp_path / "reference", tmp_path / "killed"
    ref_dir.mkdir(), kill_dir.mkdir()
    env = {**os.environ}
    env.pop("TORCHINDUCTOR_CACHE_DIR", None)
    cmd = [EXE, *CLI_ARGS, "tracking.enabled=false"]
    done = subprocess.run(cmd, cwd=ref_dir, capture_output=True, text=True, timeout=600, env=env)
    assert done.returncode == 0, done.stderr[-3000:]
    assert any((ref_dir / "outputs" / "compile_cache").rglob("*.so")), "no compiled kernels cached under outputs/"
    proc = subprocess.Popen(cmd, cwd=kill_dir, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    deadline = time.time() + 300
    while not list((kill_dir / "outputs" / "runs").rglob(ckpt.NAME)):
        assert proc.poll() is None and time.time() < deadline, proc.communicate()[1][-3000:]
        time.sleep(0.05)
    time.sleep(0.5)  # on past the checkpoint: those episodes are replayed, not duplicated
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    again = subprocess.run(cmd, cwd=kill_dir, capture_output=True, text=True, timeout=600, env=env)
    assert again.returncode == 0, again.stderr[-3000:]
    reference = pd.read_csv(next(ref_dir.rglob("curves.csv")))
    pd.testing.assert_frame_equal(pd.read_csv(next(kill_dir.rglob("curves.csv"))), reference)
