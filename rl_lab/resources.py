"""The memory an experiment's arrays will take, estimated before any of them is allocated.

An experiment allocates per run: the runner's per-episode results, each sub-env's state and
generator, and the agent's state (a Q table, a replay buffer, a rollout, networks and their
optimizer moments). :func:`check_memory` adds these up from the config and the env's spaces
(one probe sub-env, not R of them) and refuses, in one line naming ``runner.runs``, an
experiment that would not fit in the memory the machine has free, before a minute is spent
creating millions of generators. Each agent class tells its own part through the classmethod
``memory_bytes`` (:meth:`rl_lab.agents.base.Agent.memory_bytes`).
"""

from __future__ import annotations

import os
from typing import Any, Optional

from rl_lab.config import ConfigError

GIB, MIB = 1024**3, 1024**2
# what one run costs beyond its arrays: its generators and seed sequences (numpy Generator,
# PCG64, SeedSequence objects), its entries in Python lists; measured with tracemalloc, rounded up
PER_RUN_OBJECTS = 4096
PER_SUB_ENV = 1024  # a sub-env's state, counters and generator
RESULT_COLUMNS = 4  # returns, lengths, epsilon, env steps: 8 bytes each per run per episode
STEP_BUDGET_EPISODES = 1024  # the runner's first per-episode allocation under a step budget (it grows)


def size(nbytes: float) -> str:
    """``12.3 GiB``, or ``45.6 MiB`` below a GiB.

    >>> size(3 * 1024**3), size(5 * 1024**2)
    ('3.0 GiB', '5.0 MiB')
    """
    return f"{nbytes / GIB:,.1f} GiB" if nbytes >= GIB else f"{nbytes / MIB:,.1f} MiB"


def available_memory() -> Optional[int]:
    """Bytes of memory free for a new allocation (Linux: MemAvailable), or None if unknown."""
    try:
        with open("/proc/meminfo") as meminfo:
            for line in meminfo:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def experiment_bytes(cfg: Any, agent_cls: Any, observation_space: Any, action_space: Any, env_config: Any) -> int:
    """Bytes the runner, the env and the agent of ``cfg``'s experiment will allocate."""
    rc = cfg.runner
    runs, sub_envs = rc.runs, rc.runs * rc.envs_per_run
    episodes = rc.episodes if rc.episodes is not None else min(rc.steps, STEP_BUDGET_EPISODES)
    runner = runs * episodes * RESULT_COLUMNS * 8 + runs * PER_RUN_OBJECTS + sub_envs * PER_SUB_ENV
    agent = agent_cls.memory_bytes(config=cfg.agent, observation_space=observation_space, action_space=action_space,
                                   num_runs=runs, envs_per_run=rc.envs_per_run, env_config=env_config)
    return int(runner + agent)


def check_memory(cfg: Any, agent_cls: Any, observation_space: Any, action_space: Any, env_config: Any,
                 available: Optional[int] = None) -> int:
    """The estimate of :func:`experiment_bytes`; a :class:`ConfigError` naming ``runner.runs`` if
    it exceeds ``available`` (default: what the machine has free)."""
    need = experiment_bytes(cfg, agent_cls, observation_space, action_space, env_config)
    available = available_memory() if available is None else available
    if available is not None and need > available:
        runs = cfg.runner.runs
        fits = max(int(runs * available / need), 0)
        raise ConfigError(
            f"runner.runs={runs}: the experiment's arrays would take about {size(need)}, more than the "
            f"{size(available)} of memory free on this machine; use at most about {fits:,} runs, or a "
            "smaller per-run budget (runner.episodes, agent.buffer_size)")
    return need
