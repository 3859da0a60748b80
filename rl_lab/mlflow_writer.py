"""The MLflow writer: a process of its own that holds an experiment's MLflow client.

Why a process: importing mlflow and creating a new store take seconds, and MLflow's
client (SQLAlchemy under it) holds Python's GIL for all its work, about 0.1 s for a
sqlite ``log_batch`` of 1000 points. In a thread those seconds would be taken from
training; in this process they run on another core while training steps, and the
training process never imports mlflow at all when its store is a local sqlite file
(:class:`rl_lab.tracking.MlflowTracker` reads that file directly for the resume
lookup).

The protocol is small. The training process sends requests ``(seq, name, args)`` over
a socket pair and gets one reply ``(seq, kind, value)`` per request, in order. ``name``
is a method of :class:`Store`, and ``kind`` is one of:

* ``"ok"``: ``value`` is the result;
* ``"outage"``: the store did not answer, so a retry may succeed (:class:`StoreOutage`);
* ``"refused"``: the store answered no, and a retry would fail too (:class:`WriteRefused`);
* ``"config"``: a one-line bad-input message (:class:`~rl_lab.config.ConfigError`).

Requests are pipelined: :meth:`WriterProcess.submit` returns a future at once, so
the runs are created while training already steps. Run references in operations (an
``int``: ``-1`` the parent, ``k`` child run k; see :func:`rl_lab.outbox.resolve_runs`)
are resolved here, with the ids this process created.

One writer serves a training process's experiments one after another (a multirun's jobs
under Hydra's basic launcher, an Optuna study's trials, a notebook's, a test session's):
each tracker opens a :class:`Session`, whose requests carry its number, so the writer keeps
each experiment's store and run ids apart, and mlflow is imported once. A writer still
busy when its session ends (a server that stopped answering) is not lent again: it is
closed, and the next experiment gets a new one.

The process ignores SIGINT and SIGTERM, which a terminal or a scheduler sends to the
whole process group: it keeps writing until the training process has sent its last
statuses, and it exits when that process closes the socket or dies.
"""

from __future__ import annotations

import itertools
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import weakref
from concurrent.futures import Future
from multiprocessing.connection import Connection
from typing import Any, Optional

from rl_lab.outbox import StoreOutage, WriteRefused

log = logging.getLogger(__name__)

