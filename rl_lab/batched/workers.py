"""Helper processes that share a batched gradient step over the runs (``agent.workers``).

Most of a DQN experiment's time is its gradient step, and one process runs it
on one core: a second torch thread splits each small kernel in two and mostly
waits, so 2 threads can run the experiment *slower* than 1. What does use a
second core is a second process with its own share of the runs: R runs are
independent, so the helper takes the runs ``[lo, hi)`` of the step while this
process computes its own, both on the same tensors (parameters, optimizer
state, the replay buffer) in shared memory. ``benchmarks/bench_dqn.py`` prints
the throughput with one process and with a helper.

**The interface.** The pool runs any :class:`RunRangeStep`: an object with

    step(lo, hi, rows_RB, active_R, lr_R, t_R, loss_R) -> None

that computes the runs ``[lo, hi)`` only: it reads its arguments and its
tensors, writes only those runs' rows of its tensors and ``loss_R[lo:hi]``,
and keeps every value that changes from step to step in tensors that are in
shared memory (``Tensor.share_memory_()``) before the pool starts; anything
else it holds is a constant. DQN's :class:`rl_lab.agents.dqn.Learner` is one.
The helpers are forked, so a helper gets the learner object itself (fork
copies the process; nothing is pickled) and its tensors map the same shared
memory as this process's; nothing is rebuilt, and this module does not know
which agent it serves.

One step is: this process samples every run's minibatch rows and advances the
step counts (the runs' random streams stay in one place), writes them into a
small shared control block, posts each helper's semaphore, computes its own
runs, and takes the helpers' "done" semaphore. Both sides poll a semaphore for
a few ms before they sleep on it: waking a process that sleeps on a semaphore
can take a sizeable fraction of a step's share on an idle virtual CPU. The
environment, acting, the replay writes, target syncs, state and checkpoints
stay in this process, so none of them knows the helpers exist, and a run's
numbers are the same with 1 or N workers, bit for bit (tested).

Helpers are forked at the first update, ignore SIGINT (Ctrl-C is this process's
to handle: it checkpoints and stops), leave when this process does, and send an
exception's traceback back to it, where it is raised.
"""

from __future__ import annotations

import logging
import os
import shutil
import signal
import time
import traceback
import weakref
from typing import Any, Protocol

import numpy as np
import torch

from rl_lab.config import ConfigError

log = logging.getLogger(__name__)

AUTO_MIN_RUNS = 4  # runs per process below which agent.workers=null keeps one process
_STEP, _STOP = 0, 1
_WAIT_S = 1.0  # how often a waiting side checks that the other is still alive
# how long a waiting side polls before it sleeps: longer than a step's share of the
# article's experiment (bench_dqn.py prints the update time), so a busy pool never sleeps
SPIN_S = 0.005


class RunRangeStep(Protocol):
    """The gradient step a pool shares out (see the module docstring for the contract)."""

    def step(self, lo: int, hi: int, rows_RB: np.ndarray, active_R: np.ndarray, lr_R: np.ndarray,
             t_R: np.ndarray, loss_R: np.ndarray) -> None:
        """Steps the active runs of ``[lo, hi)`` on their minibatch rows ``rows_RB``
        (one row of indices per run) at step sizes ``lr_R`` and optimizer step counts
        ``t_R``; writes their losses into ``loss_R[lo:hi]``."""
        ...


def _shared_bytes(tensors: dict[str, torch.Tensor]) -> int:
    return sum(t.numel() * t.element_size() for t in tensors.values())


JOB_CORES_ENV = "RL_LAB_JOB_CORES"  # set by the CLI (rl_lab.cli.limit_threads): this job's share of the cores


def job_cores() -> int:
    """The cores this job may use: what the CLI worked out for it (a lone job: all cores,
    a parallel launcher's jobs a share) before an agent's ``max_threads`` capped torch's
    threads, else torch's thread count (a notebook, a test)."""
    value = os.environ.get(JOB_CORES_ENV, "")
    return int(value) if value.isdigit() and int(value) > 0 else torch.get_num_threads()


