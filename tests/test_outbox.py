"""The outbox (rl_lab.outbox) against a real sqlite store, with an outage simulated in
front of it: writes wait and go out in order once the store answers, exactly once."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from mlflow.exceptions import MlflowException, RestException
from mlflow.protos import databricks_pb2 as codes
from mlflow.tracking import MlflowClient

from rl_lab.config import TrackingConfig
from rl_lab.outbox import PENDING_NAME, Outbox, is_permanent, read_pending, send_all, write_pending
from rl_lab.tracking import MlflowTracker


class Outage:
    """A real ``MlflowClient`` behind a switch: while ``down`` is set every call raises what
    MLflow raises for a dead server; ``lose_reply`` applies one call, then raises (a reply
    lost on the way back), as a connection dropped mid-request does."""

    def __init__(self, client):
        self.client, self.down, self.lose_reply, self.calls = client, threading.Event(), 0, 0

    def __getattr__(self, name):
        real = getattr(self.client, name)

        def call(*args, **kwargs):
            self.calls += 1
            if self.down.is_set():
                raise MlflowException("API request to http://127.0.0.1:1/api/2.0/mlflow/runs/log-batch failed with "
                                      "exception HTTPConnectionPool: Max retries exceeded (Connection refused)")
            out = real(*args, **kwargs)
            if self.lose_reply:
                self.lose_reply -= 1
                raise MlflowException("API request to http://127.0.0.1:1/api/2.0/mlflow/runs/log-batch failed with "
                                      "exception ReadTimeout")
            return out
        return call


@pytest.fixture
def store(sqlite_uri):
    client = MlflowClient(sqlite_uri)
    exp = client.create_experiment("outbox")
    return client, client.create_run(exp).info.run_id


def steps_of(client, run_id, key="x"):
    return sorted(m.step for m in client.get_metric_history(run_id, key))


def batch(start, n, key="x"):
    return ["metrics", None, [[key, float(i), 1000 + i, i] for i in range(start, start + n)]]


def test_writes_queued_during_an_outage_go_out_in_order_once_it_ends(store):
    client, run = store
    outage = Outage(client)
    box = Outbox(outage, uri="test")
    box.start()
    assert box.drain(10) is True  # empty: nothing to wait for
    outage.down.set()
    for k in range(5):
        op = batch(10 * k, 10)
        op[1] = run
        box.put(op)  # returns at once: the producer never waits on the store
    time.sleep(1.0)
    assert box.drain(0.5) is False and box.down_since is not None
    assert len(box.pending()) == 5 and box.pending_points() == 50
    assert steps_of(client, run) == []
    outage.down.clear()
    assert box.drain(30)
    assert steps_of(client, run) == list(range(50))
    assert box.down_since is None and box.outage_s > 0.5 and box.sent == 5
    assert box.close(1) == []


def test_a_write_applied_but_unacknowledged_is_sent_again_without_a_duplicate(store):
    client, run = store
    outage = Outage(client)
    outage.lose_reply = 1
    box = Outbox(outage, uri="test")
    op = batch(0, 7)
    op[1] = run
    box.put(op)
    assert box.close(30) == []
    assert outage.calls >= 2  # it was sent twice
    assert steps_of(client, run) == list(range(7))  # the store ignored the equal points


def test_a_refused_write_is_dropped_loudly_and_the_rest_goes_on(store, caplog):
    client, run = store
    box = Outbox(client, uri="test")
    bad = batch(0, 3)
    bad[1] = "no-such-run"
    good = batch(0, 3)
    good[1] = run
    box.put(bad)
    box.put(good)
    assert box.close(30) == []
    assert [op for op, _ in box.dropped] == [bad] and "not found" in box.dropped[0][1]
    assert "refused" in caplog.text
    assert steps_of(client, run) == [0, 1, 2]


def test_a_full_queue_makes_the_producer_wait_until_the_server_is_back(store):
    client, run = store
    outage = Outage(client)
    outage.down.set()
    box = Outbox(outage, uri="test", max_points=20)
    box.start()
    done = threading.Event()

    def produce():
        for k in range(4):
            op = batch(10 * k, 10)
            op[1] = run
            box.put(op)
        done.set()

    threading.Thread(target=produce, daemon=True).start()
    assert not done.wait(1.5)  # two batches fill the bound: the third waits
    assert box.pending_points() == 20
    outage.down.clear()
    assert done.wait(30)
    assert box.close(30) == [] and steps_of(client, run) == list(range(40))


def test_only_an_outage_is_retried():
    from sqlalchemy.exc import OperationalError

    def answered(code):  # what MLflow's REST client raises when the server answers an error
        return RestException({"error_code": code, "message": "..."})

    no_server = MlflowException("API request to http://h:5000/api/2.0/mlflow/runs/log-batch failed with exception "
                                "HTTPConnectionPool(host='h', port=5000): Max retries exceeded")
    db_down = MlflowException("(psycopg.OperationalError) connection refused")
    db_down.__cause__ = OperationalError("SELECT 1", {}, Exception("connection refused"))
    for outage in (no_server, answered("TEMPORARILY_UNAVAILABLE"), answered("INTERNAL_ERROR"),
                   answered("REQUEST_LIMIT_EXCEEDED"), ConnectionError("reset"), TimeoutError(), db_down,
                   MlflowException("(sqlite3.OperationalError) database is locked")):
        assert not is_permanent(outage), outage
    refused = (answered("RESOURCE_DOES_NOT_EXIST"), answered("INVALID_PARAMETER_VALUE"),
               MlflowException("Run 'x' not found", error_code=codes.RESOURCE_DOES_NOT_EXIST),
               # a direct-to-database job on an experiment whose artifacts only a server can take
               MlflowException("When an mlflow-artifacts URI was supplied, the tracking URI must be a valid http or "
                               "https URI, but it was currently set to postgresql://..."),
               FileNotFoundError("curves.csv"), ValueError("bad op"))
    for error in refused:
        assert is_permanent(error), error


def test_pending_file_round_trip_and_send_all(store, tmp_path):
    client, run = store
    ops = [batch(0, 4), ["tag", run, "k", "v"], ["terminated", run, "FINISHED", 5000]]
    ops[0][1] = run
    path = write_pending(tmp_path, "sqlite:///x.db", ops)
    assert path.name == PENDING_NAME and read_pending(path) == ("sqlite:///x.db", ops)
    assert send_all(client, ops, uri="test", timeout=30) == []
    got = client.get_run(run)
    assert got.data.tags["k"] == "v" and got.info.status == "FINISHED" and got.info.end_time == 5000
    assert steps_of(client, run) == [0, 1, 2, 3]


class Arrays:
    def __init__(self, runs, episodes):
        self.returns_RE = np.arange(runs * episodes, dtype=float).reshape(runs, episodes)
        self.lengths_RE = self.returns_RE.astype(np.int64) + 1
        self.epsilon_RE = np.ones((runs, episodes))
        self.env_steps_RE = np.cumsum(self.lengths_RE, axis=1)
        self.episodes_R = np.full(runs, episodes)


def test_tracker_left_without_a_server_writes_the_rest_for_rl_lab_sync(tmp_path, sqlite_uri, capsys):
    """The end of an experiment whose store stays away: statuses and points in
    tracking_pending.json, and `rl-lab-sync` completes the runs from it."""
    import pandas as pd

    from rl_lab import sync

    config = TrackingConfig(uri=sqlite_uri, artifact_location=str(tmp_path / "art"), drain_timeout_s=0.5)
    tracker = MlflowTracker(config, log_every=2)
    arrays = Arrays(2, 6)
    tracker.start(params={"a": 1}, tags={}, run_name="t", seeds=[0, 1], result_arrays=arrays, output_dir=tmp_path)
    tracker.log_episodes(np.array([0, 1, 0, 1]), np.array([0, 0, 1, 1]))  # flushed: 4 >= 2 x 2
    assert tracker.outbox.drain(30)
    outage = Outage(tracker.writer)
    outage.down.set()
    tracker.outbox.client = outage  # the store goes away
    tracker.log_episodes(np.repeat([0, 1], 4), np.tile(np.arange(2, 6), 2))
    curve = pd.DataFrame({"episode": range(6), **{c: 1.0 for c in
                          ("return_mean", "return_std", "return_ci_low", "return_ci_high", "return_iqm")}})
    by_step = curve.rename(columns={"episode": "env_step"})
    (tmp_path / "curves.csv").write_text("x\n1\n")
    tracker.finish(curve=curve, curve_by_step=by_step, summary={"final_return_mean": 3.0},
                   child_summaries=[{"final_return": 1.0}, {"final_return": 2.0}],
                   artifacts=[tmp_path / "curves.csv"], output_dir=tmp_path)
    assert tracker.pending_path == tmp_path / PENDING_NAME
    client = MlflowClient(sqlite_uri)
    assert client.get_run(tracker.parent_run_id).info.status == "RUNNING"
    assert steps_of(client, tracker.run_ids[0], "episode_return") == [0, 1]

    assert sync.main([str(tmp_path)]) == 0
    assert "3 run(s) FINISHED" in capsys.readouterr().out
    assert not tracker.pending_path.exists()
    for k, run_id in enumerate(tracker.run_ids):
        run = client.get_run(run_id)
        assert run.info.status == "FINISHED" and run.data.metrics["final_return"] == 1.0 + k
        for name in ("episode_return", "episode_length", "epsilon", "episode_env_steps"):
            assert steps_of(client, run_id, name) == list(range(6))
    parent = client.get_run(tracker.parent_run_id)
    assert parent.info.status == "FINISHED" and parent.data.metrics["final_return_mean"] == 3.0
    assert [a.path for a in client.list_artifacts(tracker.parent_run_id)] == ["curves.csv"]
    assert sync.main([str(tmp_path)]) == 0 and "nothing to send" in capsys.readouterr().out


def test_without_a_thread_each_write_goes_at_once_and_an_outage_keeps_it_queued(store):
    """No sender thread (rl-lab-sync, a resume's held-back writes): each put sends at once; a
    failed write stays queued and goes with the next one, in order."""
    client, run = store
    outage = Outage(client)
    box = Outbox(outage, uri="test", background=False)
    first = batch(0, 3)
    first[1] = run
    box.put(first)
    assert steps_of(client, run) == [0, 1, 2] and box._thread is None  # sent by put() itself
    outage.down.set()
    second, third = batch(3, 3), batch(6, 3)
    second[1] = third[1] = run
    box.put(second)
    assert box.pending() == [second]
    outage.down.clear()
    box.put(third)
    assert steps_of(client, run) == list(range(9)) and box.pending() == []
    assert box.close(1) == []
