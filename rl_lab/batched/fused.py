"""The whole env step as one compiled graph: ``agent.compile=true`` on an env with tensor physics.

Where the env can step as torch operations (``env.step_tensors``: CartPole) and the agent can
write its step as tensors (``agent.fused_step``: DQN with a plain ReLU MLP), the runner hands a
step to one call of one ``torch.compile(fullgraph=True)`` graph: the epsilon-greedy action, the
env's physics and autoreset, the replay's insert, the minibatch's gather, the TD loss and its
gradient, and Adam. The step's own Python (a few dozen array calls of the eager path, each with
its fixed cost) is gone, and Inductor fuses the elementwise work between the products.

What it keeps to (the contract of :mod:`rl_lab.batched`, and :mod:`rl_lab.batched.compiled`'s):

* *The eager path's state, in place.* The graph reads and writes the very arrays the eager path
  keeps: the env's ``state``, ``steps`` and ``prev_done``, the replay's arrays and positions
  (through ``torch.from_numpy`` views), the agent's flat parameters and Adam's moments. So
  checkpoints, evaluation, callbacks and every other reader see nothing new, and a run resumes
  on either path from a checkpoint of either.
* *The eager path's draws.* Every random number comes from the same per-run streams, drawn
  outside the graph in the same order and at the same calls as on the eager path (the
  exploration uniforms, the minibatch uniforms, each resetting sub-env's start state). The two
  paths therefore differ only in float rounding: the same seed on the same path repeats itself
  bit for bit, and between paths tests/test_fused.py bounds the difference.
* *Only what it computes exactly as the eager path would, up to rounding.* A configuration the
  graph does not cover (prioritized or n-step replay, another network, several updates a step)
  keeps the eager step with its update compiled, and says why, once.

Runs finish at different times. While every run is live the graph works on the arrays
themselves; once some have finished, a second graph (its number of runs dynamic) gathers the
live runs' rows, steps them and writes them back, so the tail of an experiment costs what its
live runs cost. A finished run's env is no longer stepped (the eager path steps it, masked),
except a lone live run's neighbour, stepped beside it so that one run needs no graph of its own.
The graphs' C++ wrapper (Inductor's ``cpp_wrapper``) calls the kernels without the Python
wrapper's per-call cost.
"""

from __future__ import annotations

import logging
from typing import Any, Callable

import numpy as np
import torch

from rl_lab.batched.compiled import adam_rows_, bias_corrections, compile_step
from rl_lab.batched.numerics import flush_denormals

log = logging.getLogger(__name__)


# ------------------------------------------------------------------ pieces traced into a graph
def replay_insert_(fields: dict[str, torch.Tensor], pos: torch.Tensor, size: torch.Tensor, learn: torch.Tensor,
                   rows: dict[str, torch.Tensor], runs: torch.Tensor | None = None) -> None:
    """Stores row i of each of ``rows`` at the next slot of run ``runs[i]``'s ring (None: run i),
    where ``learn[i]`` (:meth:`rl_lab.kit.replay.ReplayBuffer.add`, in place). A run that does not
    store writes its slot's own value back: one ``index_copy_`` of a row per run and field, which
    Inductor compiles to row writes, not a copy of the buffer."""
    R, C = fields["reward"].shape
    run = torch.arange(R, device=pos.device) if runs is None else runs
    slot = pos if runs is None else pos[runs]
    at = run * C + slot
    for name, row in rows.items():
        flat = fields[name].view(R * C, *fields[name].shape[2:])
        keep = learn.view(-1, *[1] * (row.dim() - 1))
        flat.index_copy_(0, at, torch.where(keep, row.to(flat.dtype), flat[at]))
    filled = size if runs is None else size[runs]
    write_rows_(pos, runs, torch.where(learn, (slot + 1) % C, slot))
    write_rows_(size, runs, torch.where(learn, torch.clamp(filled + 1, max=C), filled))