def update_workers(requested: int | None, num_runs: int, device: torch.device,
                   tensors: dict[str, torch.Tensor], cores: int | None = None, extra_bytes: int = 0) -> int:
    """The number of processes for the gradient step on ``tensors`` (the state that would
    go to shared memory). ``None`` (auto): ``cores`` (default torch's thread count for this
    job: the CLI gives a lone job all cores, a parallel launcher's jobs a share), on CPU,
    with at least AUTO_MIN_RUNS runs per process, if shared memory has room for them and
    ``extra_bytes`` more (a replay buffer's arrays); else 1."""
    need = _shared_bytes(tensors) + extra_bytes
    shm = shutil.disk_usage("/dev/shm").free if os.path.isdir("/dev/shm") else None
    if requested is None:
        n = min(torch.get_num_threads() if cores is None else cores, num_runs // AUTO_MIN_RUNS)
        if device.type != "cpu" or n < 2:
            return 1
        if shm is not None and need * 1.25 > shm:
            log.warning("agent.workers: one process (the %.0f MB of agent state do not fit in /dev/shm's %.0f MB free)",
                        need / 1e6, shm / 1e6)
            return 1
        return n
    if requested > 1:
        if device.type != "cpu":
            raise ConfigError(f"agent.workers={requested} shares the update between CPU processes; "
                              f"with agent.device={device.type} use agent.workers=1")
        if requested > num_runs:
            raise ConfigError(f"agent.workers={requested} must be at most runner.runs={num_runs} "
                              "(each process takes at least one run)")
        if shm is not None and need * 1.25 > shm:
            raise ConfigError(f"agent.workers={requested} puts the agent's state ({need / 1e6:.0f} MB) in shared memory, "
                              f"but /dev/shm has {shm / 1e6:.0f} MB free; lower agent.buffer_size or use agent.workers=1")
    return requested


def share_for_workers(requested: int | None, num_runs: int, device: torch.device, tensors: dict[str, torch.Tensor],
                      replay: Any = None, cores: int | None = None) -> int:
    """:func:`update_workers` for ``tensors`` and, if given, a ``replay`` buffer (its
    ``array_bytes`` and ``share_memory()``); with more than one, both are moved to shared
    memory now, before any view of them is taken."""
    extra = 0 if replay is None else replay.array_bytes
    workers = update_workers(requested, num_runs, device, tensors, cores=cores, extra_bytes=extra)
    if workers > 1:
        for t in tensors.values():
            t.share_memory_()
        if replay is not None:
            replay.share_memory()
    return workers


class SharedStep:
    """``learner.step`` over all runs: in this process with one worker, else shared out by an
    :class:`UpdatePool` started at the first call (helpers are forked then, from the state
    the agent has by that time)."""

    def __init__(self, learner: RunRangeStep, *, num_runs: int, workers: int, batch_size: int, name: str = "dqn"):
        self.learner, self.num_runs, self.workers, self.batch_size, self.name = learner, num_runs, workers, batch_size, name
        self.pool: UpdatePool | None = None

    def __call__(self, rows_RB: np.ndarray, active_R: np.ndarray, lr_R: np.ndarray, t_R: np.ndarray,
                 loss_R: np.ndarray) -> None:
        if self.workers > 1 and self.pool is None:
            self.pool = UpdatePool(self.learner, num_runs=self.num_runs, workers=self.workers,
                                   batch_size=self.batch_size, name=self.name)
        if self.pool is not None:  # the helpers take their runs' share while this process computes its own
            self.pool.step(rows_RB, active_R, lr_R, t_R, loss_R)
        else:
            self.learner.step(0, self.num_runs, rows_RB, active_R, lr_R, t_R, loss_R)

    def close(self) -> None:
        """Stops the helpers; a later call starts new ones."""
        if self.pool is not None:
            self.pool.close()
            self.pool = None


def _shutdown(procs, op: np.ndarray, gos) -> None:
    op[0] = _STOP
    for go in gos:
        go.release()
    for p in procs:
        p.join(timeout=5)
        if p.is_alive():
            p.terminate()


class UpdatePool:
    """This process plus ``workers - 1`` forked helpers, each running ``learner.step`` on
    a contiguous share of the ``num_runs`` runs (see the module docstring).

    ``learner`` is a :class:`RunRangeStep` whose tensors are already in shared memory;
    ``batch_size`` is the number of minibatch rows per run; ``name`` labels the helper
    processes (``rl-lab-<name>-update-<i>``) and the errors."""

    def __init__(self, learner: RunRangeStep, *, num_runs: int, workers: int, batch_size: int, name: str = "dqn"):
        R, W, B = num_runs, workers, batch_size
        self.learner, self.name = learner, name
        self.bounds = np.linspace(0, R, W + 1).round().astype(int)  # process i: runs [bounds[i], bounds[i+1])
        ctl = {"op": torch.zeros(1, dtype=torch.int64), "bounds": torch.as_tensor(self.bounds, dtype=torch.int64),
               "rows": torch.zeros(R, B, dtype=torch.int64),
               "active": torch.zeros(R, dtype=torch.bool), "lr": torch.zeros(R, dtype=torch.float64),
               "t": torch.zeros(R, dtype=torch.float64), "loss": torch.zeros(R, dtype=torch.float64),
               "error": torch.zeros(4096, dtype=torch.uint8)}
        for t in ctl.values():
            t.share_memory_()
        self.ctl = {k: v.numpy() for k, v in ctl.items()}
        # every process one thread: the cores go to processes, not to splitting small kernels
        torch.set_num_threads(1)
        # fork: the helper starts at once, inherits the learner and its shared tensors as
        # they are (no pickling, nothing rebuilt), and needs no importable __main__ (spawn
        # re-imports the user's script, which then must guard itself); it runs torch ops on
        # one thread only, which is how torch's DataLoader workers use fork too
        ctx = torch.multiprocessing.get_context("fork")
        self.gos = [ctx.Semaphore(0) for _ in range(W - 1)]
        self.done = ctx.Semaphore(0)
        self.procs = []
        for i in range(1, W):
            p = ctx.Process(target=_helper_main, name=f"rl-lab-{name}-update-{i}", daemon=True,
                            args=(learner, i, ctl,
                                  self.gos[i - 1], self.done, os.getpid()))
            p.start()
            self.procs.append(p)
        log.info("%s update: %d processes, runs split %s", name, W, np.diff(self.bounds).tolist())
        self._finalizer = weakref.finalize(self, _shutdown, self.procs, self.ctl["op"], self.gos)

    def step(self, rows_RB: np.ndarray, active_R: np.ndarray, lr_R: np.ndarray, t_R: np.ndarray,
             loss_R: np.ndarray) -> None:
        """``learner.step`` over all runs, shared out: the same arguments and effect."""
        c = self.ctl
        # each process gets a contiguous range holding its share of the *active* runs: at the
        # end of an experiment the live runs may sit in one half of a fixed split
        c["bounds"][...] = balanced_bounds(active_R, len(self.procs) + 1)
        c["rows"][...] = rows_RB
        c["active"][...] = active_R
        c["lr"][...] = lr_R
        c["t"][...] = t_R
        c["op"][0] = _STEP
        for go in self.gos:  # a semaphore release/acquire pair orders the writes above
            go.release()
        mine = int(c["bounds"][1])
        self.learner.step(0, mine, rows_RB, active_R, lr_R, t_R, loss_R)
        for _ in self.procs:
            _acquire(self.done, self._check_alive)
        if c["error"][0]:
            msg = bytes(c["error"]).rstrip(b"\0").decode(errors="replace")
            raise RuntimeError(f"{self.name} update helper failed:\n{msg}")
        loss_R[mine:] = c["loss"][mine:]

    def _check_alive(self) -> bool:
        dead = [p for p in self.procs if not p.is_alive()]
        if dead:
            raise RuntimeError(f"{self.name} update helper {dead[0].name} exited (code {dead[0].exitcode}); "
                               "rerun with agent.workers=1 to compute the update in this process")
        return True

    def close(self) -> None:
        self._finalizer()


def balanced_bounds(active_R: np.ndarray, parts: int) -> np.ndarray:
    """Bounds ``(parts + 1,)`` of contiguous run ranges that share the active runs evenly
    (the first ranges get one more where they do not divide); all runs when none is active.

    >>> balanced_bounds(np.array([1, 1, 0, 0, 0, 1, 1, 1], bool), 2).tolist()
    [0, 6, 8]
    >>> balanced_bounds(np.ones(20, bool), 2).tolist()
    [0, 10, 20]
    """
    R = len(active_R)
    idx = np.flatnonzero(active_R)
    if idx.size == 0:
        return np.linspace(0, R, parts + 1).round().astype(np.int64)
    # range i starts at its first active run; range 0 at run 0, the last ends at R
    first = np.ceil(np.arange(parts) * idx.size / parts).astype(np.int64)
    bounds = np.empty(parts + 1, dtype=np.int64)
    bounds[0], bounds[-1] = 0, R
    bounds[1:-1] = [idx[f] if f < idx.size else R for f in first[1:]]
    return bounds


def _acquire(sem, alive) -> bool:
    """Takes ``sem``: polls it for up to SPIN_S first, then blocks (checking ``alive()``
    every _WAIT_S). Polling keeps the core awake: a process blocked on a semaphore can
    be woken late by a post (an idle virtual CPU), which a step's share cannot afford."""
    if sem.acquire(False):
        return True
    end = time.perf_counter() + SPIN_S
    while time.perf_counter() < end:
        if sem.acquire(False):
            return True
    while not sem.acquire(timeout=_WAIT_S):
        if not alive():
            return False
    return True


def _helper_main(learner: RunRangeStep, part: int, ctl: dict[str, torch.Tensor],
                 go, done, parent: int) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C: the main process checkpoints and stops us
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # not the main process's checkpointing handler
    torch.set_num_threads(1)
    # as the main process computes its share: DQN.learn flushes denormals around its update
    # (the learner's flush_denormal, default true), a policy agent's update does not
    torch.set_flush_denormal(bool(getattr(learner, "flush_denormal", True)))
    c = {k: v.numpy() for k, v in ctl.items()}
    while True:
        # the main process gone (killed): nothing to wait for
        if not _acquire(go, lambda: os.getppid() == parent):
            return
        if c["op"][0] == _STOP:
            return
        try:
            lo, hi = int(c["bounds"][part]), int(c["bounds"][part + 1])  # this step's range (UpdatePool.step)
            learner.step(lo, hi, c["rows"], c["active"], c["lr"], c["t"], c["loss"])
        except BaseException:
            msg = traceback.format_exc().encode()[: c["error"].size - 1]
            c["error"][: len(msg)] = np.frombuffer(msg, dtype=np.uint8)
        finally:
            done.release()
