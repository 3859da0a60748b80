"""Prioritized experience replay for R runs at once: one sum tree per run, as rows of one array.

Schaul, Quan, Antonoglou and Silver 2016, "Prioritized Experience Replay"
(https://arxiv.org/abs/1511.05952), the proportional variant:

    p_i = (|delta_i| + eps)^alpha,   P(i) = p_i / sum_j p_j,
    w_i = (N P(i))^-beta / max_j w_j   (j over the minibatch: the paper's Algorithm 1),

with N the run's filled slots, a new transition stored at the largest priority
the run has had so far (1 before any), the priorities of a minibatch's
transitions set from the TD errors of the learning step that used them, and
beta a schedule over the run's env steps (``agent.per_beta``, rl_lab/schedules.py).

**Layout.** The trees of all R runs are the rows of one float64 ``(R, 2 P)``
array, P the capacity rounded up to a power of two: node 1 is a run's total,
node i has the children 2i and 2i + 1, and slot s's priority is leaf P + s
(slots the run has not filled, and the padding beyond the capacity, hold 0,
so they are never drawn). Every operation is vectorised over the runs and the
minibatch (numpy on flat indices into the array) and loops over the log2(P)
tree levels only: setting B leaves of each run writes the leaves, then
recomputes each level's parents as the sum of their two children (so
duplicate slots in a batch, and float rounding, never leave a parent off its
children's sum).

**Sampling** is Schaul's stratified draw: a run's total is split into B equal
segments and one mass is drawn uniformly in each, ``m_b = (b + u_b) T / B``,
then walked down the tree (left when ``m`` is below the left child's sum,
otherwise right with the left sum taken off). Each draw's marginal is still
P(i) (the expected count of slot i in a batch is B P(i)) and the batch spreads
over the priority mass with less variance than B independent draws. The
uniforms ``u`` are the caller's: DQN gives each run its own stream, so run k's
draws depend on run k only.
"""

from __future__ import annotations

from typing import Any

import numpy as np


class PrioritizedReplay:
    """The priorities of R replay buffers of ``capacity`` slots each (the transitions
    themselves stay in the agent's buffer): ``add`` new slots at the run's max priority,
    ``sample`` a minibatch per run with its importance weights, ``update`` the sampled
    slots from their new TD errors. See the module docstring."""

    def __init__(self, num_runs: int, capacity: int, *, alpha: float, eps: float):
        self.num_runs, self.capacity, self.alpha, self.eps = num_runs, capacity, float(alpha), float(eps)
        self.levels = max(0, (capacity - 1).bit_length())
        self.leaves = 1 << self.levels  # P: the capacity rounded up to a power of two
        self.tree = np.zeros((num_runs, 2 * self.leaves))
        self.max_R = np.ones(num_runs)  # the largest priority each run has had (Schaul's p_1 = 1)
        self._base_R = np.arange(num_runs, dtype=np.int64) * 2 * self.leaves  # row offsets into the flat tree

    # --------------------------------------------------------------- writes
    def priority(self, td_abs: np.ndarray) -> np.ndarray:
        """p = (|delta| + eps)^alpha."""
        return (np.abs(np.asarray(td_abs, dtype=np.float64)) + self.eps) ** self.alpha

    def set(self, runs: np.ndarray, slots_NB: np.ndarray, p_NB: np.ndarray) -> None:
        """Sets the priorities of slots ``slots_NB[n]`` of run ``runs[n]`` to ``p_NB[n]`` and
        recomputes their ancestors, level by level."""
        slots = np.asarray(slots_NB, dtype=np.int64).reshape(len(runs), -1)
        base = np.repeat(self._base_R[np.asarray(runs, dtype=np.int64)], slots.shape[1])
        node = slots.reshape(-1) + self.leaves
        np.put(self.tree, base + node, np.broadcast_to(np.asarray(p_NB, dtype=np.float64), slots.shape).reshape(-1))
        pairs = self.tree.reshape(-1, 2)  # row base/2 + n: the children 2n, 2n + 1 of node n
        half = base // 2
        for _ in range(self.levels):
            node >>= 1
            children = pairs.take(half + node, axis=0)
            np.put(self.tree, base + node, children[:, 0] + children[:, 1])

    def add(self, runs: np.ndarray, slots: np.ndarray) -> None:
        """New transitions in slot ``slots[n]`` of run ``runs[n]``: the run's max priority so far."""
        runs = np.asarray(runs, dtype=np.int64)
        self.set(runs, np.asarray(slots)[:, None], self.max_R[runs][:, None])

    def update(self, runs: np.ndarray, slots_NB: np.ndarray, td_abs_NB: np.ndarray) -> None:
        """After a learning step: the slots it used get (|delta| + eps)^alpha of their new TD
        errors, and each run's max priority follows."""
        runs = np.asarray(runs, dtype=np.int64)
        if runs.size == 0:
            return
        p = self.priority(td_abs_NB)
        self.set(runs, slots_NB, p)
        self.max_R[runs] = np.maximum(self.max_R[runs], p.max(axis=1))

    # ---------------------------------------------------------------- reads
    def probabilities(self) -> np.ndarray:
        """P(i) of every slot, ``(R, capacity)`` (0 for an empty run)."""
        total = self.tree[:, 1:2]
        leaves = self.tree[:, self.leaves : self.leaves + self.capacity]
        return np.divide(leaves, total, out=np.zeros_like(leaves), where=total > 0)

    def sample(self, u_RB: np.ndarray, size_R: np.ndarray, beta_R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One stratified minibatch per run from the uniforms ``u_RB`` in [0, 1): the slots
        ``(R, B)`` and their importance weights ``(R, B)`` (each run's largest is 1). A run
        with an empty buffer gets slot 0 and weights 1 (it does not learn from them)."""
        R, B = u_RB.shape
        flat = self.tree.reshape(-1)
        base = self._base_R[:, None]
        total = self.tree[:, 1:2]
        mass = (np.arange(B) + u_RB) * (total / B)
        node = np.ones((R, B), dtype=np.int64)
        for _ in range(self.levels):
            node <<= 1
            left = flat.take(base + node)
            right = mass >= left
            mass -= left * right  # exact: minus left, or minus 0
            node += right
        # float rounding at a segment's edge can walk past the last filled slot (priority 0)
        size = np.maximum(np.asarray(size_R, dtype=np.int64), 1)[:, None]
        slots = np.minimum(node - self.leaves, size - 1)
        p = flat[base + self.leaves + slots]
        with np.errstate(divide="ignore", invalid="ignore"):
            w = (size * (p / total)) ** -np.asarray(beta_R, dtype=np.float64)[:, None]
            w = w / w.max(axis=1, keepdims=True)
        return slots, np.where(np.isfinite(w), w, 1.0)

    # ---------------------------------------------------------------- state
    def state_dict(self) -> dict[str, Any]:
        return {"tree": self.tree.copy(), "max_R": self.max_R.copy()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        tree = np.asarray(state["tree"], dtype=np.float64)
        if tree.shape != self.tree.shape:
            raise ValueError(f"prioritized replay: a tree of shape {tree.shape}, expected {self.tree.shape}")
        self.tree[...] = tree
        self.max_R[...] = np.asarray(state["max_R"], dtype=np.float64)
