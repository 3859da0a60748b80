"""The one training loop every agent goes through.

All R runs of an experiment advance in lockstep: one vector env with one
sub-env per run, one batched ``act`` and one batched ``learn`` per step. The
runner, not the agent, owns stepping, episode accounting, the epsilon
schedule and the hand-off to logging.

Gymnasium 1.x vector envs autoreset on the *next* step: after sub-env k
reports terminated or truncated, the following ``step`` ignores k's action and
returns its reset observation. That step is not a transition: it is masked
out of ``learn``, of the step counters and of the episode's return. A run that
has finished its E episodes keeps being stepped (the batch has a fixed shape)
but is masked the same way, so it logs exactly E episodes.
"""

from __future__ import annotations

import dataclasses
import logging
import sys
import time
from dataclasses import dataclass
from typing import Any, Callable, Optional

import numpy as np
from gymnasium.spaces import Discrete

from rl_lab.agents.base import Agent, DivergenceError, Transitions, UniformStreams

log = logging.getLogger(__name__)

EpisodeCallback = Callable[[np.ndarray, np.ndarray], None]


def run_seeds(seed: int, runs: int) -> np.ndarray:
    """Run k's seed is ``seed + k`` (so one run can be re-run alone)."""
    return seed + np.arange(runs, dtype=np.int64)


def run_streams(seeds: np.ndarray) -> tuple[list[int], list[np.random.Generator]]:
    """Independent streams of each run: an env seed and the agent's generator.

    ``SeedSequence(seed).spawn`` gives statistically independent children, so
    the env's reset draws and the agent's exploration never share numbers.
    """
    env_seeds, agent_rngs = [], []
    for seed in seeds:
        env_ss, agent_ss = np.random.SeedSequence(int(seed)).spawn(2)
        env_seeds.append(int(env_ss.generate_state(1)[0]))
        agent_rngs.append(np.random.Generator(np.random.PCG64(agent_ss)))
    return env_seeds, agent_rngs


def eval_seeds(seeds: np.ndarray) -> list[int]:
    """Env seeds for greedy evaluation after training: the third child of each
    run's SeedSequence, so evaluation starts are fresh (never training's)."""
    return [int(np.random.SeedSequence(int(s)).spawn(3)[2].generate_state(1)[0]) for s in seeds]


def evaluate(agent: Agent, env, *, episodes: int, env_seeds: list[int], seeds: np.ndarray | None = None,
             epsilon: float = 0.0, explore_rngs: Optional[list[np.random.Generator]] = None) -> "RunResult":
    """M greedy (epsilon = 0) episodes per run, all runs in lockstep, no learning.

    The training loop itself in greedy mode (same episode accounting); ``env``
    has one sub-env per run of ``agent``. With ``epsilon`` > 0 each step of run
    k is a uniformly random action with that probability, drawn from
    ``explore_rngs[k]`` (the runner's, not the agent's: the agent only answers
    ``greedy``, so its own streams are untouched and any agent can be checked).
    """
    seeds = np.arange(len(env_seeds)) if seeds is None else seeds
    if epsilon > 0 and (explore_rngs is None or len(explore_rngs) != len(env_seeds)):
        raise ValueError("evaluation with epsilon > 0 needs one explore_rngs generator per run")
    return Runner(env=env, agent=agent, schedule=None, episodes=episodes, seeds=seeds, env_seeds=env_seeds,
                  greedy=True, eval_epsilon=epsilon, explore_rngs=explore_rngs).run()


@dataclass
class RunResult:
    """Per-episode results of R runs x E episodes."""

    seeds: np.ndarray  # (R,) run seeds
    returns_RE: np.ndarray  # (R, E) undiscounted episode returns
    lengths_RE: np.ndarray  # (R, E) episode lengths in steps
    epsilon_RE: np.ndarray  # (R, E) epsilon at the episode's last step
    env_steps: int  # transitions over all runs (autoreset and finished-run steps excluded)
    vector_steps: int  # calls to the vector env's step
    wall_time_s: float  # time in the training loop
    failed: dict = dataclasses.field(default_factory=dict)  # run index -> why it was stopped (divergence)

    @property
    def ok_R(self) -> np.ndarray:
        """Runs that completed (not stopped by a divergence)."""
        ok = np.ones(len(self.seeds), dtype=bool)
        ok[list(self.failed)] = False
        return ok