class WriterProcess:
    """The training process's end of one writer process: starts it and talks to it (module
    docstring); trackers reach it through a :class:`Session`."""

    def __init__(self) -> None:
        ours, theirs = socket.socketpair()
        with theirs:
            self.proc = subprocess.Popen(
                [sys.executable, "-c", f"from rl_lab.mlflow_writer import serve; serve({theirs.fileno()})"],
                pass_fds=[theirs.fileno()], stdin=subprocess.DEVNULL,
                stdout=sys.__stderr__.fileno() if sys.__stderr__ is not None else subprocess.DEVNULL,
                start_new_session=True)  # no SIGINT from the terminal: Ctrl-C must not cut the last writes
        # the socket is kept to shut it down: closing an fd that the reply reader is blocked on
        # would not end the connection, so the writer would never see its end
        self._sock = ours
        self._conn = Connection(os.dup(ours.fileno()))
        self._send_lock = threading.Lock()  # one request at a time on the socket, in seq order
        self._lock = threading.Lock()  # the unanswered futures (the reply reader never waits on a send)
        self._futures: dict[int, Future] = {}
        self._seq = 0
        self._gone: Optional[str] = None  # why the process can no longer answer
        self._reader = threading.Thread(target=self._read_replies, name="rl-lab-mlflow-replies", daemon=True)
        self._reader.start()
        self.owner = os.getpid()  # a forked child (a shard) must not talk on its parent's socket
        # a process that outlives its tracker (a test, a notebook) is stopped with the interpreter
        self._finalizer = weakref.finalize(self, _stop, self.proc, self._sock)

    def submit(self, name: str, *args: Any) -> Future:
        """Send one request; the future holds its reply (or the error it became)."""
        future: Future = Future()
        with self._send_lock:
            with self._lock:
                if self._gone is not None:
                    future.set_exception(StoreOutage(self._gone))
                    return future
                self._seq += 1
                seq = self._seq
                self._futures[seq] = future
            try:
                self._conn.send((seq, name, args))
            except OSError as exc:
                with self._lock:
                    self._fail_all(f"the MLflow writer process is gone ({exc})")
        return future

    def notify(self, name: str, *args: Any) -> None:
        """Send one request that gets no reply (seq 0)."""
        with self._send_lock:
            if self._gone is None:
                try:
                    self._conn.send((0, name, args))
                except OSError:
                    pass

    @property
    def gone(self) -> bool:
        return self._gone is not None

    def busy(self) -> bool:
        """Whether a request is still unanswered."""
        with self._lock:
            return bool(self._futures)

    def _read_replies(self) -> None:
        while True:
            try:
                seq, kind, value = self._conn.recv()
            except (EOFError, OSError):
                code = self.proc.poll()
                with self._lock:
                    self._fail_all("the MLflow writer process exited" + (f" (code {code})" if code is not None else ""))
                with self._send_lock:
                    self._conn.close()
                return
            with self._lock:
                future = self._futures.pop(seq)
            if kind == "ok":
                future.set_result(value)
            else:
                future.set_exception(_REPLY_ERRORS[kind](value))

    def _fail_all(self, why: str) -> None:
        """Under the lock: every unanswered request, and every later one, fails with ``why``."""
        self._gone = self._gone or why
        for future in self._futures.values():
            future.set_exception(StoreOutage(self._gone))
        self._futures.clear()

    def close(self) -> None:
        """Close the socket; the process finishes its current write and exits."""
        self._finalizer()


class Session:
    """One tracker's share of this process's writer (module docstring): ``submit``, ``call``
    and ``send_op`` (what :class:`~rl_lab.outbox.Outbox` calls) for its store ``uri``, which
    the writer opens (or creates) at once, while the experiment is built and starts."""

    _numbers = itertools.count(1)

    def __init__(self, uri: str):
        self.writer = _lease()
        self.number = next(self._numbers)
        self.submit("open", uri)

    def submit(self, name: str, *args: Any) -> Future:
        return self.writer.submit(name, self.number, *args)

    def call(self, name: str, *args: Any, timeout: Optional[float] = None) -> Any:
        """:meth:`submit`, then wait for the reply (raises what the writer raised)."""
        return self.submit(name, *args).result(timeout)

    def send_op(self, op: list) -> None:
        """Perform one tracking operation (:func:`rl_lab.outbox.send` in the writer process)."""
        self.call("send", op)

    def close(self) -> None:
        """End the session; the writer goes back to be lent again if it has answered everything."""
        if self.writer is None:
            return
        writer, self.writer = self.writer, None
        if writer.gone or writer.busy():
            writer.close()
            return
        writer.notify("end", self.number)
        _give_back(writer)


_pool_lock = threading.Lock()
_idle: list[WriterProcess] = []  # at most one: the writer no session holds now


def _lease() -> WriterProcess:
    """This process's idle writer, else a new one."""
    with _pool_lock:
        while _idle:
            writer = _idle.pop()
            if not writer.gone and writer.owner == os.getpid():
                return writer
    return WriterProcess()


def _give_back(writer: WriterProcess) -> None:
    with _pool_lock:
        if not _idle and writer.owner == os.getpid():
            _idle.append(writer)
            return
    writer.close()


def _stop(proc: subprocess.Popen, sock: socket.socket) -> None:
    """End the connection; the writer reads the end, finishes the write it may be in, and exits
    on its own. Nothing waits for that: what it acknowledged is in the store, and what it did not
    is still pending on this side (a write it finishes anyway is harmless to repeat). Popen
    reaps the exited process at the next subprocess start."""
    try:
        sock.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass
    sock.close()


