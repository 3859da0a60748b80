"""runner.shards: the runs split between processes give the numbers of one process, in MLflow too."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from mlflow.tracking import MlflowClient

from rl_lab.config import AgentConfig, ConfigError
from rl_lab.experiment import run_experiment
from rl_lab.shards import shard_bounds, shard_count
from tests.conftest import copied_store, make_cfg
from tests.test_divergence import nan_agent  # noqa: F401 - the fixture registering the failing agent

TIMING = {"wall_time_s", "env_steps_per_s"}  # the only summary entries that may differ

CASES = {
    # the article's DQN with its periodic checks and best agents, on 5 runs (shards of 3 and 2) of short episodes
    "dqn": ("experiment=cartpole_dqn_article", "runner.runs=5", "runner.episodes=24", "runner.eval_every=8",
            "runner.eval_every_episodes=3", "runner.eval_episodes=5", "env.max_episode_steps=60",
            "agent.buffer_size=500", "agent.workers=1"),
    # a policy agent on a step budget with two envs per run
    "ppo": ("agent=ppo", "runner.runs=4", "runner.steps=256", "runner.episodes=null", "runner.envs_per_run=2",
            "agent.n_steps=16", "agent.batch_size=32", "runner.eval_episodes=3"),
    # an agent on the kit (replay, Adam states and streams nested in its state_dict), Box actions
    "sac": ("agent=sac", "env=gym", "env.id=Pendulum-v1", "env.max_episode_steps=40", "runner.runs=4",
            "runner.steps=160", "runner.episodes=null", "agent.network.hidden=[16,16]", "agent.batch_size=16",
            "agent.learning_starts=40", "runner.eval_episodes=2"),
    # TD3's delayed actor and its action noise (pendulum_td3 trains in shards)
    "td3": ("agent=td3", "env=gym", "env.id=Pendulum-v1", "env.max_episode_steps=40", "runner.runs=4",
            "runner.steps=160", "runner.episodes=null", "agent.network.hidden=[16,16]", "agent.batch_size=16",
            "agent.learning_starts=40", "agent.action_noise=0.1", "runner.eval_episodes=2"),
}


def experiment(tmp_path, name: str, *overrides: str):
    uri = copied_store(tmp_path / name / "mlflow.db")
    cfg = make_cfg(*overrides, "runner.progress=none", "runner.log_every=1", f"tracking.uri={uri}",
                   f"tracking.artifact_location={tmp_path / name / 'art'}")
    return run_experiment(cfg, output_dir=tmp_path / name / "out", resolved={}), MlflowClient(uri)


def histories(client: MlflowClient, run_id: str) -> dict[str, list[tuple[int, float]]]:
    run = client.get_run(run_id)
    # NaN (a policy agent's epsilon) as None, so that equal histories compare equal
    return {key: sorted((m.step, None if np.isnan(m.value) else m.value) for m in client.get_metric_history(run_id, key))
            for key in run.data.metrics if key not in TIMING}


def same(a, b) -> bool:
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and torch.equal(a, b)
    if isinstance(a, np.ndarray):
        return np.array_equal(a, b)
    return a == b


def test_shard_bounds_cover_every_run_once():
    assert shard_bounds(20, 2) == [(0, 10), (10, 20)]
    assert shard_bounds(7, 3) == [(0, 3), (3, 5), (5, 7)]
    assert [b - a for a, b in shard_bounds(5, 5)] == [1] * 5


# ppo in make test; dqn, sac and td3 (torch agents' shard processes) in make e2e
@pytest.mark.parametrize("case", [pytest.param(case, marks=[pytest.mark.slow] if case != "ppo" else [])
                                  for case in sorted(CASES)])
def test_two_shards_give_one_process_numbers_bit_for_bit(tmp_path, case, one_torch_thread):
    """Curves, checks, greedy evaluations, summary, MLflow histories and saved agents: equal."""
    one, one_client = experiment(tmp_path, "one", *CASES[case])
    two, two_client = experiment(tmp_path, "two", *CASES[case], "runner.shards=2")
    pd.testing.assert_frame_equal(pd.read_csv(two.curves_path), pd.read_csv(one.curves_path))
    assert {k: v for k, v in two.summary.items() if k not in TIMING} == \
        pytest.approx({k: v for k, v in one.summary.items() if k not in TIMING}, rel=0, abs=0, nan_ok=True)
    np.testing.assert_array_equal(two.eval_result.returns_RE, one.eval_result.returns_RE)
    assert histories(two_client, two.parent_run_id) == histories(one_client, one.parent_run_id)
    assert two_client.get_run(two.parent_run_id).data.tags["rl_lab.shards"] == "2"
    assert [histories(two_client, r) for r in two.child_run_ids] == [histories(one_client, r) for r in one.child_run_ids]
    if case == "dqn":  # checks logged per run, each run's best agent kept
        checks = two_client.get_metric_history(two.parent_run_id, "periodic_eval_mean")
        assert sorted(m.step for m in checks) == [8, 16, 24]
    for a, b in zip(sorted(one.agent_paths), sorted(two.agent_paths), strict=True):
        sa, sb = torch.load(a, weights_only=True), torch.load(b, weights_only=True)
        assert sa.keys() == sb.keys() and all(same(sa[k], sb[k]) for k in sa), a.name
    assert two.result.vector_steps > 0 and two.result.env_steps == one.result.env_steps


def sharded_runner(cfg, callbacks=()):
    from rl_lab.experiment import build, periodic_callback
    from rl_lab.shards import ShardedRunner

    built = build(cfg)
    return ShardedRunner(cfg=cfg, periodic=None, build=build, make_periodic=periodic_callback, env=built.env,
                         agent=built.agent, schedule=built.schedule, episodes=cfg.runner.episodes,
                         steps=cfg.runner.steps, seeds=built.seeds, env_seeds=built.env_seeds, callbacks=callbacks)


def test_a_checkpoint_holds_every_shard_and_a_restored_runner_continues_bit_for_bit(tmp_path, one_torch_thread):
    """Each shard's runner state at its next episode end goes into the checkpoint; a new runner
    restored from it ends where the uninterrupted one does: results and agents."""
    from tests.conftest import RecordedCheckpoints

    cfg = make_cfg(*CASES["dqn"], "runner.shards=2")
    reference = sharded_runner(cfg)
    expected = reference.run()
    checkpoints = RecordedCheckpoints(tmp_path, every=8)
    sharded_runner(cfg, [checkpoints]).run()
    state = checkpoints.saved[0]
    assert [len(part["episodes_R"]) for part in state["shards"]] == [3, 2]
    assert 8 <= state["episodes_R"].min() < 24 and (state["episodes_R"] == np.concatenate(
        [part["episodes_R"] for part in state["shards"]])).all()  # the merged arrays are the shards' own
    resumed = sharded_runner(cfg)
    resumed.restore(state)
    result = resumed.run()
    for name in ("returns_RE", "lengths_RE", "env_steps_RE", "episodes_R"):
        np.testing.assert_array_equal(getattr(result, name), getattr(expected, name))
    a, b = resumed.agent.state_dict(), reference.agent.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a if isinstance(a[k], torch.Tensor))


def test_a_diverged_run_in_a_shard_is_stopped_and_the_rest_finish(tmp_path, nan_agent):  # noqa: F811
    """The test agent fails its own run 1: run 1 of the first shard and run 3 (1 of the second)
    of the experiment. Those two alone end FAILED, each named with its experiment's number."""
    cfg = make_cfg("runner.runs=4", "runner.episodes=12", "runner.shards=2", "runner.on_divergence=stop_run",
                   "runner.eval_episodes=2", "runner.progress=none", f"tracking.uri=sqlite:///{tmp_path / 'm.db'}",
                   f"tracking.artifact_location={tmp_path / 'art'}")
    cfg.agent = AgentConfig(name="nan_at_5")
    report = run_experiment(cfg, output_dir=tmp_path / "out", resolved={"agent": {"name": "nan_at_5"}})
    assert report.result.failed == {1: "test weights is not finite in run 1 (episode 5)",
                                    3: "test weights is not finite in run 3 (episode 5)"}
    assert np.isnan(report.result.returns_RE[[1, 3], 5:]).all() and not np.isnan(report.result.returns_RE[[0, 2]]).any()
    client = MlflowClient(f"sqlite:///{tmp_path / 'm.db'}")
    assert [client.get_run(r).info.status for r in report.child_run_ids] == ["FINISHED", "FAILED", "FINISHED", "FAILED"]
    history = client.get_metric_history(report.child_run_ids[3], "episode_return")
    assert sorted(m.step for m in history) == [0, 1, 2, 3, 4]  # its history up to the divergence


