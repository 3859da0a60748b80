"""The compiled path: an update's arithmetic as one ``torch.compile`` graph (``agent.compile=true``).

A batched update at a few runs is many small kernels, and each eager call's dispatch costs as
much as its arithmetic. Under ``torch.compile(fullgraph=True)`` (Inductor's C++ backend on the
CPU) the elementwise work between the matrix products fuses into a few loops and the Python
between them is gone. The eager path stays the reference (``agent.compile=false``, the default);
the compiled one is experimental, and not yet faster as a whole command
(``benchmarks/bench_compile.py``; docs/benchmarks.md says what is known of why).

What this module keeps to (the contract of :mod:`rl_lab.batched`, with one change):

* *Same path, same numbers.* A compiled run with the same seed repeats itself bit for bit,
  and resumes bit-identically: Inductor generates the same kernels for the same shapes.
* *Between paths: a tolerance, not bits.* Fused loops sum and round in another order than
  eager kernels; tests hold one compiled update to the eager one within a stated tolerance,
  and ``benchmarks/bench_compile.py`` holds the compiled path's summary inside the eager path's
  confidence interval. ``benchmarks/digests.json`` keeps the eager path's digests.
* *Only the update's arithmetic is a graph.* Parameters, optimizer state (torch's fused Adam)
  and the replay stay outside it; the one input the graph writes is the gradient buffer, once and
  whole. On an env with tensor physics (CartPole) :mod:`rl_lab.batched.fused` takes the whole
  env step as one graph instead, which writes parameters, moments, the env and the replay in place.
* *Compiled once per shape, cached on disk.* Inductor's caches go to ``outputs/compile_cache``
  of the directory rl-lab was started in (``TORCHINDUCTOR_CACHE_DIR`` set by the user wins), so a
  second experiment of the same shapes loads its kernels instead of compiling them; a change of
  the number of runs a step computes (an update restricted to its active runs) recompiles once
  with that size dynamic.

Code traced into a graph asks :func:`in_graph` where it must differ from eager code: an
``out=`` argument, which Dynamo cannot trace, becomes a value copied in afterwards. (Narrow
products written as a broadcast multiply and a sum, for Inductor to fuse, ran slower than its
``bmm`` calls: the update's products stay ``bmm``.)
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Callable, TypeVar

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


def compile_step(fn: F, options: dict[str, Any] | None = None) -> F:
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
    return torch.compile(fn, fullgraph=True, options=options)  # options: Inductor's settings for this graph
