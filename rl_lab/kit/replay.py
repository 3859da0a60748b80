"""A replay buffer for R runs at once, any observation and action shape.

Run k's buffer is row k of ``(R, capacity, ...)`` arrays: a ring that overwrites its oldest
transition once full, as Stable-Baselines3's ``ReplayBuffer`` does for one run. A minibatch
draws B slots per run uniformly from that run's filled slots, from the caller's uniforms (one
stream per run), so run k's batches depend on run k only.

**n-step returns** (``sample(u, n_step=n, gamma=g)``; Sutton and Barto 2018, sec. 7.1; the
Rainbow agent's multi-step targets): slot i's transition becomes ``(s_i, a_i, sum_{k<m} g^k
r_{i+k}, s'_{i+m-1}, d_{i+m-1})`` with ``discount = g^m``, where m <= n stops at the end of an
episode (a termination, or a truncation, after which the target bootstraps from the state it
was cut in) and at the run's newest transition. Every minibatch carries ``discount`` (g for
n = 1), so a target is ``r + discount (1 - d) V(s')`` either way.

**Prioritized replay** (``prioritized={"alpha": ..., "eps": ...}``; Schaul et al. 2016,
proportional, :mod:`rl_lab.kit.prioritized`): the slots are drawn by each run's sum tree
instead, ``sample(u, beta_R=...)`` adds each sample's importance ``weight`` and its ``slot``,
a new transition gets the run's largest priority so far, and the algorithm hands the
minibatch's TD errors back with :meth:`ReplayBuffer.update_priorities`.

>>> import numpy as np
>>> buf = ReplayBuffer(num_runs=2, capacity=3, obs_shape=(1,), action_shape=(2,))
>>> for t in range(4):  # run 1 stores every step, run 0 every other
...     obs = np.full((2, 1), t, np.float32)
...     buf.add(np.array([t % 2 == 0, True]), obs, np.zeros((2, 2)), np.ones(2), obs + 1, np.zeros(2, bool))
>>> buf.size_R.tolist(), buf.obs[1, :, 0].tolist()  # run 1's ring has overwritten its first slot
([2, 3], [3.0, 1.0, 2.0])
>>> batch = buf.sample(np.array([[0.0, 0.99], [0.5, 0.1]]))
>>> batch["obs"][..., 0].tolist()
[[0.0, 2.0], [1.0, 3.0]]
"""

from __future__ import annotations

from typing import Any

import numpy as np

from rl_lab.kit.prioritized import PrioritizedReplay

FIELDS = ("obs", "action", "reward", "next_obs", "terminated", "ended")