def test_stop_experiment_in_a_shard_fails_the_experiment_naming_the_run(tmp_path, nan_agent):  # noqa: F811
    cfg = make_cfg("runner.runs=4", "runner.episodes=12", "runner.shards=2", "runner.on_divergence=stop_experiment",
                   "runner.progress=none", f"tracking.uri=sqlite:///{tmp_path / 'm.db'}",
                   f"tracking.artifact_location={tmp_path / 'art'}")
    cfg.agent = AgentConfig(name="nan_at_5")
    with pytest.raises(FloatingPointError, match=r"test weights is not finite in run [13] \(episode 5\)"):
        run_experiment(cfg, output_dir=tmp_path / "out", resolved={"agent": {"name": "nan_at_5"}})
    client = MlflowClient(f"sqlite:///{tmp_path / 'm.db'}")
    runs = client.search_runs([client.get_experiment_by_name("rl-lab").experiment_id])
    assert {r.info.status for r in runs} == {"FAILED"} and len(runs) == 5


def test_auto_takes_one_shard_per_core_where_shards_change_nothing():
    auto = ("runner.shards=null",)
    assert shard_count(make_cfg(*auto, "runner.runs=20"), cores=2) == (2, "auto, 2 cores")
    assert shard_count(make_cfg(*auto, "runner.runs=20"), cores=1)[0] == 1
    assert shard_count(make_cfg(*auto, "runner.runs=3"), cores=2)[0] == 1  # shards of at least 2 runs
    assert shard_count(make_cfg(*auto, "runner.eval_every=10", "runner.stop_learning_at=100"), cores=2) == \
        (1, "auto, 1 with runner.stop_learning_at")
    assert shard_count(make_cfg(*auto, "runner.callbacks=[{_target_: rl_lab.callbacks.Callback}]"), cores=2) == \
        (1, "auto, 1 with runner.callbacks")
    assert shard_count(make_cfg(*auto, "agent=dqn", "agent.device=cuda"), cores=2) == (1, "auto, 1 with agent.device=cuda")
    with pytest.raises(ConfigError, match="runner.shards=2 forks CPU processes; with agent.device=cuda use runner.shards=1"):
        shard_count(make_cfg("agent=dqn", "agent.device=cuda", "runner.shards=2"), cores=2)
    assert make_cfg("experiment=cartpole_dqn_article").runner.shards is None  # the article's preset: auto


