"""A team server: ``mlflow server`` on a real PostgreSQL store, many jobs logging to it at
once, rl-lab straight to the database, and refused credentials or ports (issue 16).

Needs Debian's PostgreSQL server binaries (apt-get install -y postgresql): without them the
tests fail and say so (tests/postgres.py), they do not skip."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.conftest import rl_lab_cli
from tests.postgres import PostgresCluster
from tests.servers import MlflowServer, free_port
from tests.test_sweeps import assert_complete, parents_and_children

pytestmark = pytest.mark.e2e

JOBS, RUNS, EPISODES = 8, 3, 30
TINY = [f"runner.runs={RUNS}", f"runner.episodes={EPISODES}", "runner.log_every=5", "runner.eval_episodes=0",
        "runner.progress=none"]
CHILD_METRICS = ("episode_return", "episode_length", "epsilon", "episode_env_steps")


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    with PostgresCluster(tmp_path_factory.mktemp("pg")) as pg:
        yield pg


def assert_every_episode(client, parents, children):
    assert_complete(client, parents, children, RUNS, EPISODES)
    for parent in parents:
        mine = [c for c in children if c.data.tags["mlflow.parentRunId"] == parent.info.run_id]
        assert len(mine) == RUNS, parent.data.tags.get("mlflow.runName")
        steps = sorted(m.step for m in client.get_metric_history(parent.info.run_id, "return_mean"))
        assert steps == list(range(EPISODES)), parent.info.run_id
        for child in mine:
            for name in CHILD_METRICS:
                steps = sorted(m.step for m in client.get_metric_history(child.info.run_id, name))
                assert steps == list(range(EPISODES)), (child.info.run_id, name)


def assert_refused_in_one_line(uri: str, cwd: Path, expect: str) -> str:
    """The command says it in one line, with no traceback, the same line check_uri raises.
    Both times are printed (tests do not assert on time; benchmarks/bench_bad_uris.py tables them)."""
    from rl_lab.config import ConfigError
    from rl_lab.mlflow_store import check_uri

    start = time.perf_counter()
    with pytest.raises(ConfigError) as refused:
        check_uri(uri)
    check_s = time.perf_counter() - start

    start = time.perf_counter()
    proc = rl_lab_cli(*TINY, f"tracking.uri={uri}", cwd=cwd, timeout=60)
    took = time.perf_counter() - start
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode != 0, proc.stdout[-2000:]
    assert len(lines) == 1 and lines[0].startswith("rl-lab: error: tracking.uri"), proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr + proc.stdout
    assert expect in lines[0], lines[0]
    assert lines[0] == f"rl-lab: error: {refused.value}"
    print(f"\nrefused in {check_s:.2f} s (rl-lab exited after {took:.1f} s): {lines[0]}")
    return lines[0]


def test_wrong_password_is_refused_in_one_line(cluster, tmp_path):
    line = assert_refused_in_one_line(cluster.uri_for(cluster.dbname, password="WRONG"), tmp_path,
                                      "password authentication failed")
    assert cluster.password not in line


def test_no_postgres_on_the_port_is_refused_in_one_line(tmp_path):
    uri = f"postgresql+psycopg://rl_lab:pw@127.0.0.1:{free_port()}/rl_lab"
    assert_refused_in_one_line(uri, tmp_path, "Connection refused")


def test_a_server_guarding_its_host_names_is_not_reported_as_bad_credentials(tmp_path):
    """mlflow server answers 403 "Invalid Host header" to a host name outside --allowed-hosts."""
    with MlflowServer(tmp_path / "server", extra_args=("--allowed-hosts", "mlflow.lab:5000")) as server:
        line = assert_refused_in_one_line(server.url, tmp_path, "HTTP 403 Invalid Host header")
    assert f"--allowed-hosts 127.0.0.1:{server.port}" in line and "credentials" not in line


def test_a_server_asking_for_credentials_refuses_wrong_ones_and_takes_right_ones(tmp_path, monkeypatch):
    """MLflow's basic-auth app: the start-up check sends the credentials MLflow's client would."""
    password = "rl-lab-Admin-pass-1234"
    with MlflowServer(tmp_path / "server", extra_args=("--app-name", "basic-auth"),
                      env={"MLFLOW_AUTH_ADMIN_PASSWORD": password,
                                           "MLFLOW_FLASK_SERVER_SECRET_KEY": "rl-lab-test-secret"}) as server:
        monkeypatch.setenv("MLFLOW_TRACKING_USERNAME", "admin")
        monkeypatch.setenv("MLFLOW_TRACKING_PASSWORD", "wrong")
        line = assert_refused_in_one_line(server.url, tmp_path, "the server refused the credentials (HTTP 401)")
        assert "MLFLOW_TRACKING_PASSWORD" in line
        monkeypatch.setenv("MLFLOW_TRACKING_PASSWORD", password)
        proc = rl_lab_cli(*TINY, f"tracking.uri={server.url}", cwd=tmp_path, timeout=300)
        assert proc.returncode == 0, proc.stderr[-3000:]
        _, parents, children = parents_and_children(server.url)
        assert len(parents) == 1 and {r.info.status for r in parents + children} == {"FINISHED"}


def test_eight_concurrent_jobs_on_mlflow_server_over_postgres(cluster, tmp_path):
    t0 = time.perf_counter()
    with MlflowServer(tmp_path / "server", backend_uri=cluster.uri) as server:
        print(f"\nmlflow server on a fresh PostgreSQL database: healthy after {time.perf_counter() - t0:.1f} s")
        exe = Path(sys.executable).with_name("rl-lab")
        start = time.perf_counter()
        procs = [subprocess.Popen([str(exe), f"runner.seed={100 * k}", *TINY, f"tracking.uri={server.url}",
                                   f"tracking.run_name=job-{k}"],
                                  cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
                 for k in range(JOBS)]
        results = [p.communicate(timeout=300) for p in procs]
        wall = time.perf_counter() - start
        print(f"{JOBS} concurrent rl-lab jobs ({RUNS} runs x {EPISODES} episodes each) on mlflow server "
              f"over PostgreSQL: {wall:.1f} s wall")
        for k, (p, (out, err)) in enumerate(zip(procs, results)):
            assert p.returncode == 0, f"job-{k} exited {p.returncode}:\n{err[-3000:]}"
            assert "NOT ALL IN MLFLOW" not in out, f"job-{k}:\n{out[-2000:]}"

        t1 = time.perf_counter()
        client, parents, children = parents_and_children(server.url)
        assert len(parents) == JOBS
        everything = client.search_runs([parents[0].info.experiment_id], max_results=1000)
        assert len(everything) == JOBS * (1 + RUNS)
        assert sorted(p.data.tags["mlflow.runName"] for p in parents) == [f"job-{k}" for k in range(JOBS)]
        assert_every_episode(client, parents, children)
        # the runs are in PostgreSQL, not in a file next to the server
        assert not list((tmp_path / "server").glob("*.db"))
        print(f"checked {len(everything)} runs and their metric histories in {time.perf_counter() - t1:.1f} s")


def test_rl_lab_straight_to_postgres(cluster, tmp_path):
    uri = cluster.database("direct")
    proc = rl_lab_cli(*TINY, f"tracking.uri={uri}", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    client, parents, children = parents_and_children(uri)
    assert len(parents) == 1
    assert_every_episode(client, parents, children)
    assert "NOT ALL IN MLFLOW" not in proc.stdout, proc.stdout[-2000:]
    assert not list(tmp_path.rglob("*.db"))  # no sqlite store on the side
