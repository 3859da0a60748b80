"""Numerics of the batched step: how rl-lab's array code stays fast at a few runs.

At a handful of runs a vector step is a few dozen numpy calls on arrays of a few entries, and
each call's fixed cost, not its arithmetic, is the step's time. A ufunc whose operands share
one shape and one dtype takes numpy's shortest path; a Python float, an array that broadcasts
(a per-dimension row against ``(R, D)`` observations) or a mixed dtype each add a conversion or
an iterator set-up that, at these sizes, costs as much again as the operation
(``benchmarks/bench_numerics.py`` prints the figures).

The first remedy is data, not a second code path: the constants an expression multiplies by are made
once as arrays of the shape they meet (:func:`like`). Every entry holds the same value as the
scalar or the row it replaces, and numpy's elementwise ``+ - * /``, comparisons, ``floor``,
``maximum`` and ``minimum`` round each entry alone, so the results are the same bits: the
tests that hold a batched env or agent to Gymnasium or to a single-run loop bit for bit hold
unchanged.

**One index, not three.** Fancy indexing with a (run, state, action) triple of index arrays
costs several times a one-index take on the same table's flat view; the tabular agent finds
its flat indices in the grid's own dot product (``rl_lab/agents/tabular_q.py``).

**Few rows as Python floats.** Where an env's step is a few dozen ufuncs on a handful of
sub-envs, the calls' fixed cost exceeds the whole arithmetic done one row at a time on Python
floats, so CartPole steps up to ``ROWS_MAX`` sub-envs that way (``rl_lab/envs/cartpole.py``).
Python's float is an IEEE double rounding ``+ - * /`` as numpy's float64 does, and
``math.cos``/``math.sin`` are the C library's functions that numpy's float64 loops call, so
the two paths give the same bits; the env's bit-for-bit test against Gymnasium runs both.

**Denormals.** Adam's first moment of a parameter whose gradient is 0 (a dead ReLU unit)
decays by 0.9 per step into denormal floats, and arithmetic on denormals is many times slower
on x86 CPUs: after some thousands of updates a torch agent's update would slow down several-fold
(``benchmarks/bench_dqn.py`` prints the update time). :func:`flush_denormals` around an update
flushes them to zero, which changes values below 1.2e-38 only.
"""

from __future__ import annotations

import contextlib
from typing import Iterator, Sequence

import numpy as np

SMALL = 4096  # entries up to which a constant is worth its own array of the operands' shape


def like(values: Sequence[np.ndarray], shape: tuple[int, ...]) -> tuple[np.ndarray, ...]:
    """Each of ``values`` (a row that broadcasts against ``shape``) as a contiguous array of
    ``shape``, or unchanged where ``shape`` has more than :data:`SMALL` entries (there the
    broadcast's cost is small beside the arithmetic, and the copies would not be).

    >>> low, high = like([np.array([0.0, -1.0]), np.array([2.0])], (3, 2))
    >>> low.tolist(), high.shape
    ([[0.0, -1.0], [0.0, -1.0], [0.0, -1.0]], (3, 2))
    >>> like([np.array([0.5])], (10_000,))[0].shape
    (1,)
    """
    if int(np.prod(shape)) > SMALL:
        return tuple(values)
    return tuple(np.ascontiguousarray(np.broadcast_to(v, shape)) for v in values)


@contextlib.contextmanager
def flush_denormals() -> Iterator[None]:
    """Torch flushes denormal floats to zero inside the block (a per-thread CPU flag, switched
    off again afterwards; a no-op where the CPU has no such flag). See the module docstring."""
    import torch  # only torch agents call this: the numpy agents never import torch

    flushed = torch.set_flush_denormal(True)
    try:
        yield
    finally:
        if flushed:
            torch.set_flush_denormal(False)


# a zero-weight-padded batch's length is a multiple of this (see padded_length)
PACK = 64


def padded_length(m: int, block: int = PACK) -> int:
    """``m`` rounded up to a multiple of ``block``: the length of a batch of ``m`` cells (the
    most any run has) padded with zero-weight cells. Vectorised sums add in blocks; padding in
    whole blocks leaves a run's partial sums as they are, so its numbers do not depend on how
    much padding its neighbours cause (unpadded, a REINFORCE run's last bits drifted after
    some 50 updates)."""
    return -(-m // block) * block
