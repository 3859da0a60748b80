"""The compiled path: an update's arithmetic as one ``torch.compile`` graph (``agent.compile=true``).

A batched update at a few runs is many small kernels, and each eager call's dispatch costs as
much as its arithmetic. Under ``torch.compile(fullgraph=True)`` (Inductor's C++ backend on the
CPU) the elementwise work between the matrix products fuses into a few loops and the Python
between them is gone. The eager path stays the reference (``agent.compile=false``, the default).
DQN's compiled update alone was not faster as a whole command (``benchmarks/bench_compile.py``);
its whole env step is (:mod:`rl_lab.batched.fused`), and so is PPO's whole minibatch step,
:class:`rl_lab.batched.graph_step.GraphGradientStep` (``benchmarks/bench_ppo.py --compile false,true``; figures in
docs/benchmarks.md).

What this module keeps to (the contract of :mod:`rl_lab.batched`, with one change):

* *Same path, same numbers.* A compiled run with the same seed repeats itself bit for bit,
  and resumes bit-identically: Inductor generates the same kernels for the same shapes.
* *Between paths: a tolerance, not bits.* Fused loops sum and round in another order than
  eager kernels; tests hold one compiled update to the eager one within a stated tolerance,
  and ``benchmarks/bench_compile.py`` holds the compiled path's summary inside the eager path's
  confidence interval. ``benchmarks/digests.json`` keeps the eager path's digests.
* *What a graph writes.* DQN's compiled update writes only the gradient buffer, once and
  whole; parameters, optimizer state (torch's fused Adam) and the replay stay outside it. On an
  env with tensor physics (CartPole) :mod:`rl_lab.batched.fused` takes DQN's whole env step as
  one graph instead, which writes parameters, moments, the env and the replay in place. PPO's
  :mod:`rl_lab.batched.graph_step` writes the parameters, the gradient buffer and Adam's moments of
  its rows in place; the step counts are counted outside, from the runs it says stepped.
* *Compiled once per shape, cached on disk.* Inductor's caches go to ``outputs/compile_cache``
  of the directory rl-lab was started in (``TORCHINDUCTOR_CACHE_DIR`` set by the user wins), so a
  second experiment of the same shapes loads its kernels instead of compiling them; a change of
  the number of runs a step computes (an update restricted to its active runs) recompiles once
  with that size dynamic.

Code traced into a graph asks :func:`in_graph` where it must differ from eager code: an
``out=`` argument, which Dynamo cannot trace, becomes a value copied in afterwards, and a
narrow head takes its plain product (:func:`rl_lab.batched.heads.stacked_head`). (Narrow
products written as a broadcast multiply and a sum, for Inductor to fuse, ran slower than its
``bmm`` calls: the update's products stay ``bmm``.)
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Callable, TypeVar

import numpy as np
import torch

from rl_lab.config import ConfigError, compiler_missing

F = TypeVar("F", bound=Callable)
CACHE_ENV = "TORCHINDUCTOR_CACHE_DIR"


class CompileUnavailable(ConfigError):
    """``agent.compile=true`` where this machine cannot compile (no C++ compiler)."""


def in_graph() -> bool:
    """Whether the caller is being traced by ``torch.compile`` (it then runs as one graph)."""
    return torch.compiler.is_compiling()


def cache_dir() -> Path:
    """Where Inductor keeps compiled kernels: ``$TORCHINDUCTOR_CACHE_DIR``, else ``outputs/compile_cache``."""
    return Path(os.environ.get(CACHE_ENV) or Path.cwd() / "outputs" / "compile_cache")


def compile_step(fn: F, options: dict[str, Any] | None = None, dynamic: bool | None = None) -> F:
    """``fn`` under ``torch.compile(fullgraph=True)``, its kernels cached under :func:`cache_dir`.

    Inductor compiles in this process (no compile workers): agents' helper processes are forked
    (``agent.workers``), and each compiles its own share's shapes on its first step."""
    missing = compiler_missing()
    if missing:
        raise CompileUnavailable(f"agent.compile: {missing}")
    os.environ.setdefault(CACHE_ENV, str(cache_dir()))
    import torch._dynamo.config as dynamo
    import torch._inductor.config as inductor

    inductor.compile_threads = 1
    # one graph per agent config and shape: a process that builds many (a search's trials) must
    # not run past Dynamo's limit of 8, where it would silently go back to eager arithmetic
    dynamo.recompile_limit = max(dynamo.recompile_limit, 64)
    # options: Inductor's settings for this graph; dynamic=False: a graph per shape, never a dynamic one
    return torch.compile(fn, fullgraph=True, options=options, dynamic=dynamic)


def adam_rows_(params: torch.Tensor, grad: torch.Tensor, exp_avg: torch.Tensor, exp_avg_sq: torch.Tensor,
               step_R: torch.Tensor, step_size_R: torch.Tensor, bias2_sqrt_R: torch.Tensor, *,
               betas: tuple[float, float], eps: float) -> None:
    """One Adam step of the rows ``step_R`` of ``(R, P)`` tensors, in place (torch's single-tensor
    Adam's operations, :class:`rl_lab.batched.stacked.StackedAdam`); the others keep theirs. The bias
    corrections come in per run, computed outside: traced, ``beta ** t`` was recomputed in every
    iteration of the parameter loop, which made Adam the step's slowest kernel
    (benchmarks/bench_compiled_step.py)."""
    b1, b2 = betas
    keep = step_R[:, None]
    m = torch.lerp(exp_avg, grad, 1 - b1)
    v = exp_avg_sq * b2 + (1 - b2) * grad * grad
    p = params - step_size_R[:, None] * (m / (v.sqrt() / bias2_sqrt_R[:, None] + eps))
    exp_avg.copy_(torch.where(keep, m, exp_avg))
    exp_avg_sq.copy_(torch.where(keep, v, exp_avg_sq))
    params.copy_(torch.where(keep, p, params))


def bias_corrections(lr_R: np.ndarray, t_R: np.ndarray, betas: tuple[float, float]) -> tuple[torch.Tensor, torch.Tensor]:
    """Adam's step sizes ``lr / (1 - beta1^t)`` and ``sqrt(1 - beta2^t)`` per run, as float32
    tensors (a run that has not stepped yet counts as t = 1: masked, but finite)."""
    t = np.maximum(np.asarray(t_R, dtype=np.float64), 1.0)
    b1, b2 = betas
    step_size = np.asarray(lr_R, dtype=np.float64) / (1 - b1 ** t)
    return (torch.from_numpy(step_size.astype(np.float32)), torch.from_numpy(np.sqrt(1 - b2 ** t).astype(np.float32)))