class Progress:
    """A tqdm bar on a terminal, plain log lines elsewhere (CI, files)."""

    def __init__(self, total: int, mode: str, runs: int):
        if mode == "auto":
            mode = "bar" if sys.stderr.isatty() else "log"
        self.mode, self.total, self.runs = mode, total, runs
        self.done = 0
        self._bar = None
        self._last = time.perf_counter()
        self._start = self._last
        if mode == "bar":
            from tqdm.auto import tqdm

            self._bar = tqdm(total=total, unit="ep", desc=f"{runs} runs", dynamic_ncols=True)

    def update(self, n: int, recent_return: Callable[[], float]) -> None:
        self.done += n
        now = time.perf_counter()
        if self._bar is not None:
            self._bar.update(n)
            if now - self._last > 0.5:
                self._bar.set_postfix(recent_return=f"{recent_return():.1f}", refresh=False)
                self._last = now
        elif self.mode == "log" and (now - self._last > 10.0 or self.done == self.total):
            rate = self.done / max(now - self._start, 1e-9)
            eta = (self.total - self.done) / max(rate, 1e-9)
            log.info(
                "episodes %d/%d (%.0f%%), recent mean return %.1f, ETA %.0fs",
                self.done, self.total, 100 * self.done / self.total, recent_return(), eta,
            )
            self._last = now

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()


class Interrupted(Exception):
    """Training stopped on a signal (SIGTERM from a scheduler, SIGINT from Ctrl-C) after a checkpoint."""

    def __init__(self, signum: int, checkpoint: Optional[str]):
        self.signum, self.checkpoint = signum, checkpoint
        super().__init__(f"stopped by signal {signum}" + (f"; checkpoint at {checkpoint}" if checkpoint else ""))


