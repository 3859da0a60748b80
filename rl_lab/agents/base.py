"""The agent interface: what the runner gives an agent and what it asks back.

An agent holds the state of all R runs of an experiment on a leading run axis
and answers batched calls; the runner owns stepping, episode accounting,
schedules and logging (see :mod:`rl_lab.runner`). Every agent, built-in or
plugin, is constructed with keyword arguments only::

    Agent(config=..., observation_space=..., action_space=..., num_runs=R,
          rngs=[np.random.Generator per run], env_config=...)

and answers:

* ``act(obs_RO, epsilon_R) -> actions_R``: one action per run, exploring with
  that run's epsilon;
* ``greedy(obs_RO) -> actions_R``: the same with epsilon = 0;
* ``learn(batch)``: one :class:`Transitions` row per run, with ``batch.mask_R``
  false where that row is not a transition (a finished run, an autoreset step);
* ``end_episodes(done_R)``: hook called with the runs whose episode just ended;
* ``state_dict() / load_state_dict()``: the learned state. **Its top-level
  arrays (numpy or torch) are the per-run state**, run axis first: saved per run
  as ``agents/run-<k>.npz`` (``.pt``), snapshotted per run by periodic checks and
  split between shards (:func:`run_rows`). Everything else goes under a nested
  dict or as a plain value (stream positions, replay, shared settings) and only
  restores a full batch. A top-level array without the R rows is an error
  (:class:`StateLayoutError`), not a guess;
* ``checkpoint_state() / load_checkpoint_state()``: everything needed to
  continue training bit for bit (default: ``state_dict``);
* optionally ``greedy_of_run(k, obs_NO) -> actions_N`` with ``greedy_rows_exact``
  true: run k's greedy actions at N observations, each exactly what ``greedy`` gives
  for it alone, so that ``greedy_rows`` and greedy evaluation play M episodes side by side
  (:func:`rl_lab.runner.evaluate`);
* optionally ``q_values(obs_RNO) -> q_RNA``: action values at N states per run
  (value-function plots); agents without Q values leave it unimplemented.

Runs never share randomness: run k draws only from ``rngs[k]``, so its numbers
do not depend on which runs share its batch.

Agents that act on Q values derive from
:class:`rl_lab.agents.value_based.ValueBasedAgent`, which supplies ``act``,
``greedy`` and the exploration stream from the subclass's action values.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import gymnasium
import numpy as np

from rl_lab.config import ConfigError


@dataclass
class Transitions:
    """One step of all R runs (index 0 is the run). Agents read it and never change it (it is
    not frozen only because a frozen dataclass costs a microsecond more per step to make)."""

    obs_RO: np.ndarray  # observation the action was chosen in
    action_R: np.ndarray  # the action taken: int64 indices, or a Box's float actions as the agent gave them (unclipped)
    reward_R: np.ndarray  # float reward received
    next_obs_RO: np.ndarray  # observation after the step
    terminated_R: np.ndarray  # bool: episode ended in a terminal state (no bootstrap)
    truncated_R: np.ndarray  # bool: episode cut by a time limit (bootstrap)
    mask_R: np.ndarray  # bool: this row is a real transition of a live run
    # the exploration rate each run's action was chosen at (NaN for an agent that explores by its policy)
    epsilon_R: np.ndarray | None = None


class DivergenceError(FloatingPointError):
    """An agent's numbers stopped being finite (weights, TD error, loss).

    Agents raise it with the runs and the quantity; the runner adds the
    episode each run was in, so the message names run, episode and quantity.
    """

    def __init__(self, runs: Sequence[int], quantity: str, episodes: Sequence[int] | None = None):
        self.runs = [int(r) for r in runs]
        self.quantity = quantity
        self.episodes = None if episodes is None else [int(e) for e in episodes]
        where = ", ".join(
            f"run {r}" + (f" (episode {e})" if self.episodes is not None else "")
            for r, e in zip(self.runs, self.episodes or [None] * len(self.runs))
        )
        super().__init__(f"{quantity} is not finite in {where}; lower the step size or check the features")


def check_finite(rows_RP: Any, runs_R: np.ndarray, quantity: str) -> None:
    """Raises :class:`DivergenceError` for the runs among ``runs_R`` (bool) whose row of the
    torch tensor ``rows_RP`` holds a value that is not finite."""
    import torch  # only torch agents call this

    runs = np.flatnonzero(runs_R)
    bad = ~torch.isfinite(rows_RP.index_select(0, torch.as_tensor(runs, device=rows_RP.device))).all(dim=1)
    if bad.any():
        raise DivergenceError(runs=runs[bad.cpu().numpy()], quantity=quantity)


class UniformStreams:
    """Per-run uniform random numbers, drawn in blocks.

    Calling R generators once per step is a Python loop over runs on the hot
    path; instead each run's generator fills a block of ``block`` steps at
    once and the runner reads one column per step (seeds as data). Run k's
    numbers depend only on ``rngs[k]``.
    """

    BLOCK = 4096  # steps drawn per refill, by default

    def __init__(self, rngs: Sequence[np.random.Generator], per_step: int, block: int = BLOCK):
        self.rngs = list(rngs)
        self.per_step = per_step
        self.block = block
        self._pos = block
        self._buf = np.empty((len(self.rngs), block, per_step))

    def next(self) -> np.ndarray:
        """(R, per_step) numbers for this step: uniforms in [0, 1) (:class:`NormalStreams`: normals)."""
        if self._pos == self.block:
            for k, rng in enumerate(self.rngs):
                self._buf[k] = self._draw(rng)
            self._pos = 0
        out = self._buf[:, self._pos]
        self._pos += 1
        return out

    def _draw(self, rng: np.random.Generator) -> np.ndarray:
        """One run's next block, ``(block, per_step)``."""
        return rng.random((self.block, self.per_step))

    def state_dict(self) -> dict[str, Any]:
        return {
            "pos": self._pos,
            "buf": self._buf.copy(),
            "rngs": [rng.bit_generator.state for rng in self.rngs],
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self._pos = int(state["pos"])
        self._buf = np.array(state["buf"])
        for rng, s in zip(self.rngs, state["rngs"], strict=True):
            rng.bit_generator.state = s


class NormalStreams(UniformStreams):
    """Per-run standard normal numbers, drawn in blocks as :class:`UniformStreams` draws its
    uniforms (``next()`` gives ``(R, per_step)`` of them): a Gaussian policy's noise. Run k's
    numbers depend only on ``rngs[k]``; ``state_dict`` holds the block and the generators, so
    a resumed stream continues exactly."""

    def _draw(self, rng: np.random.Generator) -> np.ndarray:
        return rng.standard_normal((self.block, self.per_step))


class Agent:
    """Base class documenting the interface; subclasses override the calls."""

    notes: Sequence[str] = ()  # lines for the experiment's summary: defaults the agent chose for the user

    # the most torch/BLAS threads a job gives this agent when runner.threads is not set: one by
    # default, the safe choice for the small batched operations of an agent on a few runs (with the
    # other core busy, two threads made such steps over 10x slower); None: every core of the job
    max_threads: int | None = 1

    # the Gymnasium action-space kinds the agent can act in ("discrete": ``spaces.Discrete``,
    # "box": ``spaces.Box``), for error messages and ``rl-lab-info`` before anything is built
    action_spaces: tuple[str, ...] = ("discrete",)

    def __init__(
        self,
        *,
        config: Any,
        observation_space: gymnasium.Space,
        action_space: gymnasium.Space,
        num_runs: int,
        rngs: Sequence[np.random.Generator],
        env_config: Any = None,
    ):
        if len(rngs) != num_runs:
            raise ValueError(f"got {len(rngs)} generators for {num_runs} runs")
        self.config = config
        self.observation_space = observation_space
        self.action_space = action_space
        self.num_runs = num_runs
        self.rngs = list(rngs)
        self.env_config = env_config

    @classmethod
    def memory_bytes(cls, *, config: Any, observation_space: gymnasium.Space, action_space: gymnasium.Space,
                     num_runs: int, envs_per_run: int, env_config: Any) -> int:
        """Bytes the agent's arrays take for ``num_runs`` runs, estimated before it is built
        (:mod:`rl_lab.resources` refuses an experiment that would not fit in memory); an agent
        with per-run arrays of any size (a table, a replay buffer) says so here."""
        return 0

    def act(self, obs_RO: np.ndarray, epsilon_R: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def greedy(self, obs_RO: np.ndarray) -> np.ndarray:
        return self.act(obs_RO, np.zeros(self.num_runs))

    # whether greedy_rows gives, bit for bit, what greedy gives for each observation alone
    greedy_rows_exact = False

    def greedy_rows(self, obs_RMO: np.ndarray, live_RM: np.ndarray) -> np.ndarray:
        """Greedy actions ``(R, M)`` at M observations per run, each the action ``greedy``
        chooses for that observation alone (the same float rounding: an agent sets
        ``greedy_rows_exact`` only where that holds), from :meth:`greedy_of_run` run by run
        (each run its own weights). Rows where ``live_RM`` is false are 0."""
        action_RM = np.zeros(live_RM.shape, dtype=np.int64)
        for k in np.flatnonzero(live_RM.any(axis=1)):
            rows = np.flatnonzero(live_RM[k])
            action_RM[k, rows] = self.greedy_of_run(int(k), obs_RMO[k, rows])
        return action_RM

    def greedy_of_run(self, k: int, obs_NO: np.ndarray) -> np.ndarray:
        """Run k's greedy actions ``(N,)`` at N observations, each as for that observation alone."""
        raise NotImplementedError(f"{type(self).__name__} has no greedy_of_run")

    def learn(self, batch: Transitions) -> None:
        """Non-learning agents (controllers, random) keep this no-op."""

    def end_episodes(self, done_R: np.ndarray) -> None:
        """Called after the runs in ``done_R`` finished an episode."""

    def fused_step(self, env: Any) -> Any:
        """The whole training step on ``env`` as one compiled call (``step(obs, epsilon_R, learn_R,
        live_R)`` and ``settle()``, :mod:`rl_lab.batched.fused`), or None: the runner's act, step and learn."""
        return None

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        pass

    def checkpoint_state(self) -> dict[str, Any]:
        """Everything needed to continue training bit for bit (checkpoints).

        The default is :meth:`state_dict`, which must then include exploration
        streams (tabular_q does); agents with optimizers or replay buffers
        override this to add them.
        """
        return self.state_dict()

    def load_checkpoint_state(self, state: dict[str, Any]) -> None:
        self.load_state_dict(state)

    def q_values(self, obs_RNO: np.ndarray) -> np.ndarray:
        raise NotImplementedError(f"{type(self).__name__} has no Q values")


class StateLayoutError(ValueError):
    """A ``state_dict`` whose top-level arrays are not all per-run; the message names the entry."""


def per_run_entries(state: dict[str, Any], runs: int) -> list[str]:
    """The names of ``state``'s per-run entries: its top-level arrays, each checked to have
    ``runs`` rows (the state_dict contract in the module docstring)."""
    names = []
    for name, v in state.items():
        if not hasattr(v, "shape"):
            continue
        if len(v.shape) == 0 or v.shape[0] != runs:
            raise StateLayoutError(
                f"state_dict entry {name!r} has shape {tuple(v.shape)}, but top-level arrays are per-run "
                f"with the run axis first ({runs} rows); put state shared by the runs under a nested dict")
        names.append(name)
    return names


def run_rows(state: dict[str, Any], k: int, runs: int) -> dict[str, Any]:
    """Run k's rows of every per-run entry of a state dict (copies; numpy or torch)."""
    return {name: (state[name][k].clone() if hasattr(state[name], "clone") else np.array(state[name][k]))
            for name in per_run_entries(state, runs)}


def stack_rows(rows: list[dict[str, Any]], template: dict[str, Any]) -> dict[str, Any]:
    """A full-batch state from per-run rows (:func:`run_rows`, one per run, in order); the
    entries that are not per-run come from ``template``."""
    out = dict(template)
    for name in rows[0]:
        values = [r[name] for r in rows]
        if hasattr(values[0], "clone"):  # torch tensors stay tensors
            import torch  # only reached with torch tensors, so torch is already loaded

            out[name] = torch.stack(values)
        else:
            out[name] = np.stack([np.asarray(v) for v in values])
    return out


def per_dimension(key: str, own: Any, env_config: Any, n_dims: int, *, broadcast: bool = False,
                  space: Any = None) -> list:
    """An agent setting given per observation dimension, or null to take the env's.

    ``key`` is the agent's field (``bins``, ``bounds``); the env config's field
    of the same name is the default (for ``bounds``, a finite observation
    space fills it: :func:`rl_lab.experiment.with_space_bounds`). Errors name
    ``agent.<key>`` and ``env.<key>``, and the unbounded dimensions of ``space``.
    """
    value = own if own is not None else getattr(env_config, key, None)
    if value is None:
        label = env_config.label() if hasattr(env_config, "label") else getattr(env_config, "name", "the env")
        low, high = (np.asarray(getattr(space, b, np.zeros(0)), dtype=np.float64).reshape(-1) for b in ("low", "high"))
        open_dims = np.flatnonzero(~(np.isfinite(low) & np.isfinite(high))) if low.size else np.zeros(0, int)
        if key == "bounds" and open_dims.size:
            raise ConfigError(f"agent.bounds and env.bounds are null, and the observation space of {label} is "
                              f"unbounded in dimensions {', '.join(map(str, open_dims))}; set env.bounds (one "
                              f"[low, high] per dimension, e.g. env.bounds=[[-2.4,2.4],...]) or agent.bounds")
        raise ConfigError(f"agent.{key} and env.{key} are null ({label} gives no default {key}); "
                          f"set env.{key} or agent.{key} ({'one value, or ' if broadcast else ''}one per observation "
                          "dimension)")
    value = list(value)
    if broadcast and len(value) == 1:
        value = value * n_dims
    if len(value) != n_dims:
        one = "give one value, or one per dimension" if broadcast else "give one per dimension"
        raise ConfigError(
            f"agent.{key} has {len(value)} entries but the observation has {n_dims} dimensions; {one}"
        )
    return value


def mlp_parameters(spec: dict[str, Any], n_inputs: int, n_outputs: int) -> int:
    """Weights and biases of the network ``spec`` (a Hydra ``_target_`` mapping) if it is rl-lab's
    MLP, counted from its widths; another module's count is unknown before it is built: 0."""
    if spec.get("_target_") != "rl_lab.agents.networks.MLP":
        return 0
    widths = [n_inputs, *spec.get("hidden", []), n_outputs]
    return sum((a + 1) * b for a, b in zip(widths[:-1], widths[1:]))


def require_discrete(action_space: gymnasium.Space, agent: str) -> int:
    """Number of actions, or a clear error for a non-Discrete action space."""
    if not isinstance(action_space, gymnasium.spaces.Discrete):
        raise ValueError(f"agent {agent!r} acts in Discrete action spaces; env's action space is {action_space}")
    return int(action_space.n)
