"""Asynchronous MLflow writes that survive a tracking-server outage.

The training thread never waits for a tracking server: every write after the
runs are created (metric batches, tags, artifacts, final statuses) is an
*operation* put into an :class:`Outbox`, and one sender thread sends them in
order, to the MLflow writer process (:mod:`rl_lab.mlflow_writer`), which holds
the client. While the server is away the sender keeps retrying the oldest
operation with backoff and training goes on; the operations wait in memory
(bounded by ``tracking.queue_points`` metric points: a full queue makes training
wait rather than drop points) and in every checkpoint (:meth:`Outbox.pending`).
At the end the tracker waits up to ``tracking.drain_timeout_s`` for the server;
what is still unsent then is written to ``tracking_pending.json`` in the
experiment's output dir, and ``rl-lab-sync`` (:mod:`rl_lab.sync`) sends it later.

Sending twice is harmless, which is what makes replays after a crash safe:
an operation carries its own timestamps, MLflow's SQL store ignores a metric
point equal to one it holds (key, step, timestamp, value), and tags, statuses
and artifacts overwrite themselves. An operation is a plain list (JSON and
checkpoint friendly):

    ["metrics", run, [[key, value, timestamp_ms, step], ...]]   at most 1000 points
    ["tag", run, key, value]
    ["terminated", run, status, end_time_ms]
    ["artifact", run, local_path, artifact_path_or_None]          a file, or a folder's files

``run`` is an MLflow run id, or, while the runs are still being created, a
reference to one: ``-1`` the parent, ``k`` child run k (:func:`resolve_runs`).
What is saved (:meth:`Outbox.pending`) always names run ids.
"""

from __future__ import annotations

import collections
import json
import logging
import os
import threading
import time
from pathlib import Path
from typing import Any, Callable, Iterable, Optional

log = logging.getLogger(__name__)

PENDING_NAME = "tracking_pending.json"
PARENT_REF = -1  # an operation's run reference to the parent run (k >= 0: child run k)
FIRST_BACKOFF_S, MAX_BACKOFF_S = 0.5, 5.0  # a server that is back is noticed within MAX_BACKOFF_S


def points(op: list) -> int:
    """Metric points an operation carries (what the queue bound counts); other ops count 1."""
    return len(op[2]) if op[0] == "metrics" else 1


class StoreOutage(ConnectionError):
    """The store did not answer (the writer process's reply, or the process is gone): retry later."""


class WriteRefused(ValueError):
    """The store answered that the operation cannot succeed: retrying would fail the same way."""


def resolve_runs(op: list, parent: Optional[str], children: list[str]) -> list:
    """``op`` naming its run by id: a reference (``PARENT_REF``, or child index k) replaced.

    >>> resolve_runs(["tag", 1, "k", "v"], "p", ["c0", "c1"])
    ['tag', 'c1', 'k', 'v']
    >>> resolve_runs(["tag", "c0", "k", "v"], "p", ["c0"])
    ['tag', 'c0', 'k', 'v']
    """
    ref = op[1]
    if not isinstance(ref, int):
        return op
    return [op[0], parent if ref == PARENT_REF else children[ref], *op[2:]]


def send(client: Any, op: list) -> None:
    """Perform one operation through an ``MlflowClient``-like ``client``, or through the
    writer process (:class:`rl_lab.mlflow_writer.WriterProcess`: its ``send_op``)."""
    if hasattr(client, "send_op"):
        client.send_op(op)
        return
    kind, run_id = op[0], op[1]
    if kind == "metrics":
        from mlflow.entities import Metric

        client.log_batch(run_id, metrics=[Metric(k, float(v), int(t), int(s)) for k, v, t, s in op[2]])
    elif kind == "tag":
        client.set_tag(run_id, op[2], op[3])
    elif kind == "terminated":
        client.set_terminated(run_id, op[2], end_time=int(op[3]))
    elif kind == "artifact":
        if Path(op[2]).is_dir():  # a folder: its files in one call
            client.log_artifacts(run_id, op[2], artifact_path=op[3])
        else:
            client.log_artifact(run_id, op[2], artifact_path=op[3])
    else:
        raise ValueError(f"unknown tracking operation {kind!r}")


