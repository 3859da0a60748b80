"""MLflow tracking: one parent run per experiment, one child run per seed.

Parent: the resolved config flattened into params (``agent.alpha``), tags for
env, agent, schedule, git commit and the Hydra override string; per-episode
aggregates (``return_mean``, ``return_std``, ``return_ci_low``,
``return_ci_high``, ``return_iqm``), summary metrics, and artifacts
(``curves.csv``, ``learning_curve.png``, ``config.yaml``).
Child k: ``episode_return``, ``episode_length``, ``epsilon`` and ``episode_env_steps`` (the run's
transitions when the episode ended) at step = episode; the parent also logs its curve on an
env-step grid (``return_mean_by_step`` ..., step = env steps per run).

Metrics go through ``log_batch`` in chunks, flushed every ``runner.log_every``
episodes, so a crash keeps what was logged before it; a failed experiment's
runs end FAILED (KILLED on Ctrl-C) rather than staying RUNNING.

The MLflow client works in a process of its own (:mod:`rl_lab.mlflow_writer`), so
neither importing mlflow, nor creating the store, nor MLflow's writes take time from
training. Only the URI is checked before training (a dead store is refused there, in
one line); the runs are created while the first steps run. Every write goes through
an :class:`~rl_lab.outbox.Outbox`: a sender thread, so a slow or absent server never
stalls training, with the unsent writes in each checkpoint and, if the server is
still away at the end, in ``tracking_pending.json`` for ``rl-lab-sync``.
"""

from __future__ import annotations

import contextlib
import logging
import os
import subprocess
import time
from concurrent.futures import Future
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from rl_lab.config import ConfigError, TrackingConfig
from rl_lab.mlflow_store import SERVER_SCHEMES, check_uri, prepare_uri, sqlite_path
from rl_lab.outbox import (PARENT_REF, PENDING_NAME, Outbox, StoreOutage, WriteRefused, read_pending, redact,
                           resolve_runs, write_pending)
from rl_lab.stops import StoppedOnPurpose

log = logging.getLogger(__name__)

MAX_METRICS_PER_BATCH = 1000  # MLflow's log_batch limit
MAX_PARAM_LENGTH = 6000


def flatten(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"agent": {"alpha": 0.1}}`` -> ``{"agent.alpha": 0.1}`` (lists stay values).

    >>> flatten({"agent": {"alpha": 0.1, "bins": [3, 3]}, "seed": 0})
    {'agent.alpha': 0.1, 'agent.bins': [3, 3], 'seed': 0}
    """
    out: dict[str, Any] = {}
    for key, value in tree.items():
        if isinstance(value, Mapping):
            out.update(flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def git_commit(*paths: Path) -> str | None:
    """The commit of the first git checkout among ``paths`` (None outside one)."""
    for path in paths:
        try:
            out = subprocess.run(
                ["git", "rev-parse", "HEAD"], cwd=path, capture_output=True, text=True, timeout=5
            )
        except (OSError, subprocess.SubprocessError):
            continue
        if out.returncode == 0:
            return out.stdout.strip()
    return None

class NullTracker:
    """Tracking disabled (``tracking.enabled=false``): every call is a no-op."""

    parent_run_id = None
    experiment_id = None
    pending_path = None
    run_ids: list[str] = []

    def pending_ops(self) -> list[list]:
        return []

    def start(self, **_: Any) -> None: ...
    def resume(self, **_: Any) -> None: ...
    def unfinished_output_dirs(self, identity: str) -> list[str]:
        return []
    def close(self) -> None: ...
    def output_dir_of(self, run_id: str) -> None:
        return None
    def log_episodes(self, *_: Any) -> None: ...
    def log_check(self, *_: Any) -> None: ...
    def log_metrics(self, *_: Any) -> None: ...
    def flush(self) -> None: ...
    def finish(self, **_: Any) -> None: ...
    def fail(self, exc: BaseException) -> None: ...


def quick_http_requests(uri: str) -> None:
    """MLflow's own HTTP retries (7, with backoff: minutes) would hold one request through an
    outage; the outbox retries instead, so each request gives up within seconds. A user's own
    MLFLOW_HTTP_REQUEST_* settings win."""
    if uri.startswith(SERVER_SCHEMES):
        os.environ.setdefault("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "2")
        os.environ.setdefault("MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR", "1")
        os.environ.setdefault("MLFLOW_HTTP_REQUEST_TIMEOUT", "30")
        # the summary prints the runs table's link once; MLflow would print two per run it ends
        os.environ.setdefault("MLFLOW_SUPPRESS_PRINTING_URL_TO_STDOUT", "true")


def runs_table_url(ui: str, experiment_id: str) -> str:
    """The MLflow UI page of an experiment's runs table (the training view, not GenAI traces)."""
    return f"{ui.rstrip('/')}/#/experiments/{experiment_id}/runs?workflowType=machine_learning"


