"""The `rl-lab` command end to end, as a user runs it (real subprocesses, real store)."""

from __future__ import annotations

import pytest
from mlflow.tracking import MlflowClient

from tests.conftest import copied_store, rl_lab_cli
from tests.servers import free_port


def all_runs(uri):
    client = MlflowClient(uri)
    exps = client.search_experiments()
    return client.search_runs([e.experiment_id for e in exps]) if exps else []


@pytest.mark.slow  # rl-lab subprocesses end to end into MLflow, 10-15 s: make e2e
def test_runs_from_any_directory_with_default_store(tmp_path):
    """The default store, made where the command runs; the training process itself imports
    neither mlflow (its writer process does) nor torch (tabular Q does not need it)."""
    proc = rl_lab_cli("runner.runs=2", "runner.episodes=10", "runner.progress=log",
                      "runner.callbacks=[{_target_: tests.probes.ImportProbe}]", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    assert "PROBE mlflow=False torch=False" in out
    assert "rl-lab: tabular_q on cartpole, 2 runs x 10 episodes" in out
    assert "mlflow ui --backend-store-uri sqlite:///outputs/mlflow.db" in out
    assert (tmp_path / "outputs" / "mlflow.db").is_file()
    runs = all_runs(f"sqlite:///{tmp_path / 'outputs' / 'mlflow.db'}")
    parents = [r for r in runs if "mlflow.parentRunId" not in r.data.tags]
    assert len(parents) == 1 and len(runs) == 3
    assert parents[0].info.run_id in out
    assert "episodes 20/20 (100%)" in out  # plain progress log lines off a terminal
    pngs = list((tmp_path / "outputs" / "runs").rglob("learning_curve.png"))
    assert len(pngs) == 1


def test_cfg_job_introspection_trains_nothing(tmp_path):
    proc = rl_lab_cli("--cfg", "job", "agent=tabular_q", "schedule.end=0.05", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "end: 0.05" in proc.stdout and "name: tabular_q" in proc.stdout
    assert not (tmp_path / "outputs" / "mlflow.db").exists()


@pytest.mark.parametrize(
    "override,expected",
    [
        ("runner.episodes=0", "runner.episodes=0 is out of range: allowed 1 <= value"),
        ("runner.runs=-1", "runner.runs=-1 is out of range"),
        ("schedule.end=1.5", "schedule.end=1.5 is out of range: allowed 0.0 <= value <= 1.0"),
        ("agent.bins=[0]", "agent.bins=[0] is out of range"),
        ("env.name=cartpol", "unknown env 'cartpol'; known envs: cartpole, dpoac, gym. Did you mean 'cartpole'?"),
        ("agent=tabular", "Could not find 'agent/tabular'"),
        ("agent.alhpa=0.1", "agent.alhpa"),
        # env=gym (space-separated overrides)
        ("env=gym", "env.id: env=gym needs a Gymnasium id, e.g. env=gym env.id=Acrobot-v1"),
        ("env=gym env.id=Acrobat-v1", "env.id='Acrobat-v1' is not a registered Gymnasium id; closest: Acrobot-v1"),
        ("env=gym env.id=LunarLander-v3",
         "env.id='LunarLander-v3' needs a package that is not installed: Box2D is not installed"),
        ("env=gym env.id=CartPole-v1 env.bins=[4]",
         "agent.bounds and env.bounds are null, and the observation space of CartPole-v1 is unbounded in "
         "dimensions 1, 3; set env.bounds"),
        ("env=gym env.id=Pendulum-v1 agent=dqn",
         "agent=dqn acts in Discrete action spaces, but env=gym (Pendulum-v1) has Box(-2.0, 2.0, (1,), float32); "
         "agents for Box actions: a2c, ppo, random, reinforce"),
        # a dead or misconfigured store, refused at start-up (one line, before training)
        # DEAD: a loopback port nothing listens on, chosen when the test runs (ids must match across xdist workers)
        ("tracking.uri=http://127.0.0.1:DEAD", "tracking.uri=http://127.0.0.1:DEAD: no MLflow server answers there"),
        ("tracking.uri=foo://bar", "tracking.uri='foo://bar': unknown scheme 'foo'"),
        # (psycopg is installed for the PostgreSQL tests, so a driver nobody installs stands in)
        ("tracking.uri=mysql://u:p@127.0.0.1:1/db",
         "tracking.uri: the mysql database driver is not installed (No module named 'MySQLdb'); pip install mysqlclient"),
        ("tracking.uri=postgresql+psycopg://u:p@127.0.0.1:DEAD/db",
         "tracking.uri: cannot connect to the postgresql database"),
        ("env=gym env.id=MountainCar-v0 +env.kwargs.gravity=0.1",
         "env.kwargs={'gravity': 0.1} do not fit env.id='MountainCar-v0'"),
        ("env=gym env.id=ALE/Pong-v5",
         "env.id='ALE/Pong-v5' needs ale-py, which is not installed (it registers the ALE/ ids): pip install ale-py"),
        ("agent=dqn agent.batch_size=100000 agent.buffer_size=10",
         "agent.batch_size: 100000 is larger than agent.buffer_size=10"),
        ("hydra.run.dir=/proc/nope", "rl-lab: error: hydra.run.dir=/proc/nope: it cannot be made"),
        ("runner.runs=10000000", "runner.runs=10000000: the experiment's arrays would take about"),
        ("runner.steps=100 runner.episodes=5", "give exactly one budget per run, runner.steps=N or runner.episodes=E"),
    ],
)
def test_bad_input_fails_at_start_with_named_key_and_no_run(tmp_path, override, expected):
    uri = f"sqlite:///{tmp_path / 'm.db'}"
    port = str(free_port())
    override, expected = override.replace("DEAD", port), expected.replace("DEAD", port)
    store = [] if override.startswith("tracking.uri") else [f"tracking.uri={uri}"]
    proc = rl_lab_cli(*override.split(), *store, cwd=tmp_path, timeout=120)
    assert proc.returncode != 0
    assert expected in proc.stderr, proc.stderr
    if override.startswith(("env=gym", "tracking.uri", "agent=dqn", "hydra.", "runner.")):
        assert proc.stderr.strip().count("\n") == 0, proc.stderr  # one line
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "m.db").exists() or all_runs(uri) == []


@pytest.mark.slow  # rl-lab subprocesses end to end into MLflow, 10-15 s: make e2e
def test_multirun_groups_jobs_by_sweep(tmp_path):
    uri = copied_store(tmp_path / "m.db")
    proc = rl_lab_cli("-m", "runner.seed=0,1", "runner.runs=1", "runner.episodes=5", f"tracking.uri={uri}", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    parents = [r for r in all_runs(uri) if "mlflow.parentRunId" not in r.data.tags]
    assert len(parents) == 2
    assert len({p.data.tags["rl_lab.sweep_dir"] for p in parents}) == 1
    assert {p.data.tags["rl_lab.job_num"] for p in parents} == {"0", "1"}
    assert {p.data.params["runner.seed"] for p in parents} == {"0", "1"}


def test_a_budget_typed_alone_replaces_the_composed_one_and_a_bounded_env_gets_a_default_grid(tmp_path):
    """`runner.steps=N` alone is a step budget (runner.episodes has a default); tabular Q on an env
    whose observation space is bounded, without bins, gets 10 per dimension, and the summary says so."""
    proc = rl_lab_cli("env=gym", "env.id=MountainCar-v0", "agent=tabular_q", "runner.runs=2", "runner.steps=300",
                      "runner.eval_episodes=0", "tracking.enabled=false", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "2 runs x 300 env steps" in proc.stdout
    assert "a grid of 10 bins per dimension (100 states)" in proc.stdout
    assert " 600 env steps (" in proc.stdout  # exactly the budget: 2 runs x 300
    # MountainCar-v0's episodes are cut at 200 steps: each run finished one, and the second was cut at 300
    import pandas as pd

    curves = pd.read_csv(next((tmp_path / "outputs" / "runs").rglob("curves.csv")))
    assert curves["run"].tolist() == [0, 1] and curves["env_steps"].tolist() == [200, 200]


def test_an_agent_that_does_not_say_gets_one_thread_and_dqn_every_core():
    from rl_lab.agents.dqn import DQN
    from rl_lab.agents.ppo import PPO
    from rl_lab.agents.tabular_q import TabularQ
    from rl_lab.cli import job_threads, limit_threads, thread_cap

    class PluginAgent:  # a plugin's agent that subclasses nothing of rl-lab's
        pass

    assert [thread_cap(c) for c in (PluginAgent, TabularQ, PPO, DQN)] == [1, 1, 1, None]
    import os
    saved = {v: os.environ.get(v) for v in ("OMP_NUM_THREADS", "RL_LAB_JOB_CORES")}
    try:
        assert limit_threads(None, thread_cap(PluginAgent)) == 1
        assert limit_threads(None, thread_cap(DQN)) == job_threads(None)  # the job's cores (its CPU affinity)
        assert limit_threads(2, thread_cap(PluginAgent)) == 2  # runner.threads wins
    finally:
        limit_threads(1)
        for var, value in saved.items():
            os.environ.pop(var) if value is None else os.environ.__setitem__(var, value)
