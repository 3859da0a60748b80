"""The MLflow writer process (rl_lab.mlflow_writer) and the training process's side of it: real
stores, real processes, real signals."""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest
from mlflow.tracking import MlflowClient

from rl_lab.config import TrackingConfig
from rl_lab.mlflow_store import unfinished_output_dirs
from rl_lab.mlflow_writer import Session
from rl_lab.outbox import StoreOutage
from rl_lab.tracking import MlflowTracker
from tests.conftest import copied_store


def test_the_direct_sqlite_lookup_answers_as_mlflow_does(tmp_path):
    """The resume lookup reads a local store with sqlite3; on a store holding every kind of run
    (finished, unfinished, children, another config, another experiment, deleted) it gives
    MLflow's own answer."""
    uri = f"sqlite:///{tmp_path / 'm.db'}"
    client = MlflowClient(uri)
    exp, other = client.create_experiment("rl-lab"), client.create_experiment("elsewhere")
    for k, (experiment, identity, status, deleted) in enumerate([
            (exp, "abc", "RUNNING", False), (exp, "abc", "FINISHED", False), (exp, "abc", "KILLED", False),
            (exp, "abc", "FAILED", True), (exp, "xyz", "RUNNING", False), (other, "abc", "RUNNING", False)]):
        tags = {"rl_lab.config_hash": identity, "rl_lab.output_dir": f"/out/{k}"}
        parent = client.create_run(experiment, tags=tags, start_time=1000 + k).info.run_id
        client.create_run(experiment, tags={**tags, "mlflow.parentRunId": parent}, start_time=1000 + k)
        client.set_terminated(parent, status)
        if deleted:
            client.delete_run(parent)
    tracker = MlflowTracker(TrackingConfig(uri=uri), log_every=10)
    try:
        mine = tracker.unfinished_output_dirs("abc")
        assert mine == unfinished_output_dirs(client, "rl-lab", "abc") == ["/out/2", "/out/0"]  # newest first
        assert tracker.unfinished_output_dirs("nothing") == []
        run = client.search_runs([exp], max_results=1)[0].info.run_id
        assert tracker.output_dir_of(run) == client.get_run(run).data.tags["rl_lab.output_dir"]
        assert tracker.output_dir_of("no-such-run") is None
    finally:
        tracker.close()


def test_a_new_store_has_nothing_to_resume_and_is_created_by_the_writer(tmp_path):
    uri = f"sqlite:///{tmp_path / 'new' / 'm.db'}"
    tracker = MlflowTracker(TrackingConfig(uri=uri, artifact_location=str(tmp_path / "art")), log_every=10)
    assert tracker.unfinished_output_dirs("abc") == []  # answered without waiting for the store
    tracker.start(params={"a": 1}, tags={"t": "v"}, run_name="new", seeds=[7, 8], result_arrays=None)
    assert len(tracker.run_ids) == 2  # waits for the writer
    tracker.close()
    run = MlflowClient(uri).get_run(tracker.parent_run_id)
    assert run.data.params == {"a": "1"} and run.data.tags["t"] == "v"


def test_the_writer_ignores_ctrl_c_and_ends_with_its_socket(tmp_path):
    """Ctrl-C reaches a terminal's whole process group; the writer must outlive it, to send the
    KILLED statuses, and end when the training process closes its end (or dies)."""
    config = TrackingConfig(uri=copied_store(tmp_path / "m.db"), artifact_location=str(tmp_path / "art"))
    session = Session(config.uri)
    writer = session.writer
    ids = session.call("create_runs", config, {"run_name": "w", "tags": {}, "params": {}, "seeds": [0]}, timeout=120)
    os.kill(writer.proc.pid, signal.SIGINT)
    os.kill(writer.proc.pid, signal.SIGTERM)
    time.sleep(0.5)
    session.send_op(["tag", 0, "still", "here"])  # a reference to child 0, resolved by the writer
    assert MlflowClient(config.uri).get_run(ids["children"][0]).data.tags["still"] == "here"
    session.close()
    writer.close()
    assert writer.proc.wait(30) == 0  # it ends by itself once the socket is closed
    with pytest.raises(StoreOutage, match="exited"):
        writer.submit("output_dir_of", 1, "x").result(10)


def test_one_writer_serves_the_experiments_of_a_process_one_after_another(tmp_path):
    """Sessions on two stores, one after the other, get the same writer (mlflow imported once),
    each with its own runs; a writer still busy when its session ends is not lent again."""
    first = Session(copied_store(tmp_path / "a.db"))
    config_a = TrackingConfig(uri=f"sqlite:///{tmp_path / 'a.db'}", artifact_location=str(tmp_path / "art"))
    a = first.call("create_runs", config_a, {"run_name": "a", "tags": {}, "params": {}, "seeds": [0, 1]}, timeout=120)
    writer = first.writer
    first.close()
    second = Session(copied_store(tmp_path / "b.db"))
    assert second.writer is writer
    config_b = TrackingConfig(uri=f"sqlite:///{tmp_path / 'b.db'}", artifact_location=str(tmp_path / "art"))
    b = second.call("create_runs", config_b, {"run_name": "b", "tags": {}, "params": {}, "seeds": [5]}, timeout=120)
    second.send_op(["tag", 0, "which", "b"])  # child 0 of this session: b's, not a's
    assert MlflowClient(config_b.uri).get_run(b["children"][0]).data.tags["which"] == "b"
    assert "which" not in MlflowClient(config_a.uri).get_run(a["children"][0]).data.tags
    second.close()
    # a server that takes the connection and never answers: the session's open hangs (5 s), and
    # the writer is still busy when the session ends
    import socket

    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen()
        hanging = Session(f"http://127.0.0.1:{server.getsockname()[1]}")
        assert hanging.writer is writer
        hanging.close()
        third = Session(f"sqlite:///{tmp_path / 'a.db'}")
        try:
            assert third.writer is not writer  # the busy one was closed, not lent
        finally:
            third.close()


def test_a_write_the_store_refuses_comes_back_refused_and_the_rest_goes_on(tmp_path):
    from rl_lab.outbox import WriteRefused

    session = Session(copied_store(tmp_path / "m.db"))
    try:
        with pytest.raises(WriteRefused, match="never created"):  # a reference before any runs exist
            session.send_op(["tag", 0, "k", "v"])
        with pytest.raises(WriteRefused):
            session.send_op(["metrics", "no-such-run", [["x", 1.0, 0, 0]]])
        assert session.call("output_dir_of", "no-such-run") is None
    finally:
        session.close()


def test_episodes_flushed_mid_training_are_in_mlflow_before_the_end(tmp_path):
    """The writer sends while training goes on: points flushed early are in the store before
    finish (the outbox does not wait for the end)."""
    uri = f"sqlite:///{tmp_path / 'm.db'}"
    tracker = MlflowTracker(TrackingConfig(uri=uri, artifact_location=str(tmp_path / "art")), log_every=1)

    class Arrays:
        returns_RE = np.arange(6.0).reshape(2, 3)
        lengths_RE = np.ones((2, 3), dtype=np.int64)
        epsilon_RE = np.zeros((2, 3))
        env_steps_RE = np.cumsum(lengths_RE, axis=1)

    tracker.start(params={}, tags={}, run_name="f", seeds=[0, 1], result_arrays=Arrays)
    tracker.log_episodes(np.array([0, 1]), np.array([0, 0]))  # 2 >= log_every x 2 runs: flushed
    assert tracker.outbox.drain(60)
    client = MlflowClient(uri)
    assert [m.value for m in client.get_metric_history(tracker.run_ids[1], "episode_return")] == [3.0]
    tracker.close()