# ----------------------------------------------------------------- a local store, read directly
# The resume lookup runs before the first step; for a local sqlite store it reads the file
# with Python's sqlite3 (read-only) instead of importing mlflow: the same answers as
# rl_lab.mlflow_store's unfinished_output_dirs and output_dir_of (tests/test_tracking.py), in milliseconds. A store these queries do not fit
# (another MLflow schema) makes them return None, and the writer process asks MLflow instead.
_UNFINISHED_SQL = """
SELECT d.value FROM runs r
  JOIN experiments e ON e.experiment_id = r.experiment_id
  JOIN tags h ON h.run_uuid = r.run_uuid AND h.key = 'rl_lab.config_hash'
  JOIN tags d ON d.run_uuid = r.run_uuid AND d.key = 'rl_lab.output_dir'
 WHERE e.name = ? AND h.value = ? AND r.lifecycle_stage = 'active' AND r.status != 'FINISHED'
   AND NOT EXISTS (SELECT 1 FROM tags p WHERE p.run_uuid = r.run_uuid AND p.key = 'mlflow.parentRunId')
 ORDER BY r.start_time DESC LIMIT 100"""
_OUTPUT_DIR_SQL = "SELECT value FROM tags WHERE run_uuid = ? AND key = 'rl_lab.output_dir'"


def read_sqlite_store(path: Path, query: str, params: Sequence[Any]) -> list[tuple] | None:
    """The rows of a read-only query on an MLflow sqlite store; None where it cannot answer."""
    import sqlite3

    try:
        with contextlib.closing(sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True, timeout=60)) as db:
            return db.execute(query, tuple(params)).fetchall()
    except sqlite3.Error:
        return None


class TrackingError(ConfigError):
    """The MLflow store did not create or reopen the experiment's runs; the message names ``tracking.uri``."""