def replay_gather(fields: dict[str, torch.Tensor], size: torch.Tensor, u_RB: torch.Tensor,
                  runs: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """A uniform minibatch of each run's filled slots (of run ``runs[i]`` for row i), ``int(u size)``
    of the uniforms ``u_RB`` (:meth:`rl_lab.kit.replay.ReplayBuffer.slots`, float64 as there), each
    field ``(n, B, ...)``."""
    R, C = fields["reward"].shape
    run = torch.arange(R, device=size.device) if runs is None else runs
    n = torch.clamp(size[run], min=1)[:, None]
    slots = torch.minimum((u_RB * n).to(torch.int64), n - 1)
    at = run[:, None] * C + slots
    return {name: t.view(R * C, *t.shape[2:])[at] for name, t in fields.items() if name != "ended"}


def pick(t: torch.Tensor, runs: torch.Tensor | None, dim: int = 0) -> torch.Tensor:
    """The rows of ``runs`` along ``dim`` (a copy), or ``t`` itself for None (every run)."""
    return t if runs is None else t.index_select(dim, runs)


def write_rows_(t: torch.Tensor, runs: torch.Tensor | None, rows: torch.Tensor, dim: int = 0) -> None:
    """``rows`` written back into the rows ``runs`` of ``t`` (None: all of ``t``)."""
    if runs is None:
        t.copy_(rows)
    else:
        t.index_copy_(dim, runs, rows)


def tensor(x: np.ndarray) -> torch.Tensor:
    """A small per-step array as a tensor of its own (a schedule's output may be read-only)."""
    return torch.from_numpy(np.array(x))


# ------------------------------------------------------------------ DQN
class FusedDQNStep:
    """DQN's whole step on a tensor-physics env (see the module docstring). ``step`` takes the
    runner's observations, epsilons, the runs whose transition is learned from (live, not an
    autoreset step, still learning) and the live runs, and returns the env's ``(obs, reward, terminated, truncated)``
    as numpy; :meth:`settle` then records the losses and raises the step's divergence, if any, where
    the runner catches an agent's."""

    @classmethod
    def build(cls, agent: Any, env: Any) -> "FusedDQNStep | None":
        """The fused step of ``agent`` on ``env``, or None (and why, logged once) where the graph does
        not cover the configuration: the eager step then runs, its update compiled."""
        why = cls.not_covered(agent, env)
        if why:
            log.info("agent.compile: %s, so only the update is compiled (rl_lab/batched/fused.py)", why)
            return None
        return cls(agent, env)

    @staticmethod
    def not_covered(agent: Any, env: Any) -> str | None:
        cfg = agent.cfg
        checks = [
            (hasattr(env, "step_tensors") and getattr(env, "num_envs", None) == agent.num_runs,
             f"the whole step as one graph needs an env with tensor physics (CartPole), not {type(env).__name__}"),
            (agent.net.hand, "the whole step as one graph needs the plain ReLU MLP (agent.network's MLP, relu)"),
            (agent.n_actions == 2, "the whole step as one graph acts on two actions"),
            (agent.replay.per is None and cfg.n_step == 1, "agent.prioritized and agent.n_step > 1 are not in the graph"),
            (cfg.train_freq == 1 and cfg.gradient_steps == 1, "the graph takes one update per env step"),
            (str(agent.device) == "cpu", "the graph runs on the CPU"),
        ]
        return next((why for ok, why in checks if not ok), None)

    def __init__(self, agent: Any, env: Any):
        self.agent, self.env = agent, env
        self.betas, self.eps = agent.adam.betas, agent.adam.eps
        self.starts = np.zeros((4, env.num_envs))  # the resetting sub-envs' starts, drawn before each step
        self.fields = {name: torch.from_numpy(getattr(agent.replay, name))
                       for name in ("obs", "action", "reward", "next_obs", "terminated", "ended")}
        self.pos, self.size = torch.from_numpy(agent.replay.pos_R), torch.from_numpy(agent.replay.size_R)
        # the C++ wrapper calls the kernels without the Python wrapper's per-call cost, and compiles sooner
        self._graph: Callable[..., Any] = compile_step(self._step_graph, options={"cpp_wrapper": True})
        agent.learner.uncompiled()  # the graph traces the update's arithmetic itself
        self._pending: tuple[np.ndarray, np.ndarray, np.ndarray | None] | None = None

    def _step_graph(self, runs, obs, u_act, epsilon, learn, active, u_slots, step_size, bias2_sqrt,
                    state, steps, prev_done, starts, online, target, grad, exp_avg, exp_avg_sq):
        """The step's arithmetic for the runs ``runs`` (None: all; else a gathered, compacted step of
        the live ones, their rows written back): acting, the env, the replay, the update, Adam."""
        agent = self.agent
        obs, u_act, epsilon, learn, active, u_slots, step_size, bias2_sqrt = (
            pick(t, runs) for t in (obs, u_act, epsilon, learn, active, u_slots, step_size, bias2_sqrt))
        env_rows = (pick(state, runs, 1), pick(steps, runs), pick(prev_done, runs))
        weights = [pick(t, runs) for t in (online, target, exp_avg, exp_avg_sq)]
        q = agent.net.forward(agent.net.views(weights[0]), obs[:, None])[:, 0]
        q0, q1 = q[:, 0], q[:, 1]
        # rl_lab.agents.value_based.two_action_epsilon_greedy, as tensors
        action = torch.where((u_act[:, 0] < epsilon) | (q0 == q1), u_act[:, 1] >= 0.5, q1 > q0).to(torch.int64)
        next_obs, reward, terminated, truncated = self.env.step_tensors(*env_rows, pick(starts, runs, 1), action)
        replay_insert_(self.fields, self.pos, self.size, learn,
                       {"obs": obs, "action": action, "reward": reward, "next_obs": next_obs,
                        "terminated": terminated, "ended": terminated | truncated}, runs)
        # the update of every run computed, the active ones' kept: one graph whether or not any learns
        b = replay_gather(self.fields, self.size, u_slots, runs)
        grad = grad if runs is None else torch.empty_like(weights[0])
        loss, _ = agent.learner._regress(weights[0], weights[1], grad, b["obs"], b["action"], b["reward"],
                                         b["next_obs"], b["terminated"].to(torch.float32), None, None)
        loss = torch.where(active, loss, float("nan"))
        adam_rows_(weights[0], grad, weights[2], weights[3], active & torch.isfinite(loss), step_size, bias2_sqrt,
                   betas=self.betas, eps=self.eps)
        if runs is not None:
            for whole, rows, dim in zip((state, steps, prev_done), env_rows, (1, 0, 0)):
                write_rows_(whole, runs, rows, dim)
            for whole, rows in zip((online, exp_avg, exp_avg_sq), (weights[0], weights[2], weights[3])):
                write_rows_(whole, runs, rows)
        return next_obs, reward, terminated, truncated, loss

    def step(self, obs_NO: np.ndarray, epsilon_R: np.ndarray, learn_R: np.ndarray, live_R: np.ndarray):
        """One env step of the live runs (the others' envs stay as they are); the eager path's draws
        and counters (OffPolicyAgent.learn, DQN.update). Returns every sub-env's rows, a run that is
        not live with its observation as it was and no reward."""
        agent, env = self.agent, self.env
        live = np.flatnonzero(live_R)
        # every run live: the graph on the arrays themselves; else a second graph on the live runs'
        # gathered rows, its number of runs dynamic (a lone live run is stepped beside a finished one,
        # masked: Inductor would compile sizes 0 and 1 apart). One dynamic graph for every step was
        # measured slower at every number of live runs.
        if live.size == 1 < agent.num_runs:
            live = np.sort(np.append(live, np.flatnonzero(~live_R)[0]))
        runs = None if live.size == agent.num_runs else torch.from_numpy(live)
        if runs is not None:
            torch._dynamo.mark_dynamic(runs, 0)
        u_act = agent._explore.next()
        env.draw_resets(self.starts, live_R)
        if not env.state.flags.c_contiguous:  # a reset leaves it transposed; the graph wants one layout
            env.state = np.ascontiguousarray(env.state)
        active = agent.count_step(learn_R[:, None], epsilon_R)  # train_freq is 1: never None
        u_slots = agent.slot_uniforms()
        update = bool(active.any())
        lr_R, t_R = agent._count_step(active) if update else (np.zeros(agent.num_runs), agent.updates_R)
        step_size, bias2_sqrt = bias_corrections(lr_R, t_R, self.betas)
        with torch.no_grad(), flush_denormals():
            out = self._graph(runs, torch.from_numpy(np.ascontiguousarray(obs_NO, dtype=np.float32)), tensor(u_act),
                              tensor(epsilon_R), torch.from_numpy(learn_R), torch.from_numpy(active), tensor(u_slots),
                              step_size, bias2_sqrt, torch.from_numpy(env.state), torch.from_numpy(env.steps),
                              torch.from_numpy(env.prev_done), torch.from_numpy(self.starts), agent.online,
                              agent.target, agent.grad, agent.adam_m, agent.adam_v)
        next_obs, reward, terminated, truncated, loss = (t.numpy() for t in out)
        if runs is not None:
            next_obs, reward, terminated, truncated, loss = self._widen(live, obs_NO, next_obs, reward, terminated,
                                                                        truncated, loss)
        agent.gradient_steps += 1  # as OffPolicyAgent.learn counts them: every step, learning or not
        if update:
            loss = loss.astype(np.float64)
            stepped = active & np.isfinite(loss)  # the others kept their step counts (StackedAdam.step)
            agent.adam_t.copy_(torch.from_numpy(np.where(stepped | ~active, t_R, t_R - 1)).to(agent.adam_t.dtype))
        self._pending = (learn_R, active, loss if update else None)
        return next_obs, reward, terminated, truncated

    @staticmethod
    def _widen(live: np.ndarray, obs_NO: np.ndarray, next_obs, reward, terminated, truncated, loss):
        """A compacted step's rows as every sub-env's: the runs not stepped keep their observation."""
        N = len(obs_NO)
        wide = [np.array(obs_NO, dtype=np.float32), np.zeros(N, np.float32), np.zeros(N, bool), np.zeros(N, bool),
                np.full(N, np.nan, np.float32)]
        for whole, rows in zip(wide, (next_obs, reward, terminated, truncated, loss)):
            whole[live] = rows
        return wide

    def settle(self) -> None:
        """The step's losses recorded (DQN's ``_settle``: a run whose loss is not finite took no
        step and raises :class:`~rl_lab.agents.base.DivergenceError`), then the target's sync by
        env steps (``agent.target_update=steps``; by episodes it follows the runner's episode ends),
        in DQN.learn's order."""
        agent = self.agent
        learn_R, active, loss = self._pending
        self._pending = None
        if loss is not None:
            agent.metrics = {"loss": agent._settle(active, loss)}
        agent.sync_by_steps(learn_R)
