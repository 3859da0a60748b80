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

Only the runs are created synchronously (the URI is checked first, so a dead
store is refused before training). Every later write goes through an
:class:`~rl_lab.outbox.Outbox`: a sender thread, so a slow or absent server
never stalls training, with the unsent writes in each checkpoint and, if the
server is still away at the end, in ``tracking_pending.json`` for ``rl-lab-sync``.
"""

from __future__ import annotations

import contextlib
import logging
import os
import subprocess
import time
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from rl_lab.config import TrackingConfig
from rl_lab.outbox import PENDING_NAME, Outbox, read_pending, redact, write_pending
from rl_lab.callbacks.pruning import Pruned
from rl_lab.runner import Interrupted

log = logging.getLogger(__name__)

PARENT_TAG = "mlflow.parentRunId"
# the MLflow UI opens a training experiment on its runs table, not on the GenAI traces page
EXPERIMENT_KIND = ("mlflow.experimentKind", "custom_model_development")
SOURCE_TAGS = {"mlflow.source.name": "rl-lab", "mlflow.source.type": "LOCAL"}  # the runs table's Source column
MAX_METRICS_PER_BATCH = 1000  # MLflow's log_batch limit
MAX_PARAMS_PER_BATCH = 100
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


def prepare_uri(uri: str) -> str:
    """Create the folder of a local sqlite store (sqlite does not)."""
    if uri.startswith("sqlite:///"):
        Path(uri[len("sqlite:///") :]).expanduser().parent.mkdir(parents=True, exist_ok=True)
    return uri


# Parallel Hydra jobs (joblib, submitit_local) may share one sqlite store.
# sqlite serialises writers: a writer that waits past the busy timeout gets
# "database is locked", and two processes creating a new store race on its
# tables. Both are transient: the transaction was rolled back, so retrying is safe.
TRANSIENT_ERRORS = ("database is locked", "already exists", "database table is locked")


def is_transient(exc: BaseException) -> bool:
    text = str(exc)
    return any(t in text for t in TRANSIENT_ERRORS)


def with_retries(fn: Any, *args: Any, attempts: int = 12, first_wait: float = 0.05, **kwargs: Any) -> Any:
    """Call ``fn``, retrying transient sqlite errors with exponential backoff (~60 s in all)."""
    wait = first_wait
    for attempt in range(attempts):
        try:
            return fn(*args, **kwargs)
        except Exception as exc:
            if attempt == attempts - 1 or not is_transient(exc):
                raise
            log.debug("transient MLflow store error (%s), retrying in %.2fs", exc, wait)
            time.sleep(wait)
            wait = min(wait * 2, 10.0)


@contextlib.contextmanager
def _store_lock(uri: str):
    if not uri.startswith("sqlite:///"):
        yield
        return
    import fcntl

    lock_path = Path(uri[len("sqlite:///") :]).expanduser().with_suffix(".lock")
    with open(lock_path, "a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


# URI schemes MLflow's tracking stores accept (SQLAlchemy databases, servers, Databricks)
DATABASE_SCHEMES = ("sqlite", "postgresql", "mysql", "mssql")
SERVER_SCHEMES = ("http", "https")
OTHER_SCHEMES = ("databricks", "file")
CHECK_TIMEOUT_S = 5.0  # a dead store is refused within this (plus start-up), not after MLflow's minutes of retries


def check_uri(uri: str) -> None:
    """Refuse an unusable ``tracking.uri`` in one line before anything is logged: an unknown
    scheme, no server answering, a server refusing the credentials, a missing database driver,
    or a database that does not connect (:class:`~rl_lab.config.ConfigError` names the key)."""
    from urllib.parse import urlsplit

    from rl_lab.config import ConfigError

    scheme = urlsplit(uri).scheme.split("+")[0].lower()
    shown = redact(uri)  # messages never carry a password
    if scheme in SERVER_SCHEMES:
        _check_server(uri)
    elif scheme in DATABASE_SCHEMES and scheme != "sqlite":
        _check_database(uri, scheme)
    elif scheme not in DATABASE_SCHEMES + OTHER_SCHEMES:
        raise ConfigError(f"tracking.uri={shown!r}: unknown scheme {scheme or '(none)'!r}; use sqlite:///path/mlflow.db, "
                          "http(s)://host:port (an mlflow server) or postgresql://user:password@host/db")


def _check_server(uri: str) -> None:
    import urllib.error
    import urllib.request

    from rl_lab.config import ConfigError

    request = urllib.request.Request(uri.rstrip("/") + "/api/2.0/mlflow/experiments/search?max_results=1",
                                     headers=_auth_headers())
    uri = redact(uri)
    try:
        with urllib.request.urlopen(request, timeout=CHECK_TIMEOUT_S):
            return
    except urllib.error.HTTPError as exc:
        body = exc.read(2000).decode(errors="replace")
        if exc.code == 403 and "Invalid Host header" in body:  # MLflow's DNS-rebinding guard, not credentials
            host = urlsplit_netloc(uri)
            raise ConfigError(f"tracking.uri={uri}: the server refuses requests addressed to {host} (HTTP 403 Invalid "
                              f"Host header); start it with --allowed-hosts {host} (the list replaces the default: "
                              "name every host the jobs and the UI use)") from None
        if exc.code in (401, 403):
            raise ConfigError(f"tracking.uri={uri}: the server refused the credentials (HTTP {exc.code}); set "
                              "MLFLOW_TRACKING_USERNAME and MLFLOW_TRACKING_PASSWORD (or MLFLOW_TRACKING_TOKEN)") from None
        if exc.code >= 500 or exc.code == 404:
            raise ConfigError(f"tracking.uri={uri}: the server answers HTTP {exc.code}, not as an MLflow tracking "
                              "server") from None
    except (urllib.error.URLError, OSError) as exc:
        reason = getattr(exc, "reason", exc)
        raise ConfigError(f"tracking.uri={uri}: no MLflow server answers there ({reason}); start one "
                          "(mlflow server --host 127.0.0.1 --port <port>) or use tracking.uri=sqlite:///outputs/mlflow.db") from None


def _auth_headers() -> dict[str, str]:
    """The credentials MLflow's client sends (its environment variables), so the check sees what
    the runs will see: basic auth from MLFLOW_TRACKING_USERNAME/_PASSWORD, or a bearer token."""
    import base64

    user, password = os.environ.get("MLFLOW_TRACKING_USERNAME"), os.environ.get("MLFLOW_TRACKING_PASSWORD")
    if user and password:
        return {"Authorization": "Basic " + base64.b64encode(f"{user}:{password}".encode()).decode()}
    token = os.environ.get("MLFLOW_TRACKING_TOKEN")
    return {"Authorization": f"Bearer {token}"} if token else {}


def urlsplit_netloc(uri: str) -> str:
    from urllib.parse import urlsplit

    return urlsplit(uri).netloc.rsplit("@", 1)[-1]


def _check_database(uri: str, scheme: str) -> None:
    from rl_lab.config import ConfigError

    try:
        import sqlalchemy
    except ImportError:  # pragma: no cover - mlflow depends on it
        raise ConfigError("tracking.uri: SQLAlchemy is not installed") from None
    try:
        engine = sqlalchemy.create_engine(uri, connect_args={"connect_timeout": int(CHECK_TIMEOUT_S)}
                                          if scheme in ("postgresql", "mysql") else {})
    except ModuleNotFoundError as exc:
        hint = {"postgresql": "pip install 'psycopg[binary]'", "mysql": "pip install mysqlclient, or pymysql with "
                "mysql+pymysql://", "mssql": "pip install pyodbc"}[scheme]
        raise ConfigError(f"tracking.uri: the {scheme} database driver is not installed ({exc}); {hint}") from None
    except Exception as exc:  # noqa: BLE001 - a malformed URL: say what SQLAlchemy said
        raise ConfigError(f"tracking.uri: {' '.join(str(exc).split())}") from None
    try:
        with engine.connect():
            pass
    except Exception as exc:  # noqa: BLE001 - refused, unknown host, bad credentials: the driver's first line
        first = " ".join(str(getattr(exc, "orig", exc)).split("\n")[0].split())
        raise ConfigError(f"tracking.uri: cannot connect to the {scheme} database ({first})") from None
    finally:
        engine.dispose()


class RetryingClient:
    """An ``MlflowClient`` whose every call retries transient sqlite errors."""

    def __init__(self, uri: str):
        from mlflow.tracking import MlflowClient

        check_uri(uri)

        # MLflow creates and migrates a new sqlite store on first use; two
        # processes doing it at once corrupt the migration ("duplicate
        # column"), so the first use of a local store runs under a file lock
        with _store_lock(uri):
            self._client = MlflowClient(tracking_uri=uri)
            with_retries(self._client.search_experiments, max_results=1)

    def __getattr__(self, name: str) -> Any:
        attr = getattr(self._client, name)
        if not callable(attr):
            return attr
        return lambda *a, **k: with_retries(attr, *a, **k)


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
    def output_dir_of(self, run_id: str) -> None:
        return None
    def log_episodes(self, *_: Any) -> None: ...
    def log_check(self, *_: Any) -> None: ...
    def log_metrics(self, *_: Any) -> None: ...
    def flush(self) -> None: ...
    def finish(self, **_: Any) -> None: ...
    def fail(self, exc: BaseException) -> None: ...


EPISODE_METRICS = ("episode_return", "episode_length", "epsilon", "episode_env_steps")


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


class MlflowTracker:
    """Writes one experiment (parent + R children) into an MLflow store."""

    def __init__(self, config: TrackingConfig, log_every: int):
        self.config = config
        self.log_every = log_every
        quick_http_requests(config.uri)
        self.client = RetryingClient(prepare_uri(config.uri))
        # a local sqlite file has no outages to ride out, and a sender thread would compete with training
        # for the GIL (the default experiment's training loop took 2x as long): it is written from this thread
        self.outbox = Outbox(self.client, uri=config.uri, max_points=config.queue_points,
                             background=not config.uri.startswith("sqlite"))
        self.output_dir: Path | None = None  # where tracking_pending.json goes if the server stays away
        self.pending_path: Path | None = None  # written at the end: operations rl-lab-sync must still send
        self.experiment_id: str | None = None
        self.parent_run_id: str | None = None
        self.run_ids: list[str] = []
        self._pending: list[tuple[np.ndarray, np.ndarray]] = []
        self._pending_count = 0
        self._result: Any = None
        # per metric, episodes already in MLflow per run (resume); each metric's
        # logged steps are a prefix 0..n-1 because a log_batch is one transaction
        self._logged: dict[str, np.ndarray] | None = None
        self._last_check: dict[str, int] = {}  # run id -> last periodic check already in MLflow (resume)

    # ------------------------------------------------------------ set-up
    def _experiment_id(self) -> str:
        exp = self.client.get_experiment_by_name(self.config.experiment)
        if exp is None:
            self._create_experiment()
            exp = self.client.get_experiment_by_name(self.config.experiment)
        if exp.tags.get(EXPERIMENT_KIND[0]) is None:
            self.client.set_experiment_tag(exp.experiment_id, *EXPERIMENT_KIND)
        self.experiment_id = exp.experiment_id
        return exp.experiment_id

    def _create_experiment(self) -> None:
        location = self.config.artifact_location
        if location is None and not self.config.uri.startswith(SERVER_SCHEMES):
            location = "outputs/mlartifacts"  # a local store's artifacts beside it; a server keeps its own
        uri = Path(location).expanduser().resolve().as_uri() if location else None
        try:
            self.client._client.create_experiment(self.config.experiment, artifact_location=uri)
        except Exception:
            # another job of a parallel sweep created it between our two calls
            if self.client.get_experiment_by_name(self.config.experiment) is None:
                raise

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
        """Create the parent and one child per seed, log params and tags."""
        from mlflow.entities import Param, RunTag

        self._result = result_arrays
        self.output_dir = output_dir
        experiment_id = self._experiment_id()
        tags = {**SOURCE_TAGS, **tags}
        parent = self.client.create_run(experiment_id, run_name=run_name, tags=dict(tags))
        self.parent_run_id = parent.info.run_id
        items = [Param(k, _param_value(v)) for k, v in params.items()]
        for i in range(0, len(items), MAX_PARAMS_PER_BATCH):
            self.client.log_batch(self.parent_run_id, params=items[i : i + MAX_PARAMS_PER_BATCH])
        for k, seed in enumerate(seeds):
            child = self.client.create_run(
                experiment_id,
                run_name=f"{run_name}/run-{k}",
                tags={**tags, PARENT_TAG: self.parent_run_id, "rl_lab.run_index": str(k)},
            )
            self.client.log_batch(
                child.info.run_id,
                params=[Param("run_index", str(k)), Param("seed", str(int(seed)))],
                tags=[RunTag("rl_lab.seed", str(int(seed)))],
            )
            self.run_ids.append(child.info.run_id)
        self.outbox.start()

    # ------------------------------------------------------------ resume
    def unfinished_output_dirs(self, identity: str) -> list[str]:
        """Output dirs of unfinished parent runs with this config identity, newest first."""
        exp = self.client.get_experiment_by_name(self.config.experiment)
        if exp is None:
            return []
        runs = self.client.search_runs(
            [exp.experiment_id], filter_string=f"tags.rl_lab.config_hash = '{identity}'",
            order_by=["attributes.start_time DESC"], max_results=100,
        )
        return [
            r.data.tags["rl_lab.output_dir"]
            for r in runs
            if PARENT_TAG not in r.data.tags and r.info.status != "FINISHED" and "rl_lab.output_dir" in r.data.tags
        ]

    def output_dir_of(self, run_id: str) -> str | None:
        try:
            return self.client.get_run(run_id).data.tags.get("rl_lab.output_dir")
        except Exception:
            return None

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
        self._result = result_arrays
        self.output_dir = output_dir
        self.parent_run_id = parent_run_id
        self.run_ids = list(run_ids)
        self.experiment_id = self.client.get_run(parent_run_id).info.experiment_id  # the summary's UI link
        left_file = Path(output_dir) / PENDING_NAME if output_dir is not None else None
        if left_file is not None and left_file.exists():  # an interrupted run's last writes, before the new ones
            self._send_now(read_pending(left_file)[1], f"the writes left in {left_file}")
            left_file.unlink()
        self._send_now(pending, "the checkpoint's unsent tracking operations")
        self._logged = {
            name: np.array([len(self.client.get_metric_history(r, name)) for r in self.run_ids], dtype=np.int64)
            for name in EPISODE_METRICS
        }
        for run_id in [*self.run_ids, parent_run_id]:
            self.client.update_run(run_id, status="RUNNING")
        for run_id, name in [*((r, "periodic_eval_return") for r in self.run_ids), (parent_run_id, "periodic_eval_mean")]:
            steps = [m.step for m in self.client.get_metric_history(run_id, name)]
            if steps:
                self._last_check[run_id] = max(steps)
        first_R = np.minimum.reduce(list(self._logged.values()))
        self.client.set_tag(parent_run_id, "rl_lab.resumed", str(int(first_R.min())))
        # Episodes the checkpoint holds that were still pending when the process
        # died: the replay starts after the checkpoint, so they are logged now.
        done_R = np.asarray(result_arrays.episodes_R)
        for k, (first, done) in enumerate(zip(first_R, done_R)):
            if done > first:
                self._pending.append((np.full(done - first, k), np.arange(first, done)))
        self.outbox.start()
        self.flush()

    def _send_now(self, ops: Sequence[list], what: str) -> None:
        from rl_lab.config import ConfigError
        from rl_lab.outbox import send_all

        left = send_all(self.client, ops, uri=self.config.uri, timeout=self.config.drain_timeout_s) if ops else []
        if left:
            raise ConfigError(f"tracking.uri={redact(self.config.uri)}: could not send {what} ({len(left)} left) within "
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
        if self._pending_count >= self.log_every * len(self.run_ids):
            self.flush()

    def flush(self) -> None:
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
        for k in np.unique(runs):
            eps = episodes[runs == k]
            metrics = [
                [name, float(values[k, e]), now, int(e)]
                for e in eps
                for name, values in series.items()
                if self._logged is None or e >= self._logged[name][k]
            ]
            if metrics:
                self._log_metrics(self.run_ids[k], metrics)

    def log_check(self, count: int, returns_RM: np.ndarray) -> None:
        """Periodic greedy evaluation at episode ``count``: per run, and the mean over runs."""
        now = int(time.time() * 1000)
        mean_R = returns_RM.mean(axis=1)
        for k, run_id in enumerate(self.run_ids):
            if np.isfinite(mean_R[k]) and count > self._last_check.get(run_id, -1):
                self._log_metrics(run_id, [["periodic_eval_return", float(mean_R[k]), now, int(count)]])
        finite = mean_R[np.isfinite(mean_R)]
        if finite.size and count > self._last_check.get(self.parent_run_id, -1):
            self._log_metrics(self.parent_run_id, [["periodic_eval_mean", float(finite.mean()), now, int(count)]])

    def log_metrics(self, metrics: Mapping[str, float], step: int) -> None:
        """A callback's own metrics (``Runner.log_metrics``), on the parent run at ``step``."""
        now = int(time.time() * 1000)
        self._log_metrics(self.parent_run_id, [[k, float(v), now, int(step)] for k, v in metrics.items()])

    def _log_metrics(self, run_id: str, metrics: list[list]) -> None:
        """Queue ``[key, value, timestamp_ms, step]`` points in ``log_batch``-sized operations."""
        for i in range(0, len(metrics), MAX_METRICS_PER_BATCH):
            self.outbox.put(["metrics", run_id, metrics[i : i + MAX_METRICS_PER_BATCH]])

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
            [col, float(row[col]), now, int(row["episode"])]
            for row in curve[["episode", *columns]].to_dict("records")
            for col in columns
        ]
        # the same statistics on a common env-step grid (step = env steps per run), comparable
        # across experiments whatever their budget or episode lengths
        metrics += [
            [f"{col}_by_step", float(row[col]), now, int(row["env_step"])]
            for row in curve_by_step[["env_step", *columns]].to_dict("records")
            for col in columns
        ]
        metrics += [[k, float(v), now, 0] for k, v in summary.items()]
        self._log_metrics(self.parent_run_id, metrics)
        for run_id, child in zip(self.run_ids, child_summaries, strict=True):
            self._log_metrics(run_id, [[k, float(v), now, 0] for k, v in child.items()])
        for path in artifacts:
            # keep sub-folders (agents/run-0.npz) as they are on disk
            rel = path.parent.relative_to(output_dir) if output_dir and path.parent != output_dir else None
            self.outbox.put(["artifact", self.parent_run_id, str(Path(path).resolve()), str(rel) if rel else None])
        failed = dict(failed or {})
        for k, run_id in enumerate(self.run_ids):
            if k in failed:  # a diverged run: FAILED, its history kept, the reason on it
                self.outbox.put(["tag", run_id, "rl_lab.error", failed[k]])
            self.outbox.put(["terminated", run_id, "FAILED" if k in failed else "FINISHED", now])
        if failed:
            self.outbox.put(["tag", self.parent_run_id, "rl_lab.failed_runs", ",".join(str(k) for k in sorted(failed))])
        self.outbox.put(["terminated", self.parent_run_id, "FINISHED", now])
        self._close(output_dir or self.output_dir)

    def fail(self, exc: BaseException) -> None:
        """Keep what was logged, record the error, end every run FAILED/KILLED."""
        if self.parent_run_id is None:
            return
        # a pruned trial was stopped on purpose, like a signal: KILLED, not FAILED
        status = "KILLED" if isinstance(exc, (KeyboardInterrupt, Interrupted, Pruned)) else "FAILED"
        try:
            self.flush()
        except Exception:  # a half-built result; still mark the runs
            log.exception("could not flush metrics of the failed experiment")
        now = int(time.time() * 1000)
        self.outbox.put(["tag", self.parent_run_id, "rl_lab.error", f"{type(exc).__name__}: {exc}"[:5000]])
        for run_id in [*self.run_ids, self.parent_run_id]:
            if isinstance(exc, Pruned):  # filter the UI with tags.rl_lab.pruned = 'true'
                self.outbox.put(["tag", run_id, "rl_lab.pruned", "true"])
                self.outbox.put(["tag", run_id, "rl_lab.pruned_at", str(exc.step)])
            self.outbox.put(["terminated", run_id, status, now])
        # who pressed Ctrl-C does not want to wait minutes for an absent server
        self._close(self.output_dir, timeout=min(self.config.drain_timeout_s, 10.0) if status == "KILLED" else None)

    def _close(self, output_dir: Path | None, timeout: float | None = None) -> None:
        """Send what is queued, waiting up to ``tracking.drain_timeout_s`` for an absent server;
        what is still unsent then goes to ``tracking_pending.json`` for ``rl-lab-sync`` (or for
        the resumed experiment, which sends it first)."""
        timeout = self.config.drain_timeout_s if timeout is None else timeout
        left = self.outbox.close(timeout)
        if not left:
            return
        directory = Path(output_dir) if output_dir is not None else Path.cwd()
        self.pending_path = write_pending(directory, self.config.uri, left)
        log.warning("MLflow at %s did not answer within %g s (tracking.drain_timeout_s): %d operations are saved in %s; "
                    "send them with: rl-lab-sync %s", redact(self.config.uri), timeout, len(left),
                    self.pending_path, directory)


def _param_value(value: Any) -> str:
    text = str(value)
    if "://" in text:  # a URI's password (tracking.uri=postgresql://u:pw@...) stays out of the store
        text = redact(text)
    return text if len(text) <= MAX_PARAM_LENGTH else text[: MAX_PARAM_LENGTH - 3] + "..."


def make_tracker(config: TrackingConfig, log_every: int) -> MlflowTracker | NullTracker:
    return MlflowTracker(config, log_every) if config.enabled else NullTracker()