def is_permanent(exc: BaseException) -> bool:
    """Whether retrying cannot cure ``exc``. Only an outage is retried: no connection or a
    timeout (MLflow's "API request to ... failed"), a server answering 5xx or 429, a database
    that does not connect or is locked. Anything else (HTTP 4xx, a missing artifact file, an
    artifact store this client cannot write) would fail again; it is dropped, loudly."""
    if isinstance(exc, (StoreOutage, WriteRefused)):  # the writer process classified it already
        return isinstance(exc, WriteRefused)
    from mlflow.exceptions import MlflowException, RestException

    if isinstance(exc, RestException):  # the server answered
        status = exc.get_http_status_code()
        return not (status >= 500 or status == 429)
    if isinstance(exc, (ConnectionError, TimeoutError)) or _is_database_outage(exc):
        return False
    if isinstance(exc, MlflowException):
        return not ("API request to" in str(exc) and "failed with exception" in str(exc))
    return not isinstance(exc, OSError) or isinstance(exc, (FileNotFoundError, IsADirectoryError, PermissionError))


def _is_database_outage(exc: BaseException) -> bool:
    """SQLAlchemy's OperationalError (connection refused, server gone, sqlite locked), raised
    by MLflow's SQL store itself or as the cause of its MlflowException."""
    try:
        from sqlalchemy.exc import OperationalError
    except ImportError:  # pragma: no cover - mlflow depends on SQLAlchemy
        return False
    seen = exc
    for _ in range(5):
        if seen is None:
            return False
        if isinstance(seen, OperationalError) or "database is locked" in str(seen):
            return True
        seen = seen.__cause__ or seen.__context__
    return False


def redact(uri: str) -> str:
    """``uri`` without its password, for messages (``postgresql://u:***@host/db``).

    >>> redact("postgresql+psycopg://mlflow:secret@db:5432/mlflow")
    'postgresql+psycopg://mlflow:***@db:5432/mlflow'
    >>> redact("http://127.0.0.1:5000")
    'http://127.0.0.1:5000'
    """
    from urllib.parse import urlsplit, urlunsplit

    parts = urlsplit(uri)
    if parts.password is None:
        return uri
    host = parts.netloc.rsplit("@", 1)[1]
    return urlunsplit(parts._replace(netloc=f"{parts.username}:***@{host}"))


def first_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text[:300] + ("..." if len(text) > 300 else "")