# ----------------------------------------------------------------- the training process's side
class MlflowTracker:
    """Writes one experiment (parent + R children) into an MLflow store.

    The MLflow client lives in this process's writer (:mod:`rl_lab.mlflow_writer`, started
    with its first experiment): it imports mlflow and opens (or creates) the store on another
    core while this process builds and trains. :meth:`start` asks it for the runs without waiting; until
    they exist, operations name them by reference (:func:`rl_lab.outbox.resolve_runs`),
    and ``parent_run_id``, ``run_ids`` and ``experiment_id`` wait for them when read.
    """

    def __init__(self, config: TrackingConfig, log_every: int):
        from rl_lab.mlflow_writer import Session

        self.config = config
        self.log_every = log_every
        quick_http_requests(config.uri)  # before the writer starts: it reads them from its environment
        self.uri = prepare_uri(config.uri)
        check_uri(self.uri)  # a dead server or database is refused here, before anything is built
        path = sqlite_path(self.uri)
        self._new_store = path is not None and not path.exists()  # nothing to resume in it
        self.writer = Session(self.uri)  # this process's writer opens (or creates) the store now
        self.outbox = Outbox(self.writer, uri=config.uri, max_points=config.queue_points, resolve=self._resolve)
        self.output_dir: Path | None = None  # where tracking_pending.json goes if the server stays away
        self.pending_path: Path | None = None  # written at the end: operations rl-lab-sync must still send
        self._runs: Future | None = None  # the writer's answer: experiment_id, parent, children
        self._num_runs = 0
        self._pending: list[tuple[np.ndarray, np.ndarray]] = []
        self._pending_count = 0
        self._flushed_at = time.monotonic()
        self._result: Any = None
        # per metric, episodes already in MLflow per run (resume); each metric's
        # logged steps are a prefix 0..n-1 because a log_batch is one transaction
        self._logged: dict[str, np.ndarray] | None = None
        self._last_check: dict[int, int] = {}  # run reference -> last periodic check already in MLflow (resume)

    # ------------------------------------------------------------ the runs
    def _ids(self, timeout: float | None = None) -> dict[str, Any]:
        """The writer's answer to :meth:`start` (or :meth:`resume`), waiting up to ``timeout``
        (default ``tracking.drain_timeout_s``) for it."""
        timeout = self.config.drain_timeout_s if timeout is None else timeout
        try:
            return self._runs.result(timeout)
        except TimeoutError:
            raise TrackingError(f"tracking.uri={redact(self.uri)}: MLflow did not create the runs within "
                                f"tracking.drain_timeout_s={timeout:g}") from None
        except (StoreOutage, WriteRefused, ConfigError) as exc:
            raise TrackingError(f"tracking.uri={redact(self.uri)}: MLflow did not create the runs: {exc}") from None

    @property
    def parent_run_id(self) -> str | None:
        return None if self._runs is None else self._ids()["parent"]

    @property
    def run_ids(self) -> list[str]:
        return [] if self._runs is None else list(self._ids()["children"])

    @property
    def experiment_id(self) -> str | None:
        return None if self._runs is None else self._ids()["experiment_id"]

    def _resolve(self, op: list) -> list:
        if not isinstance(op[1], int):
            return op
        ids = self._ids()
        return resolve_runs(op, ids["parent"], ids["children"])

    def _call(self, name: str, *args: Any) -> Any:
        """A request to the writer, waited for; a store that does not answer is a :class:`TrackingError`."""
        try:
            return self.writer.call(name, *args)
        except (StoreOutage, WriteRefused) as exc:
            raise TrackingError(f"tracking.uri={redact(self.uri)}: {exc}") from None

    def _record_parent(self, runs: Future) -> None:
        """``<output dir>/mlflow_run_id``, once the parent exists (``rl-lab-evaluate`` reads it)."""
        if runs.exception() is None and self.output_dir is not None:
            (Path(self.output_dir) / "mlflow_run_id").write_text(runs.result()["parent"] + "\n")

    # ------------------------------------------------------------ set-up
    def start(
        self,
        *,
        params: Mapping[str, Any],
        tags: Mapping[str, str],
        run_name: str,
        seeds: Sequence[int],
        result_arrays: Any,
        output_dir: Path | None = None,
    ) -> None:
        """Ask for the parent with params and tags and one child per seed; returns at once."""
        self._result, self.output_dir, self._num_runs = result_arrays, output_dir, len(seeds)
        # the start is now, in this process: the writer may create the runs later (it imports mlflow first), even
        # after a short experiment's end, whose time would then come before the writer's clock (a negative duration)
        spec = {"run_name": run_name, "tags": dict(tags), "params": {k: _param_value(v) for k, v in params.items()},
                "seeds": [int(s) for s in seeds], "start_time": int(time.time() * 1000)}
        self._runs = self.writer.submit("create_runs", self.config, spec)
        self._runs.add_done_callback(self._record_parent)
        self.outbox.start()

    def close(self) -> None:
        """End the writer session without sending what is queued (set-up failed: nothing was created)."""
        self.writer.close()

    # ------------------------------------------------------------ resume
    def unfinished_output_dirs(self, identity: str) -> list[str]:
        """Output dirs of unfinished parent runs with this config identity, newest first."""
        path = sqlite_path(self.uri)
        if path is not None:
            rows = [] if self._new_store else read_sqlite_store(path, _UNFINISHED_SQL, (self.config.experiment, identity))
            if rows is not None:
                return [value for (value,) in rows]
        return self._call("unfinished_output_dirs", self.config.experiment, identity)

    def output_dir_of(self, run_id: str) -> str | None:
        path = sqlite_path(self.uri)
        if path is not None:
            rows = [] if self._new_store else read_sqlite_store(path, _OUTPUT_DIR_SQL, (run_id,))
            if rows is not None:
                return rows[0][0] if rows else None
        return self._call("output_dir_of", run_id)

    def resume(self, *, parent_run_id: str, run_ids: Sequence[str], result_arrays: Any,
               pending: Sequence[list] = (), output_dir: Path | None = None) -> None:
        """Continue logging into the same parent and children, without duplicate points.

        ``pending``: the checkpoint's unsent operations; they are sent first (sending one twice is
        harmless, see :mod:`rl_lab.outbox`), so MLflow then holds everything up to the checkpoint.

        Episodes (and periodic checks) that finished after the checkpoint may
        already be in MLflow (they were flushed before the crash); the resumed
        run replays them bit for bit, so they are skipped rather than logged
        twice. Episodes inside the checkpoint that had not been flushed yet are
        logged here, from the restored arrays.
        """
        self._result, self.output_dir, self._num_runs = result_arrays, output_dir, len(run_ids)
        left_file = Path(output_dir) / PENDING_NAME if output_dir is not None else None
        if left_file is not None and left_file.exists():  # an interrupted run's last writes, before the new ones
            self._send_now(read_pending(left_file)[1], f"the writes left in {left_file}")
            left_file.unlink()
        self._send_now(pending, "the checkpoint's unsent tracking operations")
        held = self._call("reopen_runs", parent_run_id, list(run_ids))
        self._runs = Future()
        self._runs.set_result({"experiment_id": held["experiment_id"], "parent": parent_run_id,
                               "children": list(run_ids)})
        self._record_parent(self._runs)
        self._logged = {name: np.array(counts, dtype=np.int64) for name, counts in held["logged"].items()}
        self._last_check = {int(ref): int(step) for ref, step in held["last_check"].items()}
        # Episodes the checkpoint holds that were still pending when the process
        # died: the replay starts after the checkpoint, so they are logged now.
        first_R = np.minimum.reduce(list(self._logged.values()))
        done_R = np.asarray(result_arrays.episodes_R)
        for k, (first, done) in enumerate(zip(first_R, done_R)):
            if done > first:
                self._pending.append((np.full(done - first, k), np.arange(first, done)))
        self.outbox.start()
        self.flush()

    def _send_now(self, ops: Sequence[list], what: str) -> None:
        from rl_lab.outbox import send_all

        left = send_all(self.writer, ops, uri=self.config.uri, timeout=self.config.drain_timeout_s) if ops else []
        if left:
            raise TrackingError(f"tracking.uri={redact(self.config.uri)}: could not send {what} ({len(left)} left) within "
                                f"tracking.drain_timeout_s={self.config.drain_timeout_s:g}")

    def pending_ops(self) -> list[list]:
        """Operations queued but not yet in MLflow (each checkpoint keeps them; episodes not yet
        flushed are in the checkpoint's arrays, and :meth:`resume` logs them from there)."""
        return self.outbox.pending()

    # ------------------------------------------------------------ metrics
    def log_episodes(self, runs: np.ndarray, episodes: np.ndarray) -> None:
        """Runner callback: these (run, episode) pairs just finished."""
        self._pending.append((runs.copy(), episodes.copy()))
        self._pending_count += runs.size
        interval = self.config.flush_interval_s
        if (self._pending_count >= self.log_every * self._num_runs
                or (interval > 0 and time.monotonic() - self._flushed_at >= interval)):
            self.flush()

    def flush(self) -> None:
        """Queue the per-episode points of the episodes that finished since the last flush."""
        if self._runs is not None and self._runs.done():
            self._ids()  # the store refused the runs: stop the experiment now, not at its end
        self._flushed_at = time.monotonic()
        if not self._pending:
            return
        runs = np.concatenate([r for r, _ in self._pending])
        episodes = np.concatenate([e for _, e in self._pending])
        self._pending, self._pending_count = [], 0
        res = self._result
        now = int(time.time() * 1000)
        series = {
            "episode_return": res.returns_RE,
            "episode_length": res.lengths_RE,
            "epsilon": res.epsilon_RE,
            "episode_env_steps": res.env_steps_RE,  # the run's transitions when the episode ended
        }
        for k in np.unique(runs).tolist():
            eps_all = episodes[runs == k]
            metrics = []
            for name, values in series.items():
                eps = eps_all if self._logged is None else eps_all[eps_all >= self._logged[name][k]]
                metrics += [[name, v, now, e] for v, e in zip(values[k, eps].astype(float).tolist(), eps.tolist())]
            if metrics:
                self._log_metrics(k, metrics)

    def log_check(self, count: int, returns_RM: np.ndarray) -> None:
        """Periodic greedy evaluation at episode ``count``: per run, and the mean over runs."""
        now = int(time.time() * 1000)
        mean_R = returns_RM.mean(axis=1)
        for k in range(self._num_runs):
            if np.isfinite(mean_R[k]) and count > self._last_check.get(k, -1):
                self._log_metrics(k, [["periodic_eval_return", float(mean_R[k]), now, int(count)]])
        finite = mean_R[np.isfinite(mean_R)]
        if finite.size and count > self._last_check.get(PARENT_REF, -1):
            self._log_metrics(PARENT_REF, [["periodic_eval_mean", float(finite.mean()), now, int(count)]])

    def log_metrics(self, metrics: Mapping[str, float], step: int) -> None:
        """A callback's own metrics (``Runner.log_metrics``), on the parent run at ``step``."""
        now = int(time.time() * 1000)
        self._log_metrics(PARENT_REF, [[k, float(v), now, int(step)] for k, v in metrics.items()])

    def _log_metrics(self, run: int | str, metrics: list[list]) -> None:
        """Queue ``[key, value, timestamp_ms, step]`` points in ``log_batch``-sized operations."""
        for i in range(0, len(metrics), MAX_METRICS_PER_BATCH):
            self.outbox.put(["metrics", run, metrics[i : i + MAX_METRICS_PER_BATCH]])

    # ------------------------------------------------------------ the end
    def finish(
        self,
        *,
        curve: Any,
        curve_by_step: Any,
        summary: Mapping[str, float],
        child_summaries: Sequence[Mapping[str, float]],
        artifacts: Iterable[Path],
        output_dir: Path | None = None,
        failed: Mapping[int, str] | None = None,
    ) -> None:
        self.flush()
        now = int(time.time() * 1000)
        columns = ["return_mean", "return_std", "return_ci_low", "return_ci_high", "return_iqm"]
        metrics = [
            [col, value, now, step]
            for step, row in zip(curve["episode"].astype(int).tolist(), curve[columns].astype(float).values.tolist())
            for col, value in zip(columns, row)
        ]
        # the same statistics on a common env-step grid (step = env steps per run), comparable
        # across experiments whatever their budget or episode lengths
        metrics += [
            [f"{col}_by_step", value, now, step]
            for step, row in zip(curve_by_step["env_step"].astype(int).tolist(),
                                 curve_by_step[columns].astype(float).values.tolist())
            for col, value in zip(columns, row)
        ]
        metrics += [[k, float(v), now, 0] for k, v in summary.items()]
        self._log_metrics(PARENT_REF, metrics)
        for k, child in zip(range(self._num_runs), child_summaries, strict=True):
            self._log_metrics(k, [[name, float(v), now, 0] for name, v in child.items()])
        for path, rel in artifact_ops(artifacts, output_dir):
            self.outbox.put(["artifact", PARENT_REF, str(path), rel])
        failed = dict(failed or {})
        for k in range(self._num_runs):
            if k in failed:  # a diverged run: FAILED, its history kept, the reason on it
                self.outbox.put(["tag", k, "rl_lab.error", failed[k]])
            self.outbox.put(["terminated", k, "FAILED" if k in failed else "FINISHED", now])
        if failed:
            self.outbox.put(["tag", PARENT_REF, "rl_lab.failed_runs", ",".join(str(k) for k in sorted(failed))])
        self.outbox.put(["terminated", PARENT_REF, "FINISHED", now])
        self._close(output_dir or self.output_dir)

    def fail(self, exc: BaseException) -> None:
        """Keep what was logged, record the error, end every run FAILED/KILLED."""
        # a signal or a pruned trial stopped it on purpose (rl_lab.stops): KILLED, not FAILED
        status = "KILLED" if isinstance(exc, (KeyboardInterrupt, StoppedOnPurpose)) else "FAILED"
        # who pressed Ctrl-C does not want to wait minutes for an absent server
        timeout = min(self.config.drain_timeout_s, 10.0) if status == "KILLED" else None
        try:
            created = self._runs is not None and self._ids(timeout) is not None
        except TrackingError:  # the runs never came to be: nothing to mark
            created = False
        if not created:
            self.close()
            return
        try:
            self.flush()
        except Exception:  # a half-built result; still mark the runs
            log.exception("could not flush metrics of the failed experiment")
        now = int(time.time() * 1000)
        self.outbox.put(["tag", PARENT_REF, "rl_lab.error", f"{type(exc).__name__}: {exc}"[:5000]])
        for ref in [*range(self._num_runs), PARENT_REF]:
            for name, value in (exc.tags if isinstance(exc, StoppedOnPurpose) else {}).items():
                self.outbox.put(["tag", ref, name, value])
            self.outbox.put(["terminated", ref, status, now])
        self._close(self.output_dir, timeout=timeout)

    def _close(self, output_dir: Path | None, timeout: float | None = None) -> None:
        """Send what is queued, waiting up to ``tracking.drain_timeout_s`` for an absent server;
        what is still unsent then goes to ``tracking_pending.json`` for ``rl-lab-sync`` (or for
        the resumed experiment, which sends it first)."""
        timeout = self.config.drain_timeout_s if timeout is None else timeout
        try:
            left = self.outbox.close(timeout)
        finally:
            self.writer.close()
        if not left:
            return
        directory = Path(output_dir) if output_dir is not None else Path.cwd()
        self.pending_path = write_pending(directory, self.config.uri, left)
        log.warning("MLflow at %s did not answer within %g s (tracking.drain_timeout_s): %d operations are saved in %s; "
                    "send them with: rl-lab-sync %s", redact(self.config.uri), timeout, len(left),
                    self.pending_path, directory)


