"""The one training loop every agent goes through.

All R runs of an experiment advance in lockstep: one vector env with one
sub-env per run, one batched ``act`` and one batched ``learn`` per step. The
runner, not the agent, owns stepping, episode accounting and the epsilon
schedule; everything else (evaluation, checkpoints, logging, progress) hooks
in as callbacks (:mod:`rl_lab.callbacks`).

Gymnasium 1.x vector envs autoreset on the *next* step: after sub-env k
reports terminated or truncated, the following ``step`` ignores k's action and
returns its reset observation. That step is not a transition: it is masked
out of ``learn``, of the step counters and of the episode's return. A run that
has finished its budget keeps being stepped (the batch has a fixed shape) but
is masked the same way. The budget is per run: ``episodes`` (a run logs exactly
E episodes) or ``steps`` (a run takes exactly N transitions; the episode still
running at its N-th is cut off and not logged, as Stable-Baselines3's
``Monitor`` logs only finished episodes).
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import signal
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Optional, Protocol

import numpy as np
from gymnasium.spaces import Box, Discrete

from rl_lab.agents.base import Agent, DivergenceError, Transitions, UniformStreams
from rl_lab.agents.value_based import explore
from rl_lab.callbacks.base import Callback, CallbackList
from rl_lab.stops import StoppedOnPurpose

log = logging.getLogger(__name__)


@dataclass
class RunResult:
    """Per-episode results of R runs. With an episode budget every run has E episodes;
    with a step budget run k has ``episodes_R[k]`` and the rows are NaN (0 for the
    integer arrays) past that."""

    seeds: np.ndarray  # (R,) run seeds
    returns_RE: np.ndarray  # (R, E) undiscounted episode returns
    lengths_RE: np.ndarray  # (R, E) episode lengths in steps
    epsilon_RE: np.ndarray  # (R, E) epsilon at the episode's last step
    env_steps: int  # transitions over all runs (autoreset and finished-run steps excluded)
    vector_steps: int  # calls to the vector env's step
    wall_time_s: float  # time in the training loop
    failed: dict = dataclasses.field(default_factory=dict)  # run index -> why it was stopped (divergence)
    env_steps_RE: np.ndarray | None = None  # (R, E) the run's transitions so far when the episode ended
    episodes_R: np.ndarray | None = None  # (R,) finished episodes per run (None: all E)

    def __post_init__(self) -> None:
        if self.episodes_R is None:
            self.episodes_R = np.full(len(self.seeds), self.returns_RE.shape[1], dtype=np.int64)
        if self.env_steps_RE is None:
            self.env_steps_RE = np.cumsum(self.lengths_RE, axis=1)

    def last_means(self, window: int) -> np.ndarray:
        """Each run's mean return over its last ``window`` finished episodes (NaN: none)."""
        out = np.full(len(self.seeds), np.nan)
        for k, n in enumerate(self.episodes_R):
            if n > 0:
                out[k] = self.returns_RE[k, max(0, n - window) : n].mean()
        return out

    @property
    def ok_R(self) -> np.ndarray:
        """Runs that completed (not stopped by a divergence)."""
        ok = np.ones(len(self.seeds), dtype=bool)
        ok[list(self.failed)] = False
        return ok

    def completed(self) -> "RunResult":
        """The same result restricted to the runs that completed."""
        ok = self.ok_R
        return dataclasses.replace(self, seeds=self.seeds[ok], returns_RE=self.returns_RE[ok],
                                   lengths_RE=self.lengths_RE[ok], epsilon_RE=self.epsilon_RE[ok],
                                   env_steps_RE=self.env_steps_RE[ok], episodes_R=self.episodes_R[ok])


class Interrupted(StoppedOnPurpose):
    """Training stopped on a signal (SIGTERM from a scheduler, SIGINT from Ctrl-C) after a checkpoint."""

    def __init__(self, signum: int, checkpoint: Optional[str]):
        self.signum, self.checkpoint = signum, checkpoint
        super().__init__(f"stopped by signal {signum}" + (f"; checkpoint at {checkpoint}" if checkpoint else ""))


