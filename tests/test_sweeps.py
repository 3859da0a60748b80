"""Sweeps: parallel Hydra launchers on one store, a live tracking server, and rl-lab-compare."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from mlflow.tracking import MlflowClient

from rl_lab.compare import CompareError, compare, parse_args
from tests.conftest import copied_store, rl_lab_cli
from tests.servers import MlflowServer

E = 12


def parents_and_children(uri):
    client = MlflowClient(uri)
    exp = client.get_experiment_by_name("rl-lab")
    runs = client.search_runs([exp.experiment_id], max_results=1000)
    parents = [r for r in runs if "mlflow.parentRunId" not in r.data.tags and "rl_lab.mode" not in r.data.tags]
    children = [r for r in runs if "mlflow.parentRunId" in r.data.tags]
    return client, parents, children


def assert_complete(client, parents, children, runs_per_job, episodes):
    assert len(children) == runs_per_job * len(parents)
    for run in parents + children:
        assert run.info.status == "FINISHED"
    for child in children:
        for name in ("episode_return", "episode_length", "epsilon"):
            steps = sorted(m.step for m in client.get_metric_history(child.info.run_id, name))
            assert steps == list(range(episodes)), (child.info.run_id, name)


@pytest.fixture(scope="module")
def joblib_sweep(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sweep")
    uri = copied_store(tmp / "m.db")
    proc = rl_lab_cli("-m", "hydra/launcher=joblib", "hydra.launcher.n_jobs=2", "schedule.end=0.05,0.5",
                      "runner.runs=2", f"runner.episodes={E}", "runner.eval_episodes=2", f"tracking.uri={uri}",
                      "runner.progress=none", cwd=tmp)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    return tmp, uri


@pytest.mark.slow  # multirun sweeps through real launchers: make e2e
def test_joblib_two_jobs_share_a_sweep_tag_and_complete(joblib_sweep):
    tmp, uri = joblib_sweep
    client, parents, children = parents_and_children(uri)
    assert len(parents) == 2
    assert len({p.data.tags["rl_lab.sweep_dir"] for p in parents}) == 1
    assert {p.data.params["schedule.end"] for p in parents} == {"0.05", "0.5"}
    assert {p.data.tags["rl_lab.overrides"].split()[0] for p in parents} == {"schedule.end=0.05", "schedule.end=0.5"}
    cores = len(os.sched_getaffinity(0))
    assert {p.data.tags["rl_lab.threads"] for p in parents} == {str(max(1, cores // 2))}  # no oversubscription
    assert_complete(client, parents, children, 2, E)


@pytest.mark.slow  # multirun sweeps through real launchers: make e2e
def test_four_concurrent_writers_lose_nothing(tmp_path):
    """4 real processes log to one fresh sqlite store at once (flush every episode)."""
    uri = f"sqlite:///{tmp_path / 'shared.db'}"
    exe = Path(sys.executable).with_name("rl-lab")
    procs = [
        subprocess.Popen([str(exe), f"runner.seed={10 * k}", "runner.runs=2", "runner.episodes=25", "runner.log_every=1",
                          "runner.eval_episodes=0", "runner.progress=none", f"tracking.uri={uri}"],
                         cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for k in range(4)
    ]
    for p in procs:
        out, err = p.communicate(timeout=300)
        assert p.returncode == 0, err[-3000:]
    client, parents, children = parents_and_children(uri)
    assert len(parents) == 4
    assert_complete(client, parents, children, 2, 25)
    total = sum(len(client.get_metric_history(c.info.run_id, "episode_return")) for c in children)
    assert total == 4 * 2 * 25


@pytest.mark.slow  # multirun sweeps through real launchers: make e2e
def test_submitit_local_runs_jobs_as_separate_processes(tmp_path):
    uri = f"sqlite:///{tmp_path / 'm.db'}"
    proc = rl_lab_cli("-m", "hydra/launcher=submitit_local", "runner.seed=0,5", "runner.runs=1", "runner.episodes=5",
                      "runner.eval_episodes=0", f"tracking.uri={uri}", "runner.progress=none", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    client, parents, children = parents_and_children(uri)
    assert len(parents) == 2
    assert_complete(client, parents, children, 1, 5)
    # submitit writes one log per job process
    logs = list((tmp_path / "outputs" / "multirun").rglob("*_log.out"))
    assert len(logs) >= 2


@pytest.mark.slow  # multirun sweeps through real launchers: make e2e
def test_live_tracking_server_on_loopback(tmp_path):
    with MlflowServer(tmp_path / "server") as server:
        uri = server.url
        proc = rl_lab_cli("runner.runs=2", f"runner.episodes={E}", "runner.eval_episodes=0", f"tracking.uri={uri}",
                          "runner.progress=none", cwd=tmp_path)
        assert proc.returncode == 0, proc.stderr[-3000:]
        client, parents, children = parents_and_children(uri)
        experiment_id = parents[0].info.experiment_id
        # the link opens the training runs table, and the experiment says it is one (not GenAI)
        assert f"runs table: {uri}/#/experiments/{experiment_id}/runs?workflowType=machine_learning" in proc.stdout
        assert "View run" not in proc.stdout  # MLflow's own per-run links are suppressed
        assert client.get_experiment(experiment_id).tags["mlflow.experimentKind"] == "custom_model_development"
        assert {r.data.tags["mlflow.source.name"] for r in parents + children} == {"rl-lab"}
        assert len(parents) == 1
        assert_complete(client, parents, children, 2, E)
        assert parents[0].data.metrics["final_return_mean"] > 0
        # no artifact_location: the server's own store keeps the artifacts, proxied
        assert client.get_experiment(experiment_id).artifact_location.startswith("mlflow-artifacts:")
        assert {a.path for a in client.list_artifacts(parents[0].info.run_id)} >= {"curves.csv", "learning_curve.png"}
        assert list((tmp_path / "server" / "artifacts").rglob("curves.csv"))


@pytest.mark.slow  # multirun sweeps through real launchers: make e2e
def test_compare_overlays_one_curve_per_job_and_matches_mlflow(joblib_sweep, tmp_path):
    tmp, uri = joblib_sweep
    sweep_dir = next((tmp / "outputs" / "multirun").glob("*/*"))
    res = compare(parse_args([f"sweep={sweep_dir}", f"tracking_uri={uri}", f"out={tmp_path}"]))
    client, parents, _ = parents_and_children(uri)
    table = res["table"]
    assert len(res["curves"]) == 2 and len(table) == 2
    assert set(table["label"]) == {"schedule.end=0.05", "schedule.end=0.5"}
    by_id = {p.info.run_id: p for p in parents}
    for _, row in table.iterrows():
        metrics = by_id[row["run_ids"]].data.metrics
        for col in ("final_return_mean", "final_return_ci_low", "final_return_ci_high", "return_auc", "eval_return_mean"):
            assert row[col] == pytest.approx(metrics[col])
        label, curve = next(c for c in res["curves"] if c[0] == row["label"])
        hist = sorted(client.get_metric_history(row["run_ids"], "return_mean"), key=lambda m: m.step)
        np.testing.assert_allclose(curve["mean"].to_numpy(), [m.value for m in hist])
    assert list(table["final_return_mean"]) == sorted(table["final_return_mean"], reverse=True)
    assert res["plot"].stat().st_size > 10_000 and "| label" in res["markdown"].read_text()
    logged = client.get_run(res["run_id"])
    assert logged.data.tags["rl_lab.mode"] == "compare"
    assert {a.path for a in client.list_artifacts(res["run_id"])} == {"compare.png", "compare.csv", "compare.md",
                                                                       "compare_iqm.png", "compare_profile.png",
                                                                       "compare_improvement.csv"}


@pytest.mark.slow  # multirun sweeps through real launchers: make e2e
def test_compare_group_by_pools_runs(tmp_path):
    uri = f"sqlite:///{tmp_path / 'm.db'}"
    proc = rl_lab_cli("-m", "runner.seed=0,2", "runner.runs=2", "runner.episodes=6", "runner.eval_episodes=0",
                      f"tracking.uri={uri}", "runner.progress=none", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    sweep_dir = next((tmp_path / "outputs" / "multirun").glob("*/*"))
    res = compare(parse_args([f"sweep={sweep_dir}", f"tracking_uri={uri}", "group_by=runner.seed",
                              f"out={tmp_path / 'cmp'}", "log=false"]))
    table = res["table"]
    assert len(table) == 1 and table["runs"].item() == 4 and table["jobs"].item() == 2
    # pooled seeds 0,1 and 2,3 == the 4 runs' curves.csv returns
    import pandas as pd

    pooled = pd.concat(pd.read_csv(p) for p in sweep_dir.rglob("curves.csv"))
    assert table["return_auc"].item() == pytest.approx(pooled["return"].mean())


@pytest.mark.parametrize("argv,match", [
    ([], "exactly one of"),
    (["sweep=a", "runs=b"], "exactly one of"),
    (["sweeep=x"], "expected key=value with key one of"),
])
def test_compare_bad_arguments(argv, match):
    with pytest.raises(CompareError, match=match):
        parse_args(argv)


def test_compare_unknown_sweep_is_a_clear_error(tmp_path, sqlite_uri):
    proc = subprocess.run([str(Path(sys.executable).with_name("rl-lab-compare")), "sweep=/no/such/sweep",
                           f"tracking_uri={sqlite_uri}"], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "rl-lab-compare: error:" in proc.stderr
