"""Run shards: one experiment's runs split between processes, each training its share to the end.

``runner.shards=K`` splits the R runs into K contiguous ranges. Each range is
trained in a forked process of its own as a complete :class:`~rl_lab.runner.Runner`
over its runs only: its own vector env, its own agent, its own periodic checks,
one torch thread. Nothing is shared while they train, so the processes never wait
for each other: per-step Python work (acting, the env, episode accounting) runs
on every core at once, where ``agent.workers`` shares only DQN's gradient step and
leaves the rest of each step to one process (``benchmarks/bench_dqn.py`` prints both).

Run k's numbers do not depend on which runs share its batch (run k's streams come
from seed + k; each agent's tests check it), so a shard over runs ``[lo, hi)`` is built
from ``runner.seed = seed + lo`` and ``runner.runs = hi - lo`` and computes exactly
runs ``lo .. hi-1`` of the whole experiment: the curves, checks and agents equal
those of ``runner.shards=1`` bit for bit (tested). One exception is
``runner.stop_learning_at``: when a check is scored depends on the other runs of
the batch, so a frozen run's later episodes may differ.

This process keeps the MLflow runs and everything that looks at all runs, in a
:class:`ShardedRunner`: a full-width runner whose arrays the shards fill (it never
steps). Each shard sends every episode it finishes, its periodic checks and, at
the end, its result, agent state and check scores, and the callbacks that log,
show progress, prune and checkpoint get them as if one runner had produced them.
The later phases (greedy evaluation, best agents, report) see one experiment.

A checkpoint asks every shard still training for its runner's checkpoint state at
its next episode end (a shard that has finished sent its last one) and holds them
all with the merged arrays, in the one checkpoint file; a resumed experiment
gives each shard its own part back. Episodes a shard finished after its part was
taken may already be in MLflow; the resumed shard replays them bit for bit and
the tracker skips them (:meth:`rl_lab.tracking.MlflowTracker.resume`).

Not yet with shards: ``runner.callbacks`` (a user's callback expects the runner
that steps).
"""

from __future__ import annotations

import dataclasses
import logging
import os
import pickle
import signal
import time
import traceback
from multiprocessing.connection import Connection, wait
from typing import Any, Callable, Optional

import numpy as np

from rl_lab.agents.base import DivergenceError, run_rows, stack_rows
from rl_lab.callbacks.base import Callback
from rl_lab.callbacks.evaluation import EvalCallback
from rl_lab.runner import Interrupted, Runner, RunResult

log = logging.getLogger(__name__)


_POLL_S = 0.2  # how often the waiting main process looks at a stop signal and at its shards' health


def _send(conn: Connection, message: tuple) -> None:
    # plain pickle: tensors go by value (torch's multiprocessing pickler would pass them as
    # shared-memory handles that need this process alive, and a shard leaves once it has sent)
    conn.send_bytes(pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL))