def _reply_errors() -> dict[str, type]:
    from rl_lab.config import ConfigError

    return {"outage": StoreOutage, "refused": WriteRefused, "config": ConfigError}


_REPLY_ERRORS = _reply_errors()


# ---------------------------------------------------------------------- the writer process
class Store:
    """What the writer process does for one session's requests: its store's MLflow client
    (shared with the other sessions on the same URI, opened on the first request) and the ids of
    the runs it created (or took over on resume)."""

    def __init__(self, uri: str, clients: dict[str, Any]):
        self.uri, self._clients = uri, clients
        self.parent: Optional[str] = None
        self.children: list[str] = []

    @property
    def client(self) -> Any:
        if self.uri not in self._clients:  # after an outage at open, the next request tries again
            from rl_lab.mlflow_store import RetryingClient, prepare_uri

            self._clients[self.uri] = RetryingClient(prepare_uri(self.uri))
        return self._clients[self.uri]

    def open(self) -> None:
        self.client  # noqa: B018 - imports mlflow, creates or migrates the store now

    def create_runs(self, config: Any, spec: dict[str, Any]) -> dict[str, Any]:
        from rl_lab.mlflow_store import create_runs

        ids = create_runs(self.client, config, **spec)
        self.parent, self.children = ids["parent"], ids["children"]
        return ids

    def reopen_runs(self, parent: str, children: list[str]) -> dict[str, Any]:
        from rl_lab.mlflow_store import reopen_runs

        self.parent, self.children = parent, list(children)
        return reopen_runs(self.client, parent, self.children)

    def send(self, op: list) -> None:
        from rl_lab.outbox import resolve_runs, send

        if isinstance(op[1], int) and self.parent is None:
            raise WriteRefused("the MLflow runs were never created")
        send(self.client, resolve_runs(op, self.parent, self.children))

    def unfinished_output_dirs(self, experiment: str, identity: str) -> list[str]:
        from rl_lab.mlflow_store import unfinished_output_dirs

        return unfinished_output_dirs(self.client, experiment, identity)

    def output_dir_of(self, run_id: str) -> Optional[str]:
        from rl_lab.mlflow_store import output_dir_of

        return output_dir_of(self.client, run_id)


class Sessions:
    """The writer process's sessions, by number, and the clients they share by URI."""

    def __init__(self) -> None:
        self.clients: dict[str, Any] = {}
        self.stores: dict[int, Store] = {}

    def handle(self, name: str, session: int, *args: Any) -> Any:
        if name == "open":
            self.stores[session] = Store(args[0], self.clients)
            return self.stores[session].open()
        if name == "end":
            self.stores.pop(session, None)
            return None
        return getattr(self.stores[session], name)(*args)


def classify(exc: BaseException) -> tuple[str, str]:
    """A reply's kind and message for an exception raised by a :class:`Store` method."""
    from rl_lab.config import ConfigError
    from rl_lab.outbox import first_line, is_permanent

    if isinstance(exc, ConfigError):
        return "config", str(exc)
    return ("refused" if is_permanent(exc) else "outage"), first_line(exc)


def serve(fd: int) -> None:
    """The writer process's loop: answer requests on socket ``fd`` until it closes."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr,
                        format="[%(asctime)s][%(name)s][%(levelname)s] - %(message)s")
    conn = Connection(fd)
    sessions = Sessions()
    while True:
        try:
            seq, name, args = conn.recv()
        except (EOFError, OSError):
            return
        try:
            reply = (seq, "ok", sessions.handle(name, *args))
        except Exception as exc:  # noqa: BLE001 - every error goes back as a reply
            reply = (seq, *classify(exc))
        if seq == 0:  # a notification: no one waits for its reply
            continue
        try:
            conn.send(reply)
        except OSError:  # the training process is gone
            return