class Runner:
    """Trains R runs of ``agent`` on the vector ``env`` for E episodes each.

    The loop's state (counters, the current observations, the results so far)
    lives on the runner, so :meth:`checkpoint_state` can capture it between
    two steps and :meth:`restore` can continue from it, bit for bit.
    """

    def __init__(
        self,
        *,
        env,
        agent: Agent,
        schedule,
        episodes: int,
        seeds: np.ndarray,
        env_seeds: list[int],
        on_episodes: Optional[EpisodeCallback] = None,
        progress: str = "none",
        greedy: bool = False,
        checkpoint: Optional[Callable[[], Optional[str]]] = None,
        checkpoint_every: int = 0,
        checkpoint_interval_s: float = 0.0,
        on_divergence: str = "stop_experiment",
        periodic: Any = None,
        eval_epsilon: float = 0.0,
        explore_rngs: Optional[list[np.random.Generator]] = None,
    ):
        self.env, self.agent, self.schedule = env, agent, schedule
        self.episodes = episodes
        self.seeds = np.asarray(seeds)
        self.env_seeds = env_seeds
        self.on_episodes = on_episodes
        self.progress_mode = progress
        self.greedy = greedy  # evaluation: agent.greedy, no learning, no schedule
        # evaluation under exploration: a random action with this probability (runner.eval_epsilon)
        self.eval_epsilon = float(eval_epsilon)
        self._explore = None
        if greedy and self.eval_epsilon > 0:
            space = getattr(env, "single_action_space", None)
            if not isinstance(space, Discrete):
                raise ValueError(f"evaluation with epsilon > 0 needs a Discrete action space, got {space}")
            self._n_actions = int(space.n)
            self._explore = UniformStreams(explore_rngs, per_step=2)
        self.checkpoint = checkpoint  # called every `checkpoint_every` episodes of the slowest run
        self.checkpoint_every = checkpoint_every
        self.checkpoint_interval_s = checkpoint_interval_s  # and at the first episode end after this long
        self.stop_requested: Optional[int] = None  # a signal number, set by a handler
        self.on_divergence = on_divergence  # "stop_run": mask a diverged run, the others go on
        self.failed: dict[int, str] = {}
        self.periodic = periodic  # rl_lab.periodic.PeriodicEval, or None
        runs = len(self.seeds)
        if getattr(env, "num_envs", runs) != runs:
            raise ValueError(f"env has {env.num_envs} sub-envs for {runs} runs")
        self.returns_RE = np.full((runs, episodes), np.nan)
        self.lengths_RE = np.zeros((runs, episodes), dtype=np.int64)
        self.epsilon_RE = np.full((runs, episodes), np.nan)
        self.obs_RO: Optional[np.ndarray] = None  # None until reset
        self.episodes_R = np.zeros(runs, dtype=np.int64)  # finished episodes per run
        self.steps_R = np.zeros(runs, dtype=np.int64)  # transitions per run (the schedule's n)
        self.ep_return_R = np.zeros(runs)
        self.ep_length_R = np.zeros(runs, dtype=np.int64)
        self.live_R = np.ones(runs, dtype=bool)  # run still has episodes to play
        self.autoreset_R = np.zeros(runs, dtype=bool)  # the next step only resets that sub-env
        self.vector_steps = 0
        self.elapsed_s = 0.0  # training time before a resume

    _LOOP_ARRAYS = ("returns_RE", "lengths_RE", "epsilon_RE", "obs_RO", "episodes_R", "steps_R",
                    "ep_return_R", "ep_length_R", "live_R", "autoreset_R")

    def checkpoint_state(self) -> dict:
        """Loop, env and agent state between two steps (see rl_lab.checkpoint)."""
        return {
            **{name: getattr(self, name).copy() for name in self._LOOP_ARRAYS},
            "vector_steps": self.vector_steps,
            "elapsed_s": self.elapsed_s + (time.perf_counter() - self._start if hasattr(self, "_start") else 0.0),
            "env": self.env.get_state(),
            "agent": self.agent.checkpoint_state(),
            "failed": [[k, why] for k, why in self.failed.items()],
            "periodic": self.periodic.state() if self.periodic is not None else None,
        }

    def restore(self, state: dict) -> None:
        """Continue from :meth:`checkpoint_state` (call before :meth:`run`)."""
        self.env.reset(seed=self.env_seeds)  # creates the per-sub-env RNGs that set_state overwrites
        self.env.set_state(state["env"])
        self.agent.load_checkpoint_state(state["agent"])
        for name in self._LOOP_ARRAYS:
            setattr(self, name, np.array(state[name], dtype=getattr(self, name).dtype if getattr(self, name) is not None else None))
        self.vector_steps = int(state["vector_steps"])
        self.elapsed_s = float(state["elapsed_s"])
        self.failed = {int(k): why for k, why in state.get("failed", [])}
        if self.periodic is not None and state.get("periodic") is not None:
            self.periodic.load_state(state["periodic"])

    def _failed_R(self) -> np.ndarray:
        failed = np.zeros(len(self.seeds), dtype=bool)
        failed[list(self.failed)] = True
        return failed

    def _recent_return(self, window: int = 100) -> float:
        vals = [self.returns_RE[k, max(0, e - window) : e].mean() for k, e in enumerate(self.episodes_R) if e > 0]
        return float(np.mean(vals)) if vals else float("nan")

    def _learn(self, batch: Transitions) -> None:
        try:
            self.agent.learn(batch)
        except DivergenceError as exc:
            # the agent knows the runs, the runner knows their episodes
            err = exc if exc.episodes is not None else DivergenceError(exc.runs, exc.quantity, self.episodes_R[exc.runs])
            if self.on_divergence != "stop_run":
                raise err from None
            for k, e in zip(err.runs, err.episodes):
                self.failed[k] = f"{err.quantity} is not finite in run {k} (episode {e})"
                log.error("run %d stopped: %s", k, self.failed[k])
            self.live_R[err.runs] = False  # masked from now on, like a finished run
            if self.periodic is not None:  # checks that waited for this run can go ahead
                self.periodic.evaluate_ready(self._failed_R())
            if not self.live_R.any() and len(self.failed) == len(self.seeds):
                raise DivergenceError(sorted(self.failed), err.quantity, [int(self.episodes_R[k]) for k in sorted(self.failed)]) from None

    def run(self) -> RunResult:
        runs, E = len(self.seeds), self.episodes
        by_episode = getattr(self.schedule, "unit", "steps") == "episodes"
        greedy = self.greedy
        zeros_R = np.zeros(runs)
        eval_epsilon_R = np.full(runs, self.eval_epsilon)
        progress = Progress(runs * E, self.progress_mode, runs)
        if self.episodes_R.any():  # resumed: the bar starts where the checkpoint was
            progress.update(int(self.episodes_R.sum()), lambda: float("nan"))

        if self.obs_RO is None:
            self.obs_RO, _ = self.env.reset(seed=self.env_seeds)
        # the loop's arrays are updated in place; obs_RO is rebound each step
        episodes_R, steps_R = self.episodes_R, self.steps_R
        ep_return_R, ep_length_R, live_R = self.ep_return_R, self.ep_length_R, self.live_R
        next_checkpoint = (int(episodes_R.min()) // self.checkpoint_every + 1) * self.checkpoint_every \
            if self.checkpoint_every else None
        self._start = time.perf_counter()
        last_checkpoint = self._start
        try:
            while live_R.any():
                if self.stop_requested is not None:
                    path = self.checkpoint() if self.checkpoint is not None else None
                    raise Interrupted(self.stop_requested, path)
                obs_RO = self.obs_RO
                if greedy:
                    epsilon_R = zeros_R
                    action_R = self.agent.greedy(obs_RO)
                    if self._explore is not None:
                        u_R2 = self._explore.next()
                        epsilon_R = eval_epsilon_R
                        random_R = np.minimum((u_R2[:, 1] * self._n_actions).astype(np.int64), self._n_actions - 1)
                        action_R = np.where(u_R2[:, 0] < self.eval_epsilon, random_R, action_R)
                else:
                    epsilon_R = self.schedule(episodes_R if by_episode else steps_R)
                    action_R = self.agent.act(obs_RO, epsilon_R)
                next_obs_RO, reward_R, term_R, trunc_R, _ = self.env.step(action_R)
                self.vector_steps += 1
                mask_R = live_R & ~self.autoreset_R
                if not greedy:
                    # a run that reached runner.stop_learning_at plays on without learning
                    learn_R = mask_R if self.periodic is None else mask_R & ~self.periodic.frozen_R
                    self._learn(Transitions(obs_RO, action_R, reward_R, next_obs_RO, term_R, trunc_R, learn_R))
                ep_return_R += np.where(mask_R, reward_R, 0.0)
                ep_length_R += mask_R
                steps_R += mask_R
                done_R = (term_R | trunc_R) & mask_R
                self.autoreset_R = term_R | trunc_R
                self.obs_RO = next_obs_RO
                if done_R.any():
                    k = np.flatnonzero(done_R)
                    e = episodes_R[k]
                    self.returns_RE[k, e] = ep_return_R[k]
                    self.lengths_RE[k, e] = ep_length_R[k]
                    self.epsilon_RE[k, e] = epsilon_R[k]
                    episodes_R[k] += 1
                    ep_return_R[k] = 0.0
                    ep_length_R[k] = 0
                    live_R &= episodes_R < E
                    if not greedy:
                        self.agent.end_episodes(done_R)
                    if self.on_episodes is not None:
                        self.on_episodes(k, e)
                    if self.periodic is not None:
                        self.periodic.on_episodes(k, episodes_R[k], self._failed_R())
                    progress.update(k.size, self._recent_return)
                    if self.checkpoint is not None and live_R.any():
                        due_episodes = next_checkpoint is not None and episodes_R.min() >= next_checkpoint
                        now = time.perf_counter()
                        due_time = self.checkpoint_interval_s > 0 and now - last_checkpoint >= self.checkpoint_interval_s
                        if due_episodes or due_time:
                            self.checkpoint()
                            last_checkpoint = now
                            while next_checkpoint is not None and episodes_R.min() >= next_checkpoint:
                                next_checkpoint += self.checkpoint_every
        finally:
            progress.close()
            self.env.close()
        return RunResult(
            seeds=self.seeds,
            returns_RE=self.returns_RE,
            lengths_RE=self.lengths_RE,
            epsilon_RE=self.epsilon_RE,
            env_steps=int(steps_R.sum()),
            vector_steps=self.vector_steps,
            wall_time_s=self.elapsed_s + time.perf_counter() - self._start,
            failed=dict(self.failed),
        )