class Outbox:
    """A FIFO of tracking operations and the thread that sends them (see the module)."""

    def __init__(self, client: Any, *, uri: str, max_points: int = 1_000_000, background: bool = True,
                 resolve: Callable[[list], list] = lambda op: op):
        self.client, self.uri, self.max_points = client, redact(uri), max_points  # uri: for messages
        # False: each put() sends at once from the caller's thread (rl-lab-sync, a resume's held-back writes);
        # what fails stays queued
        self.background = background
        self.resolve = resolve  # run references -> ids, for what is saved (pending)
        self._ops: collections.deque[list] = collections.deque()
        self._points = 0
        self._cond = threading.Condition()
        self._thread: Optional[threading.Thread] = None
        self._stopping = False
        self.sent = 0  # operations sent (for the summary and tests)
        self.dropped: list[tuple[list, str]] = []  # refused operations and why (logged as errors)
        self.down_since: Optional[float] = None  # when the current outage began (None: server answers)
        self.outage_s = 0.0  # seconds without a server, summed over outages

    # ------------------------------------------------------------------ producer side
    def put(self, op: list) -> None:
        """Queue one operation; waits only while the queue holds ``max_points`` points."""
        n = points(op)
        with self._cond:
            if self._points + n > self.max_points and self._ops:
                log.warning("MLflow tracking queue full (%d points, tracking.queue_points): training waits for %s",
                            self._points, self.uri)
                while self._points + n > self.max_points and self._ops and not self._stopping:
                    self._cond.wait(1.0)
            self._ops.append(op)
            self._points += n
            self._cond.notify_all()
        if not self.background:
            self._send_queued()

    def _send_queued(self) -> bool:
        """Without a thread: send from the head until empty (True) or an outage (False)."""
        while self._ops:
            if not self._try_send(self._ops[0]):
                return False
            with self._cond:
                self._points -= points(self._ops.popleft())
        return True

    def pending(self) -> list[list]:
        """Every operation not yet acknowledged, oldest first, naming runs by id (the checkpoint keeps these)."""
        with self._cond:
            ops = [list(op) for op in self._ops]
        return [self.resolve(op) for op in ops]

    def pending_points(self) -> int:
        with self._cond:
            return self._points

    # ------------------------------------------------------------------ sender side
    def start(self) -> None:
        if self._thread is None and self.background:
            self._thread = threading.Thread(target=self._run, name="rl-lab-tracking", daemon=True)
            self._thread.start()

    def _run(self) -> None:
        backoff = FIRST_BACKOFF_S
        while True:
            with self._cond:
                while not self._ops and not self._stopping:
                    self._cond.wait()
                if self._stopping:  # close() drained first; what is left stays pending
                    return
                op = self._ops[0]
            ok = self._try_send(op)
            with self._cond:
                if ok:
                    self._ops.popleft()
                    self._points -= points(op)
                    self._cond.notify_all()
                elif self._stopping:
                    return
            if ok:
                backoff = FIRST_BACKOFF_S
            else:
                with self._cond:  # wait out the outage, waking early when stopped
                    self._cond.wait_for(lambda: self._stopping, timeout=backoff)
                backoff = min(backoff * 2, MAX_BACKOFF_S)

    def _try_send(self, op: list) -> bool:
        """Send ``op``; False on an outage (retry later). A refused op is dropped, loudly."""
        try:
            send(self.client, op)
        except Exception as exc:  # noqa: BLE001 - sorted into outage and refusal below
            if is_permanent(exc):
                self.dropped.append((op, first_line(exc)))
                log.error("MLflow refused a %s operation on run %s, dropped: %s", op[0], op[1], first_line(exc))
                return True
            if self.down_since is None:
                self.down_since = time.monotonic()
                log.warning("MLflow at %s is unreachable (%s); training goes on and %d pending operations are "
                            "kept to send when it is back", self.uri, first_line(exc), len(self._ops))
            return False
        if self.down_since is not None:
            down = time.monotonic() - self.down_since
            self.outage_s += down
            self.down_since = None
            log.warning("MLflow at %s is back after %.0f s; sending %d pending operations", self.uri, down,
                        len(self._ops))
        self.sent += 1
        return True

    # ------------------------------------------------------------------ the end
    def drain(self, timeout: float) -> bool:
        """Wait until everything is sent (True) or ``timeout`` seconds pass (False)."""
        self.start()
        deadline = time.monotonic() + timeout
        if not self.background:
            backoff = FIRST_BACKOFF_S
            while not self._send_queued():
                if time.monotonic() + backoff > deadline:
                    return False
                time.sleep(backoff)
                backoff = min(backoff * 2, MAX_BACKOFF_S)
            return True
        announced = False
        with self._cond:
            while self._ops:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                if self.down_since is not None and not announced:
                    log.warning("waiting up to %.0f s for MLflow at %s (%d operations, %d metric points pending)",
                                left, self.uri, len(self._ops), self._points)
                    announced = True
                self._cond.wait(min(left, 1.0))
        return True

    def close(self, timeout: float) -> list[list]:
        """Drain for up to ``timeout`` s, stop the sender; returns what is still unsent."""
        self.drain(timeout)
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        if self._thread is not None:
            # an operation in flight finishes (or fails) on its own; it stays pending either way
            self._thread.join(timeout=1.0)
        return self.pending()


# ---------------------------------------------------------------------- on disk
def write_pending(directory: Path, uri: str, ops: list[list]) -> Path:
    """``directory/tracking_pending.json``: what ``rl-lab-sync`` sends later (written atomically)."""
    path = Path(directory) / PENDING_NAME
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps({"format": "rl-lab-tracking-pending", "version": 1, "uri": uri, "ops": ops}))
    os.replace(tmp, path)
    return path


def read_pending(path: Path) -> tuple[str, list[list]]:
    data = json.loads(Path(path).read_text())
    if data.get("format") != "rl-lab-tracking-pending":
        raise ValueError(f"{path} is not an rl-lab tracking file")
    return data["uri"], data["ops"]


def send_all(client: Any, ops: Iterable[list], *, uri: str, timeout: float) -> list[list]:
    """Send ``ops`` in order from this thread, retrying an outage for up to ``timeout`` s in all;
    returns those left unsent (empty: all sent)."""
    box = Outbox(client, uri=uri, max_points=10**12)
    for op in ops:
        box.put(op)
    return box.close(timeout)
