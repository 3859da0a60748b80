"""Periodic evaluation during training, best-agent selection and early stopping.

:class:`EvalCallback` is Stable-Baselines3's ``EvalCallback`` for R runs at
once. Every ``every`` episodes of a run, that run's agent state is
snapshotted (the ``state_dict`` rows of that run). Runs reach the same
episode count at different steps of the lockstep loop, so snapshots wait and
are evaluated together, up to R at a time, as one batch (a second agent
instance holding the snapshots in its rows, M greedy episodes on fresh seeds
of each run and check); a snapshot never waits past its run's next check (see
:meth:`EvalCallback.evaluate_ready`). A run's best snapshot by mean return is
kept, like SB3's ``best_model``.

With ``stop_at`` (``runner.stop_learning_at``), a run whose check averages at
least that stops learning (``runner.learning_R[k] = False``), and its live
state is set back to the snapshot that scored, as Keras' ``EarlyStopping``
restores its best weights; SB3's ``StopTrainingOnRewardThreshold`` stops a
whole training the same way. The run plays on with its exploration, so its
curve continues.

With ``epsilon`` (``runner.eval_epsilon``) > 0 the checks play epsilon-greedy
on their own streams: a snapshot is then scored the way the training curve
will see it once it stops learning; a greedy check only shows an agent is
perfect without the noise.

Run k's snapshots, seeds and scores depend only on run k, so periodic
evaluation keeps the batch invariance of the runner.
"""

from __future__ import annotations

from typing import Any, Callable, Optional

import numpy as np

from rl_lab.agents.base import run_rows, stack_rows
from rl_lab.callbacks.base import Callback
from rl_lab.seeding import check_explore_rngs, check_seeds


