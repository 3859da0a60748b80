"""Greedy evaluation during training, and best-agent selection per run.

Every ``every`` episodes of a run, its agent state is snapshotted (the
``state_dict`` rows of that run). Runs reach the same episode count at
different steps of the lockstep loop, so the snapshots of one check point
wait until every live run has one; then all are evaluated together as one
batch (a second agent instance holding the snapshots, M greedy episodes on
fresh per-check seeds). A run's best snapshot by mean greedy return is kept,
like Stable-Baselines3's EvalCallback keeps ``best_model``.

With ``stop_at`` (``runner.stop_learning_at``), a run whose check averages at
least that stops learning (``frozen_R``; the runner stops passing it to
``learn``), and its live state is set back to the snapshot that scored, as
Keras' EarlyStopping restores its best weights; SB3's
StopTrainingOnRewardThreshold stops a whole training the same way. The run
plays on with its exploration, so its curve continues.

Run k's snapshots, seeds and scores depend only on run k, so periodic
evaluation keeps the batch invariance of the runner.
"""

from __future__ import annotations

from typing import Any, Callable, Optional

import numpy as np


def check_seeds(seeds: np.ndarray, check: int) -> list[int]:
    """Env seeds of check point ``check``: a SeedSequence branch no other stream uses."""
    return [int(np.random.SeedSequence(int(s), spawn_key=(3, check)).generate_state(1)[0]) for s in seeds]


def run_rows(state: dict[str, Any], k: int, runs: int) -> dict[str, Any]:
    """Run k's slice of every run-axis array (numpy or torch) in a state dict (copies)."""
    return {name: (v[k].clone() if hasattr(v, "clone") else np.array(v[k]))
            for name, v in state.items() if _is_run_array(v, runs)}


def _is_run_array(v: Any, runs: int) -> bool:
    return hasattr(v, "shape") and len(v.shape) >= 1 and v.shape[0] == runs


def stack_rows(rows: list[dict[str, Any]], template: dict[str, Any]) -> dict[str, Any]:
    """Full-batch state from per-run rows; entries that are not per-run come from ``template``."""
    out = dict(template)
    for name in rows[0]:
        values = [r[name] for r in rows]
        if hasattr(values[0], "clone"):  # torch tensors stay tensors
            import torch

            out[name] = torch.stack(values)
        else:
            out[name] = np.stack([np.asarray(v) for v in values])
    return out


class PeriodicEval:
    def __init__(
        self,
        *,
        agent: Any,
        make_eval_agent: Callable[[], Any],
        make_env: Callable[[], Any],
        seeds: np.ndarray,
        every: int,
        episodes: int,
        total_episodes: int,
        on_check: Optional[Callable[[int, int, np.ndarray], None]] = None,
        stop_at: Optional[float] = None,
    ):
        self.agent, self.make_eval_agent, self.make_env = agent, make_eval_agent, make_env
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
        self.frozen_R = np.zeros(runs, dtype=bool)  # stopped learning (stop_at reached)
        self.frozen_check_R = np.full(runs, -1)  # the check that stopped it
        self._eval_agent = None

    def on_episodes(self, runs: np.ndarray, counts: np.ndarray, live_or_failed: np.ndarray) -> None:
        """Runner hook: runs ``runs`` have now finished ``counts`` episodes."""
        due = [(int(k), int(c) // self.every - 1) for k, c in zip(runs, counts) if c % self.every == 0]
        if not due:
            return
        state = self.agent.state_dict()
        for k, check in due:
            if check < self.n_checks:
                self.pending.setdefault(check, {})[k] = run_rows(state, k, len(self.seeds))
        self.evaluate_ready(live_or_failed)

    def evaluate_ready(self, skip_R: np.ndarray) -> None:
        """Evaluate every check point whose snapshots are complete (``skip_R``: failed runs)."""
        runs = len(self.seeds)
        for check in sorted(self.pending):
            have = self.pending[check]
            if any(k not in have and not skip_R[k] for k in range(runs)):
                continue
            template = self.agent.state_dict()
            rows = [have.get(k) or run_rows(template, k, runs) for k in range(runs)]
            if self._eval_agent is None:
                self._eval_agent = self.make_eval_agent()
            self._eval_agent.load_state_dict(stack_rows(rows, template))
            from rl_lab.runner import evaluate

            result = evaluate(self._eval_agent, self.make_env(), episodes=self.episodes,
                              env_seeds=check_seeds(self.seeds, check), seeds=self.seeds)
            mean_R = result.returns_RE.mean(axis=1)
            freeze = []
            for k in have:
                self.scores_RC[k, check] = mean_R[k]
                if mean_R[k] > self.best_score_R[k]:  # ties keep the earlier snapshot
                    self.best_score_R[k], self.best_check_R[k] = mean_R[k], check
                    self.best_rows[k] = have[k]
                if self.stop_at is not None and not self.frozen_R[k] and mean_R[k] >= self.stop_at:
                    freeze.append(k)
            if freeze:
                self._freeze(freeze, have, check)
            if self.on_check is not None:
                self.on_check(check, (check + 1) * self.every, np.where(skip_R[:, None], np.nan, result.returns_RE))
            del self.pending[check]

    def _freeze(self, runs: list[int], have: dict[int, dict[str, Any]], check: int) -> None:
        """Runs ``runs`` stop learning; their live state goes back to this check's snapshot
        (the run went on learning while slower runs reached the check), the other runs'
        state is loaded back as it is."""
        current = self.agent.state_dict()
        n = len(self.seeds)
        rows = [have[k] if k in runs else run_rows(current, k, n) for k in range(n)]
        self.agent.load_state_dict(stack_rows(rows, current))
        self.frozen_R[runs] = True
        self.frozen_check_R[runs] = check

    def best_state(self) -> dict[str, Any]:
        """Full-batch state with each run's best snapshot (its final state where it has none)."""
        template = self.agent.state_dict()
        runs = len(self.seeds)
        rows = [self.best_rows[k] or run_rows(template, k, runs) for k in range(runs)]
        return stack_rows(rows, template)

    def state(self) -> dict[str, Any]:
        return {
            "scores_RC": self.scores_RC.copy(), "best_score_R": self.best_score_R.copy(),
            "best_check_R": self.best_check_R.copy(),
            "best_rows": [r if r is not None else {} for r in self.best_rows],
            "pending": [[c, [[k, rows] for k, rows in have.items()]] for c, have in self.pending.items()],
            "frozen_R": self.frozen_R.copy(), "frozen_check_R": self.frozen_check_R.copy(),
        }

    def load_state(self, st: dict[str, Any]) -> None:
        self.scores_RC = np.array(st["scores_RC"])
        self.best_score_R = np.array(st["best_score_R"])
        self.best_check_R = np.array(st["best_check_R"])
        self.best_rows = [r or None for r in st["best_rows"]]
        self.pending = {int(c): {int(k): rows for k, rows in have} for c, have in st["pending"]}
        if "frozen_R" in st:
            self.frozen_R = np.array(st["frozen_R"], dtype=bool)
            self.frozen_check_R = np.array(st["frozen_check_R"])