def artifact_ops(paths: Iterable[Path], output_dir: Path | None) -> list[tuple[Path, str | None]]:
    """(local path, artifact folder) to log for ``paths``, sub-folders kept as on disk
    (agents/run-0.npz goes to agents/); a sub-folder whose files are all among ``paths`` goes
    as one folder (one store call instead of one per run)."""
    by_folder: dict[Path, list[Path]] = {}
    for path in paths:
        by_folder.setdefault(Path(path).resolve().parent, []).append(Path(path).resolve())
    out: list[tuple[Path, str | None]] = []
    root = Path(output_dir).resolve() if output_dir is not None else None
    for folder, files in by_folder.items():
        rel = str(folder.relative_to(root)) if root is not None and folder != root else None
        if rel is not None and set(files) == {p for p in folder.iterdir() if p.is_file()}:
            out.append((folder, rel))
        else:
            out += [(f, rel) for f in files]
    return out


def _param_value(value: Any) -> str:
    text = str(value)
    if "://" in text:  # a URI's password (tracking.uri=postgresql://u:pw@...) stays out of the store
        text = redact(text)
    return text if len(text) <= MAX_PARAM_LENGTH else text[: MAX_PARAM_LENGTH - 3] + "..."


def make_tracker(config: TrackingConfig, log_every: int) -> MlflowTracker | NullTracker:
    return MlflowTracker(config, log_every) if config.enabled else NullTracker()