class EvalCallback(Callback):
    """Checks every ``every`` episodes of a run, ``episodes`` episodes each (see the module)."""

    def __init__(
        self,
        *,
        agent: Any,
        make_eval_agent: Callable[[], Any],
        make_env: Callable[[], Any],
        play: Callable[..., Any],
        seeds: np.ndarray,
        every: int,
        episodes: int,
        total_episodes: int,
        on_check: Optional[Callable[[int, int, np.ndarray], None]] = None,
        stop_at: Optional[float] = None,
        epsilon: float = 0.0,
    ):
        self.agent, self.make_eval_agent, self.make_env = agent, make_eval_agent, make_env
        # the greedy episodes of an agent (rl_lab.runner.evaluate, handed in: the loop calls callbacks,
        # a callback does not import the loop)
        self.play = play
        self.seeds = np.asarray(seeds)
        self.every, self.episodes = every, episodes
        self.n_checks = total_episodes // every
        self.on_check = on_check  # (check index, episode count, returns_RM) -> None, e.g. MLflow
        runs = len(self.seeds)
        self.scores_RC = np.full((runs, self.n_checks), np.nan)  # mean greedy return per run and check
        self.best_score_R = np.full(runs, -np.inf)
        self.best_check_R = np.full(runs, -1)
        self.best_rows: list[Optional[dict[str, Any]]] = [None] * runs
        self.pending: dict[int, dict[int, dict[str, Any]]] = {}  # check -> run -> rows
        self.stop_at = stop_at
        self.epsilon = epsilon  # exploration during the checks (0: greedy)
        self.frozen_R = np.zeros(runs, dtype=bool)  # stopped learning (stop_at reached)
        self.frozen_check_R = np.full(runs, -1)  # the check that stopped it
        self.frozen_episode_R = np.full(runs, -1)  # the run's episodes when that check was scored
        self.episodes_R = np.zeros(runs, dtype=np.int64)  # episodes each run has finished
        self._returns: dict[int, dict[int, np.ndarray]] = {}  # check -> run -> returns, until all runs have one
        self._eval_agent = None
        self._runner = None  # bound at on_start; frozen runs stop learning there

    # ------------------------------------------------------------ runner hooks
    def on_start(self, runner) -> None:
        self._runner = runner
        runner.learning_R &= ~self.frozen_R  # a resumed run that had stopped learning stays stopped

    def on_episodes(self, runner, runs_K, episodes_K) -> None:
        self.episodes_finished(runs_K, episodes_K + 1, runner.failed_R)

    def on_runs_failed(self, runner, runs) -> None:
        self.evaluate_ready(runner.failed_R)  # checks that waited for these runs can go ahead

    def state_dict(self) -> dict[str, Any]:
        return {
            "scores_RC": self.scores_RC.copy(), "best_score_R": self.best_score_R.copy(),
            "best_check_R": self.best_check_R.copy(),
            "best_rows": [r if r is not None else {} for r in self.best_rows],
            "pending": [[c, [[k, rows] for k, rows in have.items()]] for c, have in self.pending.items()],
            "frozen_R": self.frozen_R.copy(), "frozen_check_R": self.frozen_check_R.copy(),
            "frozen_episode_R": self.frozen_episode_R.copy(), "episodes_R": self.episodes_R.copy(),
            "returns": [[c, [[k, r] for k, r in have.items()]] for c, have in self._returns.items()],
        }

    def load_state_dict(self, st: dict[str, Any]) -> None:
        self.scores_RC = np.array(st["scores_RC"])
        self.best_score_R = np.array(st["best_score_R"])
        self.best_check_R = np.array(st["best_check_R"])
        self.best_rows = [r or None for r in st["best_rows"]]
        self.pending = {int(c): {int(k): rows for k, rows in have} for c, have in st["pending"]}
        self.frozen_R = np.array(st["frozen_R"], dtype=bool)
        self.frozen_check_R = np.array(st["frozen_check_R"])
        self.frozen_episode_R = np.array(st["frozen_episode_R"])
        self.episodes_R = np.array(st["episodes_R"], dtype=np.int64)
        self._returns = {int(c): {int(k): np.asarray(r) for k, r in have} for c, have in st["returns"]}

    # ------------------------------------------------------------ checks
    def episodes_finished(self, runs: np.ndarray, counts: np.ndarray, skip_R: np.ndarray) -> None:
        """Runs ``runs`` have now finished ``counts`` episodes (``skip_R``: failed runs)."""
        self.episodes_R[runs] = counts
        due = [(int(k), int(c) // self.every - 1) for k, c in zip(runs, counts) if c % self.every == 0]
        if not due:
            return
        state = self.agent.state_dict()
        for k, check in due:
            if check < self.n_checks:
                self.pending.setdefault(check, {})[k] = run_rows(state, k, len(self.seeds))
        self.evaluate_ready(skip_R)

    def evaluate_ready(self, skip_R: np.ndarray) -> None:
        """Evaluate the pending snapshots once it is worth a batch (``skip_R``: failed runs).

        That is when a check point has every run's snapshot (or score), when R snapshots
        wait, or when a run reaches its next check with the last one still pending. The
        last rule bounds the delay to one check interval of the run's own episodes: runs
        go at different speeds (a run of 500-step episodes is slow in episodes), and a
        check that waited for the slowest run would let a fast run learn on, unchecked,
        for many of its episodes before ``stop_at`` could stop it.
        """
        per_run = np.zeros(len(self.seeds), dtype=np.int64)
        for have in self.pending.values():
            for k in have:
                per_run[k] += 1
        if not per_run.any() or not (self._a_check_is_complete(skip_R) or per_run.sum() >= len(self.seeds)
                                     or per_run.max() >= 2):
            return
        # any snapshots share a batch: a row's score depends only on its own snapshot and seeds
        items = sorted((check, k) for check, have in self.pending.items() for k in have)
        template = self.agent.state_dict()
        for i in range(0, len(items), len(self.seeds)):
            self._evaluate_chunk(items[i : i + len(self.seeds)], template)
        self.pending = {}
        self._report_complete_checks(skip_R)

    def _a_check_is_complete(self, skip_R: np.ndarray) -> bool:
        return any(all(k in have or skip_R[k] or np.isfinite(self.scores_RC[k, check]) for k in range(len(self.seeds)))
                   for check, have in self.pending.items())

    def _evaluate_chunk(self, chunk: list[tuple[int, int]], template: dict[str, Any]) -> None:
        """Scores up to R pending (check, run) snapshots as one batch of the eval agent."""
        rows = [self.pending[c][k] for c, k in chunk]
        pad = len(self.seeds) - len(chunk)  # unused rows repeat the first: lockstep cost is the longest row
        if self._eval_agent is None:
            self._eval_agent = self.make_eval_agent()
        self._eval_agent.load_state_dict(stack_rows(rows + [rows[0]] * pad, template))
        padded = chunk + [chunk[0]] * pad
        checks = [c for c, _ in padded]
        seeds = np.array([self.seeds[k] for _, k in padded])
        result = self.play(self._eval_agent, self.make_env(), episodes=self.episodes,
                          env_seeds=check_seeds(seeds, checks), seeds=seeds, epsilon=self.epsilon,
                          explore_rngs=check_explore_rngs(seeds, checks) if self.epsilon > 0 else None)
        for j, (c, k) in enumerate(chunk):  # in check order, so ties keep the earlier snapshot
            self._record(c, k, result.returns_RE[j])

    def _report_complete_checks(self, skip_R: np.ndarray) -> None:
        """``on_check`` (MLflow) gets a check once every live run has its score."""
        runs = len(self.seeds)
        for check in sorted(self._returns):
            have = self._returns[check]
            if all(k in have or skip_R[k] for k in range(runs)):
                if self.on_check is not None:
                    returns_RM = np.full((runs, self.episodes), np.nan)
                    for k, returns_M in have.items():
                        if not skip_R[k]:
                            returns_RM[k] = returns_M
                    self.on_check(check, (check + 1) * self.every, returns_RM)
                del self._returns[check]

    def _record(self, check: int, k: int, returns_M: np.ndarray) -> None:
        score = float(np.mean(returns_M))
        self.scores_RC[k, check] = score
        self._returns.setdefault(check, {})[k] = np.asarray(returns_M, dtype=float)
        rows = self.pending[check][k]
        if score > self.best_score_R[k]:
            self.best_score_R[k], self.best_check_R[k] = score, check
            self.best_rows[k] = rows
        if self.stop_at is not None and not self.frozen_R[k] and score >= self.stop_at:
            self._freeze(k, rows, check)

    def _freeze(self, k: int, rows: dict[str, Any], check: int) -> None:
        """Run k stops learning; its live state goes back to this check's snapshot (it went
        on learning until the check was scored), the other runs' state is left as it is."""
        current = self.agent.state_dict()
        n = len(self.seeds)
        all_rows = [rows if j == k else run_rows(current, j, n) for j in range(n)]
        self.agent.load_state_dict(stack_rows(all_rows, current))
        self.frozen_R[k] = True
        if self._runner is not None:
            self._runner.learning_R[k] = False
        self.frozen_check_R[k] = check
        self.frozen_episode_R[k] = self.episodes_R[k]

    def best_state(self) -> dict[str, Any]:
        """Full-batch state with each run's best snapshot (its final state where it has none)."""
        template = self.agent.state_dict()
        runs = len(self.seeds)
        rows = [self.best_rows[k] or run_rows(template, k, runs) for k in range(runs)]
        return stack_rows(rows, template)