def shard_bounds(runs: int, shards: int) -> list[tuple[int, int]]:
    """Contiguous run ranges ``[lo, hi)``, as even as they divide (the first ones get one more).

    >>> shard_bounds(20, 2), shard_bounds(5, 2)
    ([(0, 10), (10, 20)], [(0, 3), (3, 5)])
    """
    sizes = [runs // shards + (i < runs % shards) for i in range(shards)]
    cuts = np.concatenate([[0], np.cumsum(sizes)])
    return [(int(a), int(b)) for a, b in zip(cuts[:-1], cuts[1:])]


def shard_config(cfg: Any, lo: int, hi: int) -> Any:
    """The config of the shard over runs ``[lo, hi)``: runs ``seed + lo .. seed + hi - 1``, in one
    process (``agent.workers=1`` where the agent has it)."""
    runner = dataclasses.replace(cfg.runner, seed=cfg.runner.seed + lo, runs=hi - lo, shards=1)
    agent = cfg.agent
    if dataclasses.is_dataclass(agent) and any(f.name == "workers" for f in dataclasses.fields(agent)):
        agent = dataclasses.replace(agent, workers=1)
    return dataclasses.replace(cfg, runner=runner, agent=agent)


# ----------------------------------------------------------------- in a shard
class _Relay(Callback):
    """Sends what the main process logs: each finished episode and each stopped run, with
    run numbers of the whole experiment (``lo`` + the shard's own)."""

    def __init__(self, conn: Connection, lo: int):
        self.conn, self.lo = conn, lo

    def on_episodes(self, runner, runs_K, episodes_K) -> None:
        _send(self.conn, ("episodes", runs_K + self.lo, episodes_K, runner.returns_RE[runs_K, episodes_K],
                          runner.lengths_RE[runs_K, episodes_K], runner.epsilon_RE[runs_K, episodes_K],
                          runner.env_steps_RE[runs_K, episodes_K]))

    def on_runs_failed(self, runner, runs) -> None:
        _send(self.conn, ("failed", {int(k) + self.lo: runner.failed[int(k)] for k in runs}))


class _Requests(Callback):
    """Answers the main process's checkpoint requests at an episode end (last in the list, so
    the state includes what the other callbacks did at that episode end), and keeps the
    runner's last state when the loop ends, before the runner closes its env: the whole
    checkpoint state where the env can snapshot itself, else the per-run arrays."""

    def __init__(self, conn: Connection, requests: Connection):
        self.conn, self.requests = conn, requests
        self.final: Optional[dict] = None

    def on_end(self, runner) -> None:
        if hasattr(runner.env, "get_state") and hasattr(runner.env, "set_state"):
            self.final = runner.checkpoint_state()
        else:
            self.final = {name: getattr(runner, name).copy() for name in PER_RUN}

    def on_episodes(self, runner, runs_K, episodes_K) -> None:
        while self.requests.poll():
            if pickle.loads(self.requests.recv_bytes()) == "checkpoint":
                _send(self.conn, ("checkpoint", runner.checkpoint_state()))


def _train_shard(cfg: Any, lo: int, hi: int, conn: Connection, requests: Connection, restore: Optional[dict],
                 build: Callable, make_periodic: Callable) -> None:
    """A shard process: trains runs ``[lo, hi)`` (from ``restore``, a checkpoint's part, if
    given) and sends its result (see the module docstring)."""
    import torch

    sub = shard_config(cfg, lo, hi)
    built = build(sub)
    periodic = make_periodic(sub, built, lambda check, count, returns_RM: _send(conn, ("check", check, count, returns_RM)))
    answers = _Requests(conn, requests)
    callbacks = [cb for cb in (_Relay(conn, lo), periodic, answers) if cb is not None]
    runner = Runner(env=built.env, agent=built.agent, schedule=built.schedule, episodes=sub.runner.episodes,
                    steps=sub.runner.steps, seeds=built.seeds, env_seeds=built.env_seeds, callbacks=callbacks,
                    on_divergence=sub.runner.on_divergence, first_run=lo)
    if restore is not None:
        runner.restore(restore)
    quantity = None
    try:
        result = runner.run()
    except DivergenceError as exc:
        if sub.runner.on_divergence != "stop_run":
            raise
        # every run of this shard stopped: the experiment goes on while another shard's runs play
        quantity, result = exc.quantity, runner.result()
    if hasattr(built.agent, "close"):
        built.agent.close()
    state = {name: (v.detach().cpu() if isinstance(v, torch.Tensor) else v)
             for name, v in built.agent.state_dict().items()}
    # the last state: the per-run arrays, and for a checkpoint after this (the main process's at_end one)
    _send(conn, ("done", result, state, periodic.state_dict() if periodic is not None else None, answers.final,
                 quantity))


def _shard_main(cfg: Any, lo: int, hi: int, conn: Connection, requests: Connection, restore: Optional[dict],
                build: Callable, make_periodic: Callable) -> None:
    """Entry of a forked shard: Ctrl-C and SIGTERM are the main process's to handle (it stops
    the shards); any exception goes back to it as text, a divergence with its runs."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    code = 0
    try:
        import torch

        torch.set_num_threads(1)  # one core per shard: the cores go to processes
        _train_shard(cfg, lo, hi, conn, requests, restore, build, make_periodic)
    except DivergenceError as exc:
        code = 1
        _send(conn, ("diverged", [k + lo for k in exc.runs], exc.quantity, exc.episodes))
    except BaseException:  # noqa: BLE001 - reported to the main process, which raises it
        code = 1
        _send(conn, ("error", traceback.format_exc()))
    finally:
        conn.close()
        # leave without the inherited atexit handlers and finalizers (the main process's MLflow
        # client, its helpers): they belong to the main process
        os._exit(code)


# ----------------------------------------------------------------- in the main process
PER_RUN = ("returns_RE", "lengths_RE", "epsilon_RE", "env_steps_RE", "episodes_R", "steps_R", "live_R", "learning_R")


def put_runs(arrays: dict[str, np.ndarray], lo: int, hi: int, state: dict) -> dict[str, np.ndarray]:
    """``arrays`` (the :data:`PER_RUN` arrays of all runs) with rows ``[lo, hi)`` from a shard's
    runner state; the per-episode ones widened first where the shard's are wider (a step
    budget's grow), padded as the runner pads them (NaN returns and epsilons, zero counts)."""
    out = dict(arrays)
    for name in PER_RUN:
        value, target = np.asarray(state[name]), out[name]
        if value.ndim == 2 and value.shape[1] > target.shape[1]:
            fill = np.nan if target.dtype.kind == "f" else 0
            target = np.pad(target, ((0, 0), (0, value.shape[1] - target.shape[1])), constant_values=fill)
        target = target.copy() if target is arrays[name] else target
        if value.ndim == 2:
            target[lo:hi, : value.shape[1]] = value
        else:
            target[lo:hi] = value
        out[name] = target
    return out


class ShardedRunner(Runner):
    """A full-width :class:`Runner` whose runs train in shard processes (see the module docstring).

    Its callbacks are the ones that look at all runs (MLflow, progress, pruning, the
    checkpoint); ``periodic`` is the experiment's :class:`EvalCallback`, not among them (the
    checks run in the shards): it logs the merged checks and, at the end, holds the shards'
    scores and best agents. ``build`` and ``make_periodic`` are how a shard builds its env,
    agent and checks, as the experiment does (passed in, so this module does not import it)."""

    def __init__(self, *, cfg: Any, periodic: Optional[EvalCallback], build: Callable, make_periodic: Callable,
                 **runner_args: Any):
        super().__init__(**runner_args)
        self.cfg, self.periodic, self.build, self.make_periodic = cfg, periodic, build, make_periodic
        self.bounds = shard_bounds(len(self.seeds), cfg.runner.shards)
        self._restored: Optional[list[dict]] = None  # each shard's part of the checkpoint restored
        self._checks: dict[int, dict[int, np.ndarray]] = {}  # check -> shard -> its runs' returns
        self._done: dict[int, tuple] = {}  # shard -> its "done" message
        self._conns: dict[Connection, int] = {}  # reading end -> shard
        self._requests: list[Connection] = []  # writing ends, one per shard
        self._procs: list = []
        self._held: list[tuple[int, tuple]] = []  # messages that came while a checkpoint was being taken
        self._said_done: set[int] = set()  # shards whose "done" has been read

    # ------------------------------------------------------------ the loop
    def run(self) -> RunResult:
        import torch

        threads = torch.get_num_threads()
        torch.set_num_threads(1)  # fork with one thread (as UpdatePool does); this process only waits meanwhile
        self._start = time.perf_counter()
        self._fork()
        self.callbacks.on_start(self)
        try:
            while len(self._done) < len(self.bounds):
                if self.stop_requested is not None:
                    raise Interrupted(self.stop_requested, self.callbacks.on_interrupt(self))
                # messages held while a checkpoint was taken come first
                messages, self._held = (self._held, []) if self._held else (self._read(), [])
                for i, message in messages:
                    self._handle(i, message)
        except BaseException:
            for p in self._procs:
                if p.is_alive():
                    p.kill()
            raise
        finally:
            self.callbacks.on_end(self)
            for p in self._procs:
                p.join(timeout=10)
            self.env.close()
            torch.set_num_threads(threads)  # the greedy evaluation after training runs as without shards
        self.elapsed_s, self._start = self.elapsed(), None
        return self._merge()

    def _fork(self) -> None:
        import torch.multiprocessing

        ctx = torch.multiprocessing.get_context("fork")
        for i, (lo, hi) in enumerate(self.bounds):
            read, write = ctx.Pipe(duplex=False)
            ask, asked = ctx.Pipe(duplex=False)
            restore = self._restored[i] if self._restored is not None else None
            p = ctx.Process(target=_shard_main, name=f"rl-lab-shard-{i}", daemon=True,
                            args=(self.cfg, lo, hi, write, ask, restore, self.build, self.make_periodic))
            p.start()
            write.close()
            ask.close()
            self._procs.append(p)
            self._conns[read] = i
            self._requests.append(asked)
        log.info("%d runs in %d shard processes: runs %s", len(self.seeds), len(self.bounds),
                 ", ".join(f"{lo}-{hi - 1}" for lo, hi in self.bounds))

    def _read(self) -> list[tuple[int, tuple]]:
        """The messages that came from the shards within _POLL_S, in order per shard."""
        out = []
        for conn in wait(list(self._conns), timeout=_POLL_S):
            i = self._conns[conn]
            try:
                message = pickle.loads(conn.recv_bytes())
            except EOFError:
                del self._conns[conn]
                if i not in self._said_done:
                    self._procs[i].join(timeout=5)
                    lo, hi = self.bounds[i]
                    raise RuntimeError(f"shard {i} (runs {lo}-{hi - 1}) exited with code {self._procs[i].exitcode} "
                                       "before it finished") from None
                continue
            if message[0] == "done":
                self._said_done.add(i)
            out.append((i, message))
        return out

    def _handle(self, i: int, message: tuple) -> None:
        kind, *body = message
        if kind == "episodes":
            self._episodes(*body)
        elif kind == "failed":
            (why,) = body
            self.failed.update(why)
            self.live_R[list(why)] = False
            self.callbacks.on_runs_failed(self, list(why))
        elif kind == "check":
            self._checks.setdefault(body[0], {})[i] = body[2]
            self._flush_checks()
        elif kind == "done":
            self._done[i] = tuple(body)
            self._flush_checks()
        elif kind == "diverged":
            raise DivergenceError(*body)
        elif kind == "error":
            lo, hi = self.bounds[i]
            raise RuntimeError(f"shard {i} (runs {lo}-{hi - 1}) failed:\n{body[0]}")

    def _episodes(self, runs_K, episodes_K, returns_K, lengths_K, epsilon_K, env_steps_K) -> None:
        while episodes_K.max() >= self.returns_RE.shape[1]:
            self._grow()
        self.returns_RE[runs_K, episodes_K] = returns_K
        self.lengths_RE[runs_K, episodes_K] = lengths_K
        self.epsilon_RE[runs_K, episodes_K] = epsilon_K
        self.env_steps_RE[runs_K, episodes_K] = env_steps_K
        self.episodes_R[runs_K] = episodes_K + 1
        self.steps_R[runs_K] = env_steps_K
        if self.episodes is not None:
            self.live_R[runs_K] = self.episodes_R[runs_K] < self.episodes
        self.callbacks.on_episodes(self, runs_K, episodes_K)

    def _flush_checks(self) -> None:
        """Logs (``periodic.on_check``) each check once every shard has it or has finished, in order."""
        if self.periodic is None or self.periodic.on_check is None:
            return
        for check in sorted(self._checks):
            have = self._checks[check]
            if not all(i in have or i in self._done for i in range(len(self.bounds))):
                return
            returns_RM = np.full((len(self.seeds), self.periodic.episodes), np.nan)
            for i, rows in have.items():
                lo, hi = self.bounds[i]
                returns_RM[lo:hi] = rows
            self.periodic.on_check(check, (check + 1) * self.periodic.every, returns_RM)
            del self._checks[check]

    # ------------------------------------------------------------ the end
    def _merge(self) -> RunResult:
        """The shards' final results, agent states and check scores, as this runner's."""
        template = self.agent.state_dict()
        rows = []
        for i, (lo, hi) in enumerate(self.bounds):
            result, state, periodic_state, final, _ = self._done[i]
            self._set_runs(lo, hi, final)
            self.vector_steps += result.vector_steps
            self.failed.update({k + lo: why for k, why in result.failed.items()})
            rows += [run_rows(state, j, hi - lo) for j in range(hi - lo)]
            if self.periodic is not None:
                self._merge_periodic(lo, hi, periodic_state)
        if len(self.failed) == len(self.seeds):  # as the runner does when its last run stops
            quantity = next(q for *_, q in self._done.values() if q is not None)
            raise DivergenceError(sorted(self.failed), quantity, [int(self.episodes_R[k]) for k in sorted(self.failed)])
        self.agent.load_state_dict(stack_rows(rows, template))
        return self.result()

    def _set_runs(self, lo: int, hi: int, state: dict) -> None:
        """Runs ``[lo, hi)`` of the per-run arrays from a shard's runner state."""
        for name, value in put_runs({name: getattr(self, name) for name in PER_RUN}, lo, hi, state).items():
            setattr(self, name, value)

    def _merge_periodic(self, lo: int, hi: int, st: dict[str, Any]) -> None:
        p = self.periodic
        for name in ("scores_RC", "best_score_R", "best_check_R", "frozen_R", "frozen_check_R",
                     "frozen_episode_R", "episodes_R"):
            getattr(p, name)[lo:hi] = np.asarray(st[name])
        p.best_rows[lo:hi] = [r or None for r in st["best_rows"]]

    # ------------------------------------------------------------ checkpoints
    def checkpoint_state(self) -> dict:
        """Every shard's runner state (taken at its next episode end; a finished shard's last
        one) and the merged per-run arrays, the callbacks' state and the loop's counters."""
        parts = self._shard_states()
        state = {"shards": parts, "vector_steps": self.vector_steps, "elapsed_s": self.elapsed(),
                 "failed": [[k, why] for k, why in self.failed.items()], "callbacks": self.callbacks.state_dict()}
        arrays = {name: getattr(self, name).copy() for name in PER_RUN}
        for (lo, hi), part in zip(self.bounds, parts):
            arrays = put_runs(arrays, lo, hi, part)
        return {**state, **arrays}

    def _shard_states(self) -> list[dict]:
        """Asks the shards still training for their state; other messages are held until it is taken."""
        waiting = set(range(len(self.bounds))) - set(self._done)
        for i in waiting:
            self._requests[i].send_bytes(pickle.dumps("checkpoint"))
        parts: dict[int, dict] = {i: self._done[i][3] for i in self._done}
        while waiting:
            for i, message in self._read():
                if message[0] == "checkpoint" and i in waiting:
                    parts[i] = message[1]
                    waiting.discard(i)
                elif message[0] == "done" and i in waiting:
                    parts[i] = message[4]  # it finished before it saw the request
                    waiting.discard(i)
                    self._held.append((i, message))
                elif message[0] != "checkpoint":
                    self._held.append((i, message))
        return [parts[i] for i in range(len(self.bounds))]

    def restore(self, state: dict) -> None:
        """Continue from :meth:`checkpoint_state`: the per-run arrays here, each shard's part for it."""
        for name in PER_RUN:
            setattr(self, name, np.array(state[name], dtype=getattr(self, name).dtype))
        self._restored = list(state["shards"])
        self.vector_steps = int(state["vector_steps"])
        self.elapsed_s = float(state["elapsed_s"])
        self.failed = {int(k): why for k, why in state.get("failed", [])}
        self.callbacks.load_state_dict(state.get("callbacks", {}))


def sharded(cfg: Any) -> bool:
    """Whether this experiment trains in shard processes (``runner.shards`` > 1)."""
    return cfg.runner.shards is not None and cfg.runner.shards > 1


def shard_count(cfg: Any, cores: int | None) -> tuple[int, str]:
    """``runner.shards`` as a number, and why (for the log): a given number as it is; ``null``
    (auto) one shard per core of the job, at most ``runs // 2``, and 1 where shards would
    change something: a GPU agent, ``runner.callbacks`` (they expect the runner that steps),
    ``runner.stop_learning_at`` (its check timing depends on the batch). ``cores`` is read only
    by auto."""
    from rl_lab.config import ConfigError

    rc = cfg.runner
    device = getattr(cfg.agent, "device", "cpu")
    if rc.shards is not None:
        if rc.shards > 1 and device != "cpu":
            raise ConfigError(f"runner.shards={rc.shards} forks CPU processes; with agent.device={device} "
                              "use runner.shards=1")
        return rc.shards, "runner.shards"
    for reason, applies in ((f"agent.device={device}", device != "cpu"), ("runner.callbacks", bool(rc.callbacks)),
                            ("runner.stop_learning_at", rc.stop_learning_at is not None)):
        if applies:
            return 1, f"auto, 1 with {reason}"
    n = min(cores, rc.runs // 2)
    return (n, f"auto, {cores} cores") if n >= 2 else (1, f"auto, {cores} core(s) and {rc.runs} runs")
