"""The MLflow client's side of rl-lab's tracking: checking a store URI, opening a store, and
the operations that create, reopen and find an experiment's runs.

All of it runs where the MLflow client is: in the writer process (:mod:`rl_lab.mlflow_writer`)
during an experiment, and in the training process only for what must be known before the
first step (:func:`check_uri`). ``rl-lab-sync``, ``rl-lab-compare`` and ``rl-lab-evaluate``
open a store through :class:`RetryingClient` in their own process.
"""

from __future__ import annotations

import contextlib
import logging
import os
import time
from pathlib import Path
from typing import Any, Mapping, Sequence

from rl_lab.config import ConfigError, TrackingConfig
from rl_lab.outbox import PARENT_REF, redact

log = logging.getLogger(__name__)

PARENT_TAG = "mlflow.parentRunId"
# the MLflow UI opens a training experiment on its runs table, not on the GenAI traces page
EXPERIMENT_KIND = ("mlflow.experimentKind", "custom_model_development")
SOURCE_TAGS = {"mlflow.source.name": "rl-lab", "mlflow.source.type": "LOCAL"}  # the runs table's Source column
MAX_PARAMS_PER_BATCH = 100

EPISODE_METRICS = ("episode_return", "episode_length", "epsilon", "episode_env_steps")



def sqlite_path(uri: str) -> Path | None:
    """The file of a local sqlite store URI (None for any other store)."""
    return Path(uri[len("sqlite:///") :]).expanduser() if uri.startswith("sqlite:///") else None


def prepare_uri(uri: str) -> str:
    """Create the folder of a local sqlite store (sqlite does not); a folder that cannot be
    made is a :class:`~rl_lab.config.ConfigError` naming ``tracking.uri``."""
    path = sqlite_path(uri)
    if path is not None:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"tracking.uri={uri}: cannot create the store's folder {path.parent} "
                              f"({exc.strerror or exc})") from None
        unwritable = next((p for p in (path, path.parent) if p.exists() and not os.access(p, os.R_OK | os.W_OK)), None)
        if unwritable is not None:
            raise ConfigError(f"tracking.uri={uri}: {unwritable} is not writable; use a store you can write "
                              "(tracking.uri=sqlite:///outputs/mlflow.db) or tracking.enabled=false")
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



# ----------------------------------------------------------------- an experiment's runs
def ensure_experiment(client: Any, config: TrackingConfig) -> str:
    """The id of ``config.experiment``, created if missing (a local store's artifacts beside it
    unless ``tracking.artifact_location`` says; a server keeps its own), tagged as a training
    experiment for the MLflow UI."""
    exp = client.get_experiment_by_name(config.experiment)
    if exp is None:
        location = config.artifact_location
        if location is None and not config.uri.startswith(SERVER_SCHEMES):
            location = "outputs/mlartifacts"
        uri = Path(location).expanduser().resolve().as_uri() if location else None
        try:  # not retried: "already exists" is the transient error of a parallel sweep
            getattr(client, "_client", client).create_experiment(config.experiment, artifact_location=uri)
        except Exception:
            # another job of a parallel sweep created it between our two calls
            if client.get_experiment_by_name(config.experiment) is None:
                raise
        exp = client.get_experiment_by_name(config.experiment)
    if exp.tags.get(EXPERIMENT_KIND[0]) is None:
        client.set_experiment_tag(exp.experiment_id, *EXPERIMENT_KIND)
    return exp.experiment_id


def create_runs(client: Any, config: TrackingConfig, *, run_name: str, tags: Mapping[str, str],
                params: Mapping[str, str], seeds: Sequence[int], start_time: int | None = None) -> dict[str, Any]:
    """The parent run with ``params`` and ``tags``, and one child per seed, all started at ``start_time``
    (ms since the epoch; None: now); their ids."""
    from mlflow.entities import Param, RunTag

    experiment_id = ensure_experiment(client, config)
    tags = {**SOURCE_TAGS, **tags}
    parent = client.create_run(experiment_id, start_time=start_time, run_name=run_name, tags=dict(tags)).info.run_id
    items = [Param(k, v) for k, v in params.items()]
    for i in range(0, len(items), MAX_PARAMS_PER_BATCH):
        client.log_batch(parent, params=items[i : i + MAX_PARAMS_PER_BATCH])
    children = []
    for k, seed in enumerate(seeds):
        child = client.create_run(experiment_id, start_time=start_time, run_name=f"{run_name}/run-{k}",
                                  tags={**tags, PARENT_TAG: parent, "rl_lab.run_index": str(k)})
        client.log_batch(child.info.run_id, params=[Param("run_index", str(k)), Param("seed", str(seed))],
                         tags=[RunTag("rl_lab.seed", str(seed))])
        children.append(child.info.run_id)
    return {"experiment_id": experiment_id, "parent": parent, "children": children}


def reopen_runs(client: Any, parent: str, children: Sequence[str]) -> dict[str, Any]:
    """A resumed experiment's runs RUNNING again, tagged ``rl_lab.resumed``; what they hold:
    per episode metric, the points each child has (a prefix 0..n-1, since a ``log_batch`` is
    one transaction), and each run's last periodic check (``last_check``: child index, or
    ``PARENT_REF``, -> episode)."""
    experiment_id = client.get_run(parent).info.experiment_id  # the summary's UI link
    logged = {name: [len(client.get_metric_history(r, name)) for r in children] for name in EPISODE_METRICS}
    for run_id in [*children, parent]:
        client.update_run(run_id, status="RUNNING")
    last_check = {}
    for ref, run_id, name in [*((k, r, "periodic_eval_return") for k, r in enumerate(children)),
                              (PARENT_REF, parent, "periodic_eval_mean")]:
        steps = [m.step for m in client.get_metric_history(run_id, name)]
        if steps:
            last_check[ref] = max(steps)
    first = min(min(counts) for counts in logged.values()) if children else 0
    client.set_tag(parent, "rl_lab.resumed", str(first))
    return {"experiment_id": experiment_id, "logged": logged, "last_check": last_check}


def unfinished_output_dirs(client: Any, experiment: str, identity: str) -> list[str]:
    """Output dirs of unfinished parent runs with this config identity, newest first."""
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        return []
    runs = client.search_runs(
        [exp.experiment_id], filter_string=f"tags.rl_lab.config_hash = '{identity}'",
        order_by=["attributes.start_time DESC"], max_results=100,
    )
    return [
        r.data.tags["rl_lab.output_dir"]
        for r in runs
        if PARENT_TAG not in r.data.tags and r.info.status != "FINISHED" and "rl_lab.output_dir" in r.data.tags
    ]


def output_dir_of(client: Any, run_id: str) -> str | None:
    try:
        return client.get_run(run_id).data.tags.get("rl_lab.output_dir")
    except Exception:
        return None