class ReplayBuffer:
    """``(R, capacity, ...)`` arrays of observations, actions, rewards, next observations,
    termination flags and episode ends (terminated or truncated); ``pos_R`` the next slot and
    ``size_R`` the filled slots of each run; ``per`` the priorities with ``prioritized``."""

    def __init__(self, *, num_runs: int, capacity: int, obs_shape: tuple[int, ...], action_shape: tuple[int, ...] = (),
                 action_dtype: Any = np.float32, obs_dtype: Any = np.float32, prioritized: dict[str, float] | None = None):
        R, C = num_runs, capacity
        self.per = None if prioritized is None else PrioritizedReplay(R, C, alpha=prioritized["alpha"],
                                                                       eps=prioritized["eps"])
        self.num_runs, self.capacity = R, C
        self.obs = np.zeros((R, C, *obs_shape), obs_dtype)
        self.next_obs = np.zeros((R, C, *obs_shape), obs_dtype)
        self.action = np.zeros((R, C, *action_shape), action_dtype)
        self.reward = np.zeros((R, C), np.float32)
        self.terminated = np.zeros((R, C), bool)
        self.ended = np.zeros((R, C), bool)
        self.pos_R = np.zeros(R, np.int64)
        self.size_R = np.zeros(R, np.int64)

    @staticmethod
    def nbytes(*, num_runs: int, capacity: int, obs_shape: tuple[int, ...], action_shape: tuple[int, ...] = (),
               action_itemsize: int = 4, obs_itemsize: int = 4) -> int:
        """What the arrays take, before they are made (rl_lab.resources)."""
        per_slot = 2 * int(np.prod(obs_shape)) * obs_itemsize + int(np.prod(action_shape)) * action_itemsize + 4 + 2
        return num_runs * capacity * per_slot

    def add(self, mask_R: np.ndarray, obs: np.ndarray, action: np.ndarray, reward: np.ndarray,
            next_obs: np.ndarray, terminated: np.ndarray, ended: np.ndarray | None = None) -> None:
        """Stores row k of each ``(R, ...)`` argument in run k's buffer, for the runs in ``mask_R``
        (``ended``: the episode ended there, terminated or truncated; None: where terminated)."""
        runs = np.flatnonzero(mask_R)
        if runs.size == 0:
            return
        slots = self.pos_R[runs]
        if self.per is not None:  # the run's largest priority so far
            self.per.add(runs, slots)
        ended = terminated if ended is None else ended
        for name, value in zip(FIELDS, (obs, action, reward, next_obs, terminated, ended)):
            getattr(self, name)[runs, slots] = np.asarray(value)[runs]
        self.pos_R[runs] = (slots + 1) % self.capacity
        self.size_R[runs] = np.minimum(self.size_R[runs] + 1, self.capacity)

    @property
    def array_bytes(self) -> int:
        """What the buffer's arrays take (what :meth:`share_memory` moves)."""
        return sum(getattr(self, name).nbytes for name in FIELDS)

    def share_memory(self) -> None:
        """Moves the arrays into shared memory, contents kept: processes forked afterwards
        (:mod:`rl_lab.batched.workers`) read what this one writes."""
        import torch  # only the worker processes' path needs it

        for name in FIELDS:
            array = getattr(self, name)
            shared = torch.from_numpy(array.copy()).share_memory_()
            setattr(self, name, shared.numpy())

    def slots(self, u_RB: np.ndarray) -> np.ndarray:
        """``(R, B)`` slots drawn uniformly from each run's filled ones, ``int(u size)`` of the
        uniforms ``u_RB`` in [0, 1) (slot 0 for a run with nothing stored)."""
        size = np.maximum(self.size_R, 1)[:, None]
        return np.minimum((u_RB * size).astype(np.int64), size - 1)

    def sample(self, u_RB: np.ndarray, *, n_step: int = 1, gamma: float = 1.0,
               beta_R: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """A minibatch of B transitions per run (:meth:`slots`), each field ``(R, B, ...)``, with
        n-step returns and their ``discount`` (see the module docstring); prioritized: drawn by
        the priorities, with ``weight`` (importance, exponent ``beta_R``) and ``slot``."""
        slots, w = self.draw(u_RB, beta_R)
        if w is None:
            return self.gather(slots, n_step=n_step, gamma=gamma)
        return {**self.gather(slots, n_step=n_step, gamma=gamma), "weight": w.astype(np.float32), "slot": slots}

    def draw(self, u_RB: np.ndarray, beta_R: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        """The ``(R, B)`` slots of a minibatch, uniform (:meth:`slots`) or, prioritized, by the
        priorities with their importance weights (float64; None when uniform)."""
        if self.per is None:
            return self.slots(u_RB), None
        return self.per.sample(u_RB, self.size_R, np.asarray(beta_R, dtype=np.float64))

    def update_priorities(self, slots_RB: np.ndarray, td_abs_RB: np.ndarray, mask_R: np.ndarray | None = None) -> None:
        """Prioritized: the sampled slots' new priorities (|delta| + eps)^alpha, for the runs in
        ``mask_R`` (None: all)."""
        runs = np.arange(self.num_runs) if mask_R is None else np.flatnonzero(mask_R)
        if runs.size:
            self.per.update(runs, np.asarray(slots_RB)[runs], np.abs(np.asarray(td_abs_RB))[runs])

    def gather(self, slots_RB: np.ndarray, *, n_step: int = 1, gamma: float = 1.0,
               runs: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """The transitions at ``slots_RB``, row k of it in run k's buffer (or in run ``runs[k]``'s)."""
        rows = (np.arange(self.num_runs) if runs is None else np.asarray(runs))[:, None]
        out = {name: getattr(self, name)[rows, slots_RB] for name in FIELDS if name != "ended"}
        if n_step == 1:
            out["discount"] = np.full(slots_RB.shape, gamma, np.float32)
            return out
        # the transitions stored after slot i: up to the run's newest, pos - 1
        after = (self.pos_R[rows] - 1 - slots_RB) % self.capacity
        going = np.ones(slots_RB.shape, bool)
        ret, discount, last = np.zeros(slots_RB.shape), np.ones(slots_RB.shape), slots_RB
        for k in range(n_step):
            idx = (slots_RB + k) % self.capacity
            step = going & (k <= after)
            ret += np.where(step, discount * self.reward[rows, idx], 0.0)
            discount = np.where(step, discount * gamma, discount)
            last = np.where(step, idx, last)
            going = step & ~self.ended[rows, idx]
        out.update(reward=ret.astype(np.float32), next_obs=self.next_obs[rows, last],
                   terminated=self.terminated[rows, last], discount=discount.astype(np.float32))
        return out

    # ---------------------------------------------------------------- state
    def state_dict(self) -> dict[str, Any]:
        """The filled part of every run's ring (the slots below the largest ``size_R``) and
        the positions: a resumed buffer samples what this one would."""
        used = int(self.size_R.max(initial=0))
        state = {**{name: getattr(self, name)[:, :used].copy() for name in FIELDS},
                 "pos_R": self.pos_R.copy(), "size_R": self.size_R.copy()}
        if self.per is not None:
            state["per"] = self.per.state_dict()
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        used = np.asarray(state["obs"]).shape[1]
        if used > self.capacity:
            raise ValueError(f"replay: a saved buffer of {used} slots per run, capacity {self.capacity}")
        for name in FIELDS:
            getattr(self, name)[:, :used] = np.asarray(state[name] if name in state else state["terminated"])
        self.pos_R[...] = np.asarray(state["pos_R"])
        self.size_R[...] = np.asarray(state["size_R"])
        if self.per is not None:
            if "per" not in state:
                raise ValueError("replay: prioritized, but the saved buffer holds no priorities")
            self.per.load_state_dict(state["per"])