class Logger(Protocol):
    """Where :meth:`Runner.log_metrics` sends a callback's metrics (the MLflow tracker)."""

    def log_metrics(self, metrics: dict[str, float], step: int) -> None: ...


# ----------------------------------------------------------------- acting
class Training:
    """Acting while training: the agent's epsilon-greedy action at the schedule's
    epsilon (n counts each run's steps or episodes), and the agent learns."""

    learns = True

    def __init__(self, agent: Agent, schedule: Any):
        self.agent, self.schedule = agent, schedule
        self.by_episode = getattr(schedule, "unit", "steps") == "episodes"
        # a policy agent explores through its policy: no schedule, no epsilon recorded (NaN)
        self.uses_epsilon = getattr(agent, "uses_epsilon", True)
        self.no_epsilon_R = np.full(getattr(agent, "num_runs", 1), np.nan)
        # a schedule with ``settled_from``: once every run's n has reached it, epsilon no longer
        # changes, and the last array serves every step after (counts only grow)
        self._settled_from = getattr(schedule, "settled_from", None)
        self._settled_R: Optional[np.ndarray] = None

    def __call__(self, obs_RO: np.ndarray, runner: "Runner") -> tuple[np.ndarray, np.ndarray]:
        epsilon_R = self.epsilon(runner)
        return self.agent.act(obs_RO, epsilon_R), epsilon_R

    def epsilon(self, runner: "Runner") -> np.ndarray:
        """Every run's epsilon for this step (NaN for an agent that explores through its policy)."""
        if not self.uses_epsilon:
            return self.no_epsilon_R
        epsilon_R = self._settled_R
        if epsilon_R is None:
            n_R = runner.episodes_R if self.by_episode else runner.steps_R
            epsilon_R = self.schedule(n_R)
            if self._settled_from is not None and np.minimum.reduce(n_R) >= self._settled_from:
                self._settled_R = epsilon_R
        return epsilon_R

    def all_envs(self, obs_REO: np.ndarray, runner: "Runner") -> tuple[np.ndarray, np.ndarray] | None:
        """Every env's action ``(R, E)`` in one call and the (one) epsilon, for an agent that
        takes them all (``steps_all_envs``) and needs no epsilon; None: act group by group."""
        return None if self.uses_epsilon else (self.agent.act(obs_REO, self.no_epsilon_R), self.no_epsilon_R)


class Evaluation:
    """Acting in evaluation: the agent's greedy action, no learning. With ``epsilon``
    > 0, run k's action is uniformly random with that probability, drawn from
    ``explore_rngs[k]``: the runner's streams, not the agent's, so the agent only
    answers ``greedy`` and any agent can be checked under exploration."""

    learns = False

    def __init__(self, agent: Agent, *, runs: int, action_space: Any = None, epsilon: float = 0.0,
                 explore_rngs: Optional[list[np.random.Generator]] = None):
        self.agent, self.epsilon = agent, float(epsilon)
        self.epsilon_R = np.full(runs, self.epsilon)
        self.explore = None
        if self.epsilon > 0:
            if not isinstance(action_space, Discrete):
                raise ValueError(f"evaluation with epsilon > 0 needs a Discrete action space, got {action_space}")
            if explore_rngs is None or len(explore_rngs) != runs:
                raise ValueError("evaluation with epsilon > 0 needs one explore_rngs generator per run")
            self.n_actions = int(action_space.n)
            self.explore = UniformStreams(explore_rngs, per_step=2)

    def __call__(self, obs_RO: np.ndarray, runner: "Runner") -> tuple[np.ndarray, np.ndarray]:
        action_R = self.agent.greedy(obs_RO)
        if self.explore is None:
            return action_R, self.epsilon_R
        return explore(action_R, self.epsilon, self.explore.next(), self.n_actions), self.epsilon_R

    def all_envs(self, obs_REO: np.ndarray, runner: "Runner") -> tuple[np.ndarray, np.ndarray] | None:
        return (self.agent.greedy(obs_REO), self.epsilon_R) if self.explore is None else None


