"""A tracking server that goes away mid-experiment: training goes on, nothing is lost.

Every test runs the real ``rl-lab`` command against a real ``mlflow server`` on
loopback and SIGKILLs the server (its whole process group) mid-run:

- back while the experiment runs or waits at its end: everything arrives, once;
- still away at the end: the experiment finishes on disk, ``rl-lab-sync`` sends the rest;
- the experiment itself SIGKILLed during the outage: the same command again resumes it
  and the runs end complete.

Each takes a minute or two (two server starts, a real experiment), so they run in
``make e2e``; ``tests/test_outbox.py`` checks the same machinery in-process. The last
test is the issue's figure set-up (4 runs, the server away for 150 s);
``benchmarks/bench_tracking_outage.py`` prints the training loop's wall time beside an
undisturbed run's.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

from rl_lab import checkpoint as ckpt
from rl_lab.outbox import PENDING_NAME
from rl_lab.mlflow_store import EPISODE_METRICS
from tests.servers import MlflowServer

TINY = ("env.max_episode_steps=60", "runner.eval_episodes=5", "runner.progress=none", "runner.log_every=5")


def start_rl_lab(cwd: Path, *args: str) -> subprocess.Popen:
    exe = Path(sys.executable).with_name("rl-lab")
    return subprocess.Popen([str(exe), *args], cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "HYDRA_FULL_ERROR": "0"})


def wait_for_first_points(uri: str, proc: subprocess.Popen, timeout: float = 120, run_name: str = "") -> None:
    """Until a child run (of parent ``run_name``, if given) holds an episode: training has begun
    and the sender works."""
    client, deadline = MlflowClient(uri), time.time() + timeout
    while time.time() < deadline:
        assert proc.poll() is None, proc.communicate()
        exp = client.get_experiment_by_name("rl-lab")
        if exp is not None:
            for run in client.search_runs([exp.experiment_id]):
                if ("mlflow.parentRunId" in run.data.tags and run.info.run_name.startswith(run_name)
                        and client.get_metric_history(run.info.run_id, "episode_return")):
                    return
        time.sleep(0.2)
    raise AssertionError("no episode reached MLflow")


def assert_everything_once(uri: str, runs: int, episodes: int):
    """One parent, ``runs`` children, all FINISHED; every episode metric at steps 0..E-1 exactly once."""
    client = MlflowClient(uri)
    exp = client.get_experiment_by_name("rl-lab")
    found = client.search_runs([exp.experiment_id], max_results=1000)
    parents = [r for r in found if "mlflow.parentRunId" not in r.data.tags]
    children = [r for r in found if "mlflow.parentRunId" in r.data.tags]
    assert len(parents) == 1 and len(children) == runs
    assert {r.info.status for r in parents + children} == {"FINISHED"}
    for child in children:
        for name in EPISODE_METRICS:
            steps = [m.step for m in client.get_metric_history(child.info.run_id, name)]
            assert sorted(steps) == list(range(episodes)), (child.info.run_name, name, len(steps))
    parent = parents[0]
    assert len(client.get_metric_history(parent.info.run_id, "return_mean")) == episodes
    assert "final_return_mean" in parent.data.metrics
    assert {a.path for a in client.list_artifacts(parent.info.run_id)} >= {"curves.csv", "learning_curve.png"}
    return parent


def finish(proc: subprocess.Popen, timeout: float = 300) -> tuple[str, str]:
    out, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, out[-2000:] + err[-3000:]
    return out, err


@pytest.mark.e2e
def test_server_killed_mid_run_and_restarted_loses_nothing(tmp_path):
    with MlflowServer(tmp_path / "server") as server:
        proc = start_rl_lab(tmp_path, *TINY, "runner.runs=2", "runner.episodes=800", f"tracking.uri={server.url}")
        wait_for_first_points(server.url, proc)
        server.kill()
        time.sleep(8)  # training goes on (or waits at its end for the server, up to drain_timeout_s)
        server.start()
        out, err = finish(proc)
        logs = out + err
        assert "is unreachable" in logs and "is back after" in logs
        assert "NOT ALL IN MLFLOW" not in out
        assert not list(tmp_path.rglob(PENDING_NAME))
        assert_everything_once(server.url, 2, 800)


@pytest.mark.e2e
def test_server_still_down_at_the_end_then_rl_lab_sync_sends_the_rest(tmp_path):
    server = MlflowServer(tmp_path / "server").start()
    try:
        proc = start_rl_lab(tmp_path, *TINY, "runner.runs=2", "runner.episodes=400", f"tracking.uri={server.url}",
                            "tracking.drain_timeout_s=2")
        wait_for_first_points(server.url, proc)
        server.kill()
        out, _ = finish(proc)
        # finished on disk, and says what is left and how to send it
        assert "NOT ALL IN MLFLOW" in out and "rl-lab-sync" in out
        (pending,) = tmp_path.rglob(PENDING_NAME)
        assert (pending.parent / "curves.csv").exists()
        sync = Path(sys.executable).with_name("rl-lab-sync")
        refused = subprocess.run([str(sync), str(tmp_path / "outputs")], capture_output=True, text=True, timeout=60)
        assert refused.returncode == 1 and "no MLflow server answers" in refused.stderr  # still down: kept
        assert pending.exists()
        server.start()
        done = subprocess.run([str(sync), str(tmp_path / "outputs")], capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, done.stderr
        assert "3 run(s) FINISHED" in done.stdout
        assert not pending.exists()
        assert_everything_once(server.url, 2, 400)
        again = subprocess.run([str(sync), str(tmp_path / "outputs")], capture_output=True, text=True, timeout=60)
        assert again.returncode == 0 and "nothing to send" in again.stdout
    finally:
        server.stop()


@pytest.mark.e2e
def test_sigkill_during_an_outage_then_the_same_command_ends_complete(tmp_path):
    with MlflowServer(tmp_path / "server") as server:
        args = (*TINY, "runner.runs=2", "runner.episodes=1500", "runner.checkpoint_every=20", f"tracking.uri={server.url}")
        proc = start_rl_lab(tmp_path, *args)
        wait_for_first_points(server.url, proc)
        server.kill()
        killed_at = time.time()
        # a checkpoint written during the outage holds the writes the server has not had
        deadline = time.time() + 120
        while True:
            assert proc.poll() is None, "the experiment ended before a checkpoint during the outage"
            files = list(tmp_path.rglob(ckpt.NAME))
            if files and files[0].stat().st_mtime > killed_at + 1:
                payload = ckpt.load_file(files[0])
                if payload["tracking_pending"]:
                    break
            assert time.time() < deadline, "no checkpoint during the outage"
            time.sleep(0.2)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        server.start()
        out, _ = finish(start_rl_lab(tmp_path, *args))  # runner.resume=auto finds it
        parent = assert_everything_once(server.url, 2, 1500)
        assert "rl_lab.resumed" in parent.data.tags


@pytest.mark.e2e
def test_issue_outage_figure_server_away_150_s_of_a_4_run_experiment(tmp_path):
    """The issue's set-up: killed 10 s into a 4-run tabular experiment, back 150 s later."""
    with MlflowServer(tmp_path / "server") as server:
        proc = start_rl_lab(tmp_path, "runner.runs=4", "runner.episodes=1000", "runner.progress=none",
                            "runner.eval_episodes=20", f"tracking.uri={server.url}", "tracking.drain_timeout_s=600")
        wait_for_first_points(server.url, proc)
        time.sleep(10)
        server.kill()
        time.sleep(150)
        server.start()
        out, _ = finish(proc, timeout=900)
        parent = assert_everything_once(server.url, 4, 1000)
        print(f"training loop {parent.data.metrics['wall_time_s']:.1f} s with the server away for 150 s")