@pytest.mark.parametrize("overrides, match", [
    (("runner.runs=5", "runner.shards=3"), r"runner\.shards: 3 must be at most runner\.runs // 2 = 2"),
    (("runner.shards=2", "runner.callbacks=[{_target_: rl_lab.callbacks.Callback}]"),
     r"runner\.shards: 2 does not take runner\.callbacks yet"),
])
def test_shards_that_cannot_work_are_refused_in_one_line(overrides, match):
    with pytest.raises(ConfigError, match=match):
        make_cfg(*overrides)


@pytest.mark.e2e  # two rl-lab commands, a reference and a real Ctrl-C: about 70 s, so in `make e2e`
def test_ctrl_c_checkpoints_every_shard_and_the_same_command_resumes_to_the_same_numbers(tmp_path):
    """A user's Ctrl-C: each shard's state goes into the checkpoint, the shard processes go, the
    MLflow runs end KILLED; the same command then continues, and the curves are those of an
    uninterrupted run in one process, each episode in MLflow once."""
    from rl_lab import checkpoint as ckpt

    # 1200 episodes: the shards train for some seconds (400 took 1.5 s, and CI's Ctrl-C came after the end)
    episodes = 1200
    budget = ("runner.runs=4", f"runner.episodes={episodes}", "runner.progress=none", "runner.eval_episodes=5")
    reference, _ = experiment(tmp_path, "reference", *budget)
    uri = copied_store(tmp_path / "m.db")
    cmd = [os.path.join(os.path.dirname(sys.executable), "rl-lab"), *budget, "runner.shards=2", f"tracking.uri={uri}",
           f"hydra.run.dir={tmp_path / 'out'}"]
    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = []
    for line in proc.stdout:  # wait until the shards train
        lines.append(line)
        if "shard processes" in line:
            break
    # the shards and the MLflow writer start after that line; on a loaded machine that can take seconds
    deadline, children = time.monotonic() + 60, []
    while len(children) < 3 and time.monotonic() < deadline:
        time.sleep(0.5)
        children = subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True, text=True).stdout.split()
    time.sleep(1.0)  # let the shards get into training before the Ctrl-C
    # the shards, forked from the command; its other child is the MLflow writer (rl_lab.mlflow_writer)
    shards = [pid for pid in children if b"mlflow_writer" not in Path(f"/proc/{pid}/cmdline").read_bytes()]
    assert len(children) == 3 and len(shards) == 2, "".join(lines)
    proc.send_signal(signal.SIGINT)
    out = "".join(lines) + proc.communicate(timeout=60)[0]
    assert proc.returncode == 128 + signal.SIGINT, out[-3000:]
    assert "stopped by signal 2; checkpoint at" in out
    for pid in shards:  # the shard processes are gone, not orphaned
        assert not os.path.exists(f"/proc/{pid}") or "zombie" in open(f"/proc/{pid}/status").read().lower()
    client = MlflowClient(uri)
    experiment_id = client.get_experiment_by_name("rl-lab").experiment_id
    assert {r.info.status for r in client.search_runs([experiment_id])} == {"KILLED"}
    saved = ckpt.load_latest(tmp_path / "out")["runner"]
    assert len(saved["shards"]) == 2 and saved["episodes_R"].min() < episodes  # stopped mid-training
    again = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr[-3000:]
    assert "resuming" in again.stdout + again.stderr
    pd.testing.assert_frame_equal(pd.read_csv(tmp_path / "out" / "curves.csv"), pd.read_csv(reference.curves_path))
    runs = client.search_runs([experiment_id])
    assert len(runs) == 5 and {r.info.status for r in runs} == {"FINISHED"}
    for child in [r for r in runs if "mlflow.parentRunId" in r.data.tags]:
        steps = [m.step for m in client.get_metric_history(child.info.run_id, "episode_return")]
        assert sorted(steps) == list(range(episodes))  # every episode once