# ----------------------------------------------------------------- runner
class Runner:
    """Trains R runs of ``agent`` on the vector ``env`` for ``episodes`` episodes or
    ``steps`` transitions each (exactly one of the two budgets).

    The loop's state (counters, the current observations, the results so far)
    lives on the runner, so :meth:`checkpoint_state` can capture it between
    two steps and :meth:`restore` can continue from it, bit for bit.
    ``acting`` is :class:`Training` (the default) or :class:`Evaluation`.
    """

    _LOOP_ARRAYS = ("returns_RE", "lengths_RE", "epsilon_RE", "env_steps_RE", "obs_NO", "episodes_R", "steps_R",
                    "ep_return_N", "ep_length_N", "live_R", "autoreset_N", "learning_R")

    def __init__(self, *, env, agent: Agent, schedule: Any, episodes: Optional[int], seeds: np.ndarray,
                 env_seeds: list[int], steps: Optional[int] = None, callbacks: Iterable[Callback] = (),
                 on_divergence: str = "stop_experiment", acting: Any = None, logger: Optional[Logger] = None,
                 first_run: int = 0):
        if (episodes is None) == (steps is None):
            raise ValueError(f"give exactly one budget: episodes={episodes}, steps={steps}")
        self.env, self.agent, self.schedule = env, agent, schedule
        self.episodes, self.steps, self.seeds, self.env_seeds = episodes, steps, np.asarray(seeds), env_seeds
        self.callbacks = CallbackList(callbacks)
        self.on_divergence = on_divergence  # "stop_run": mask a diverged run, the others go on
        self.acting = acting if acting is not None else Training(agent, schedule)
        self.logger = logger
        self.first_run = first_run  # run 0's number in messages: a shard's runs keep the experiment's numbers
        self.stop_requested: Optional[int] = None  # a signal number, set by a handler
        self.failed: dict[int, str] = {}
        runs = len(self.seeds)
        n_envs = getattr(env, "num_envs", runs)
        if n_envs % runs or len(env_seeds) != n_envs:
            raise ValueError(f"env has {n_envs} sub-envs and {len(env_seeds)} env seeds for {runs} runs: "
                             "give each run the same number of sub-envs, each its own seed")
        # sub-env n belongs to run n // E: a run's E envs are neighbours (run-major)
        self.envs_per_run = n_envs // runs
        # the sub-envs of env group e (env e of every run): a slice of the sub-env axis (views on the
        # hot path), and as index arrays (an episode's end)
        self._group_slices = [slice(e, None, self.envs_per_run) for e in range(self.envs_per_run)]
        self._group_N = [np.arange(runs) * self.envs_per_run + e for e in range(self.envs_per_run)]
        # an agent that takes every env of a run at once gets one act and one learn call per step
        self._whole_step = bool(getattr(agent, "steps_all_envs", False))
        # a Box's actions are clipped to its bounds when stepping (the agent learns from its own)
        space = getattr(env, "single_action_space", None)
        self._box = space if isinstance(space, Box) else None
        # a step budget's episode count is unknown: the arrays grow (each episode is >= 1 step)
        capacity = episodes if episodes is not None else min(steps, 1024)
        self.returns_RE = np.full((runs, capacity), np.nan)
        self.lengths_RE = np.zeros((runs, capacity), dtype=np.int64)
        self.epsilon_RE = np.full((runs, capacity), np.nan)
        self.env_steps_RE = np.zeros((runs, capacity), dtype=np.int64)
        self.obs_NO: Optional[np.ndarray] = None  # None until reset
        self.episodes_R = np.zeros(runs, dtype=np.int64)  # finished episodes per run
        self.steps_R = np.zeros(runs, dtype=np.int64)  # transitions per run, all its envs (the schedule's n)
        self.ep_return_N = np.zeros(n_envs)
        self.ep_length_N = np.zeros(n_envs, dtype=np.int64)
        self.live_R = np.ones(runs, dtype=bool)  # run still has budget left
        self.autoreset_N = np.zeros(n_envs, dtype=bool)  # the next step only resets that sub-env
        self.learning_R = np.ones(runs, dtype=bool)  # false: the run plays on without learning (early stop)
        # agent.compile=true on an env with tensor physics: the whole step as one compiled call
        fused = isinstance(self.acting, Training) and self.envs_per_run == 1
        self._fused = agent.fused_step(env) if fused else None
        self.vector_steps = 0
        self.elapsed_s = 0.0  # training time before a resume
        self._start: Optional[float] = None

    # ------------------------------------------------------------ the loop
    def run(self) -> RunResult:
        if self.obs_NO is None:
            self.obs_NO, _ = self.env.reset(seed=self.env_seeds)
        self._start = time.perf_counter()
        self.callbacks.on_start(self)
        try:
            while np.count_nonzero(self.live_R):  # ndarray.any() costs 3x as much per step
                if self.stop_requested is not None:
                    raise Interrupted(self.stop_requested, self.callbacks.on_interrupt(self))
                self._step()
        finally:
            self.callbacks.on_end(self)
            self.env.close()
        return self.result()

    def _by_run(self, x_N: np.ndarray) -> np.ndarray:
        """(N, ...) sub-env rows as (R, E, ...)."""
        return x_N.reshape(len(self.seeds), self.envs_per_run, *x_N.shape[1:])

    def _step(self) -> None:
        """One vector-env step. With E envs per run, env e of every run is one group of R
        rows: the agent acts on, and then learns from, group 0, 1, ..., E-1 in turn, so a run's
        E transitions of a step reach it one after another, as from one env (with E = 1 this
        is one call each). Budgets are counted in that order, so they are exact. An agent
        with ``steps_all_envs`` acts on all E groups in one call and learns from them in one
        call after the counting, its masks the same as group by group. Box actions
        (``(R, E, *shape)``) step the env clipped to the Box's bounds, and ``learn`` gets
        them as the agent chose them, unclipped (Stable-Baselines3's ``collect_rollouts``:
        a Gaussian policy's log-probability is that of its own sample).

        A group's rows are basic slices of the sub-env axis (``slice(e, None, E)``: views, no
        copies), which is what keeps the step's own Python small next to the agent's and the env's."""
        if self._fused is not None:
            return self._fused_step()
        E = self.envs_per_run
        obs_NO = self.obs_NO
        obs_G = self._groups(obs_NO) if E > 1 else None  # each group's observations, for acting and learning
        whole = self.acting.all_envs(self._by_run(obs_NO), self) if self._whole_step else None
        if whole is not None:
            action_RE, epsilons = whole[0], [whole[1]] * E
        elif E == 1:  # one group: no lists to build on the hot path
            action_R, epsilon_R = self.acting(obs_NO, self)
            action_RE, epsilons = action_R[:, None], (epsilon_R,)
        else:
            acted = [self.acting(obs_RO, self) for obs_RO in obs_G]
            action_RE = np.stack([a for a, _ in acted], axis=1)
            epsilons = [eps for _, eps in acted]
        next_obs_NO, reward_N, term_N, trunc_N, _ = self.env.step(self._env_actions(action_RE))
        self.vector_steps += 1
        fresh_N = ~self.autoreset_N  # the step after an episode's end only resets that sub-env
        self.autoreset_N = term_N | trunc_N
        self.obs_NO = next_obs_NO
        learn_each = self.acting.learns and not self._whole_step
        ended: list[tuple[np.ndarray, np.ndarray]] = []
        columns = (reward_N, next_obs_NO, term_N, trunc_N, fresh_N, self.autoreset_N)
        if E == 1:
            masks = [self._group(0, obs_NO, action_RE[:, 0], *columns, epsilons[0], learn_each, ended)]
        else:
            masks = [self._group(e, obs_G[e], action_RE[:, e], *parts, epsilons[e], learn_each, ended)
                     for e, parts in enumerate(zip(*map(self._groups, columns)))]
        if self.acting.learns and self._whole_step:
            by_run = self._by_run
            self._learn(Transitions(by_run(obs_NO), action_RE, by_run(reward_N), by_run(next_obs_NO), by_run(term_N),
                                    by_run(trunc_N), np.stack(masks, axis=1) & self.learning_R[:, None],
                                    np.stack(epsilons, axis=1)))
        if ended:
            self.callbacks.on_episodes(self, *(np.concatenate(parts) for parts in zip(*ended)))
        if self.callbacks.per_step:
            self.callbacks.on_step(self)

    def _fused_step(self) -> None:
        """:meth:`_step` as the agent's one compiled call (``agent.compile=true``,
        :mod:`rl_lab.batched.fused`): acting, the env's step and learning happen inside it, from
        the same masks; the episode accounting and the callbacks are :meth:`_step`'s."""
        epsilon_R = self.acting.epsilon(self)
        fresh_N = ~self.autoreset_N
        obs_NO = self.obs_NO
        next_obs_NO, reward_N, term_N, trunc_N = self._fused.step(obs_NO, epsilon_R,
                                                                  self.live_R & fresh_N & self.learning_R, self.live_R)
        self.vector_steps += 1
        self.autoreset_N = term_N | trunc_N
        self.obs_NO = next_obs_NO
        ended: list[tuple[np.ndarray, np.ndarray]] = []
        self._group(0, obs_NO, None, reward_N, next_obs_NO, term_N, trunc_N, fresh_N, self.autoreset_N, epsilon_R,
                    self._fused.settle, ended)
        if ended:
            self.callbacks.on_episodes(self, *(np.concatenate(parts) for parts in zip(*ended)))
        if self.callbacks.per_step:
            self.callbacks.on_step(self)

    def _groups(self, x_N: np.ndarray) -> list[np.ndarray]:
        """Each env group's rows of ``x_N``: views (``slice(e, None, E)``), the array itself for E = 1."""
        return [x_N] if self.envs_per_run == 1 else [x_N[group] for group in self._group_slices]

    def _env_actions(self, action_RE: np.ndarray) -> np.ndarray:
        """``(R, E, ...)`` actions as the vector env's ``(N, ...)`` batch; a Box's clipped to its bounds."""
        if self._box is None:
            return action_RE.reshape(-1)
        return np.clip(action_RE.reshape(-1, *self._box.shape), self._box.low, self._box.high)

    def _group(self, e: int, obs_RO, action_R, reward_R, next_obs_RO, term_R, trunc_R, fresh_R, over_R,
               epsilon_R, learn: bool | Callable[[], None], ended: list) -> np.ndarray:
        """Env e of every run (``over_R``: terminated or truncated): learn (if ``learn``; a callable:
        a fused step's ``settle``, which learned already), count, end episodes (appended to ``ended``
        as (runs, episodes)); returns the mask of its transitions."""
        mask_R = self.live_R & fresh_R  # an autoreset step or a run past its budget is no transition
        if learn is True:
            self._learn(Transitions(obs_RO, action_R, reward_R, next_obs_RO, term_R, trunc_R, mask_R & self.learning_R,
                                    epsilon_R))
        elif learn:
            self._learn(None, learn)
        group = self._group_slices[e]
        ep_return_R = self.ep_return_N[group]  # views: updated in place, only where mask_R
        np.add(ep_return_R, reward_R, out=ep_return_R, where=mask_R)
        ep_length_R = self.ep_length_N[group]
        ep_length_R += mask_R  # +1 where mask_R: integers, so the same as np.add(..., where=mask_R) for less
        self.steps_R += mask_R
        done_R = over_R & mask_R
        if np.count_nonzero(done_R):
            ended.append(self._end_episodes(done_R, epsilon_R, self._group_N[e]))
        if self.steps is not None:  # a run's N-th transition ends its budget (after its episode's end, if it was one)
            self.live_R &= self.steps_R < self.steps
        return mask_R

    def _grow(self) -> None:
        """Doubles the per-episode arrays (step budgets only; at most ``steps`` episodes)."""
        extra = min(self.returns_RE.shape[1], self.steps - self.returns_RE.shape[1])
        pad = ((0, 0), (0, extra))
        self.returns_RE = np.pad(self.returns_RE, pad, constant_values=np.nan)
        self.lengths_RE = np.pad(self.lengths_RE, pad)
        self.epsilon_RE = np.pad(self.epsilon_RE, pad, constant_values=np.nan)
        self.env_steps_RE = np.pad(self.env_steps_RE, pad)

    def _end_episodes(self, done_R: np.ndarray, epsilon_R: np.ndarray, n_R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Records the episodes that just ended in the sub-envs ``n_R`` (one per run)."""
        k = np.flatnonzero(done_R)
        e = self.episodes_R[k]
        if e.max() >= self.returns_RE.shape[1]:
            self._grow()
        n = n_R[k]
        self.returns_RE[k, e] = self.ep_return_N[n]
        self.lengths_RE[k, e] = self.ep_length_N[n]
        self.epsilon_RE[k, e] = epsilon_R[k]
        self.env_steps_RE[k, e] = self.steps_R[k]
        self.episodes_R[k] += 1
        self.ep_return_N[n] = 0.0
        self.ep_length_N[n] = 0
        if self.episodes is not None:
            self.live_R &= self.episodes_R < self.episodes
        if self.acting.learns:
            self.agent.end_episodes(done_R)
        return k, e

    def _learn(self, batch: Transitions | None, learn: Callable[..., None] | None = None) -> None:
        """``agent.learn(batch)`` (or ``learn()``), a divergence it raises handled by ``runner.on_divergence``."""
        try:
            if learn is None:
                self.agent.learn(batch)
            else:
                learn()
        except DivergenceError as exc:
            # the agent knows the runs, the runner knows their episodes
            err = exc if exc.episodes is not None else DivergenceError(exc.runs, exc.quantity, self.episodes_R[exc.runs])
            if self.on_divergence != "stop_run":
                raise err from None
            for k, e in zip(err.runs, err.episodes):
                self.failed[k] = f"{err.quantity} is not finite in run {k + self.first_run} (episode {e})"
                log.error("run %d stopped: %s", k + self.first_run, self.failed[k])
            self.live_R[err.runs] = False  # masked from now on, like a finished run
            self.callbacks.on_runs_failed(self, err.runs)
            if not self.live_R.any() and len(self.failed) == len(self.seeds):
                raise DivergenceError(sorted(self.failed), err.quantity, [int(self.episodes_R[k]) for k in sorted(self.failed)]) from None

    # ------------------------------------------------------------ for callbacks
    @property
    def failed_R(self) -> np.ndarray:
        """Runs stopped by a divergence."""
        failed = np.zeros(len(self.seeds), dtype=bool)
        failed[list(self.failed)] = True
        return failed

    def recent_return(self, window: int = 100) -> float:
        """Mean over runs of each run's last ``window`` episode returns."""
        vals = [self.returns_RE[k, max(0, e - window) : e].mean() for k, e in enumerate(self.episodes_R) if e > 0]
        return float(np.mean(vals)) if vals else float("nan")

    def log_metrics(self, metrics: dict[str, float], step: int) -> None:
        """Log metrics to the experiment's tracker (the MLflow parent run); no-op without one."""
        if self.logger is not None:
            self.logger.log_metrics(metrics, step)

    def elapsed(self) -> float:
        """Seconds in the loop, across resumes."""
        return self.elapsed_s + (time.perf_counter() - self._start if self._start is not None else 0.0)

    def result(self) -> RunResult:
        """The results so far, the per-episode arrays cut to the longest run's episodes."""
        e = int(self.episodes_R.max()) if self.episodes is None else self.episodes
        return RunResult(seeds=self.seeds, returns_RE=self.returns_RE[:, :e], lengths_RE=self.lengths_RE[:, :e],
                         epsilon_RE=self.epsilon_RE[:, :e], env_steps=int(self.steps_R.sum()),
                         vector_steps=self.vector_steps, wall_time_s=self.elapsed(), failed=dict(self.failed),
                         env_steps_RE=self.env_steps_RE[:, :e], episodes_R=self.episodes_R.copy())

    # ------------------------------------------------------------ checkpoints
    def checkpoint_state(self) -> dict:
        """Loop, env, agent and callback state between two steps (see rl_lab.checkpoint)."""
        return {
            **{name: getattr(self, name).copy() for name in self._LOOP_ARRAYS},
            "vector_steps": self.vector_steps,
            "elapsed_s": self.elapsed(),
            "env": self.env.get_state(),
            "agent": self.agent.checkpoint_state(),
            "failed": [[k, why] for k, why in self.failed.items()],
            "callbacks": self.callbacks.state_dict(),
        }

    def restore(self, state: dict) -> None:
        """Continue from :meth:`checkpoint_state` (call before :meth:`run`)."""
        self.env.reset(seed=self.env_seeds)  # creates the per-sub-env RNGs that set_state overwrites
        self.env.set_state(state["env"])
        self.agent.load_checkpoint_state(state["agent"])
        for name in self._LOOP_ARRAYS:
            dtype = getattr(self, name).dtype if getattr(self, name) is not None else None
            setattr(self, name, np.array(state[name], dtype=dtype))
        self.vector_steps = int(state["vector_steps"])
        self.elapsed_s = float(state["elapsed_s"])
        self.failed = {int(k): why for k, why in state.get("failed", [])}
        self.callbacks.load_state_dict(state.get("callbacks", {}))


def evaluate(agent: Agent, env, *, episodes: int, env_seeds: list[int], seeds: np.ndarray | None = None,
             epsilon: float = 0.0, explore_rngs: Optional[list[np.random.Generator]] = None) -> RunResult:
    """M greedy (epsilon = 0) episodes per run, all runs in lockstep, no learning.

    The training loop itself acting :class:`Evaluation` (same episode
    accounting); ``env`` has one sub-env per run of ``agent``. Where the env can start
    sub-envs at the starts of a sub-env's successive episodes (``side_by_side``) and the
    agent computes many greedy actions per run exactly as one (``greedy_rows_exact``),
    greedy episodes are played side by side instead (:func:`evaluate_side_by_side`):
    the same episodes and numbers, in as many steps as the longest episode.
    """
    seeds = np.arange(len(env_seeds)) if seeds is None else seeds
    if side_by_side_applies(agent, env, episodes, epsilon):
        return evaluate_side_by_side(agent, env, episodes=episodes, env_seeds=env_seeds, seeds=seeds)
    acting = Evaluation(agent, runs=len(env_seeds), action_space=getattr(env, "single_action_space", None),
                        epsilon=epsilon, explore_rngs=explore_rngs)
    return Runner(env=env, agent=agent, schedule=None, episodes=episodes, seeds=seeds, env_seeds=env_seeds,
                  acting=acting).run()


def side_by_side_applies(agent: Agent, env, episodes: int, epsilon: float) -> bool:
    """Whether :func:`evaluate` can play its episodes side by side (see there)."""
    return (epsilon == 0 and episodes > 1 and hasattr(env, "side_by_side")
            and bool(getattr(agent, "greedy_rows_exact", False))
            and getattr(env, "num_envs", None) == getattr(agent, "num_runs", None))


def evaluate_side_by_side(agent: Agent, env, *, episodes: int, env_seeds: list[int], seeds: np.ndarray) -> RunResult:
    """M greedy episodes per run played at once: sub-env ``k M + m`` of ``env.side_by_side``
    starts where run k's m-th episode in a row would, and plays that one episode.

    The episodes equal those of :func:`evaluate`'s one-after-another loop step for step:
    the same starts, the same greedy actions (``agent.greedy_rows``, each row computed as
    alone) and the rewards summed in the same order; tested equal. ``env`` is closed; the
    wide env is its own. The loop takes as many steps as the longest episode of all R x M,
    where one after another takes the sum over episodes of the longest run's."""
    R, M = len(env_seeds), episodes
    start = time.perf_counter()
    env.close()
    wide, obs_NO = env.side_by_side(env_seeds, M)
    live_N = np.ones(R * M, dtype=bool)
    return_N, length_N = np.zeros(R * M), np.zeros(R * M, dtype=np.int64)
    vector_steps = 0
    try:
        while np.count_nonzero(live_N):
            action_RM = agent.greedy_rows(obs_NO.reshape(R, M, *obs_NO.shape[1:]), live_N.reshape(R, M))
            obs_NO, reward_N, term_N, trunc_N, _ = wide.step(action_RM.reshape(-1))
            vector_steps += 1
            return_N += np.where(live_N, reward_N, 0.0)
            length_N += live_N
            live_N &= ~(term_N | trunc_N)
    finally:
        wide.close()
    lengths_RE = length_N.reshape(R, M)
    return RunResult(seeds=np.asarray(seeds), returns_RE=return_N.reshape(R, M), lengths_RE=lengths_RE,
                     epsilon_RE=np.zeros((R, M)), env_steps=int(length_N.sum()), vector_steps=vector_steps,
                     wall_time_s=time.perf_counter() - start, env_steps_RE=np.cumsum(lengths_RE, axis=1))


@contextlib.contextmanager
def _on_sigterm(handler: Callable[[int, Any], None]):
    """``handler`` for SIGTERM inside the block (signals can be caught in the main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def sigterm_interrupts(checkpoint: Callable[[], Optional[str]] = lambda: None):
    """Outside the training loop (set-up, the final evaluation), SIGTERM raises
    :class:`Interrupted` at once, naming ``checkpoint()``'s file. Python's default would end
    the process on the spot, leaving its MLflow runs RUNNING; a scheduler's handler (submitit's)
    may ignore it until SIGKILL. :func:`stop_on_signals` takes over inside the loop."""
    def handler(signum: int, frame: Any) -> None:
        raise Interrupted(signum, checkpoint())

    return _on_sigterm(handler)


@contextlib.contextmanager
def ctrl_c_interrupts(checkpoint: Callable[[], Optional[str]] = lambda: None):
    """Ctrl-C (KeyboardInterrupt) inside the block is :class:`Interrupted` too, naming
    ``checkpoint()``'s file, as SIGTERM is under :func:`sigterm_interrupts`."""
    try:
        yield
    except KeyboardInterrupt:
        raise Interrupted(signal.SIGINT, checkpoint()) from None


def sigterm_deferred(what: str):
    """SIGTERM waits until ``what`` is done (logged, not acted on): for the last writes of an
    experiment, which a stop half-way through would leave neither finished nor resumable."""
    def handler(signum: int, frame: Any) -> None:
        log.warning("signal %d during %s: finishing it first", signum, what)

    return _on_sigterm(handler)


@contextlib.contextmanager
def stop_on_signals(runner: Runner):
    """SIGTERM (schedulers, SLURM preemption) and SIGINT (Ctrl-C) stop the loop at the
    next step boundary, after the callbacks' ``on_interrupt`` (the checkpoint); a second
    SIGINT interrupts at once. Outside the main thread signals cannot be caught: no-op."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        if signum == signal.SIGINT and runner.stop_requested is not None:
            raise KeyboardInterrupt
        runner.stop_requested = signum

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)
    # a signal after the loop's last look at stop_requested (its last step, the callbacks' on_end) goes to
    # the handler back in place now, so that the stop is not lost
    if runner.stop_requested is not None:
        signal.raise_signal(runner.stop_requested)
