"""Every random stream of an experiment, derived from one seed.

Run k's seed is ``seed + k``; each stream it uses is a distinct branch of
``numpy.random.SeedSequence(seed + k)`` (NumPy's documented way to get
statistically independent streams), so no two streams share numbers and run
k's numbers never depend on which runs share its batch:

============================  =============================================
branch                        used for
============================  =============================================
``spawn(2)[0]``               the training env's reset draws
``spawn(2)[1]``               the agent's generator (it spawns its own)
``spawn(3)[2]``               the greedy evaluation after training
``spawn_key=(3, check)``      the env of periodic check ``check``
``spawn_key=(4, check)``      exploration during check ``check`` (eval_epsilon)
``spawn_key=(5, e)``          the run's training env e > 0 (runner.envs_per_run)
============================  =============================================
"""

from __future__ import annotations

import numpy as np


def run_seeds(seed: int, runs: int) -> np.ndarray:
    """Run k's seed is ``seed + k`` (so one run can be re-run alone)."""
    return seed + np.arange(runs, dtype=np.int64)


def run_streams(seeds: np.ndarray) -> tuple[list[int], list[np.random.Generator]]:
    """Each run's env seed and the agent's generator: two children of its SeedSequence."""
    env_seeds, agent_rngs = [], []
    for seed in seeds:
        env_ss, agent_ss = np.random.SeedSequence(int(seed)).spawn(2)
        env_seeds.append(int(env_ss.generate_state(1)[0]))
        agent_rngs.append(np.random.Generator(np.random.PCG64(agent_ss)))
    return env_seeds, agent_rngs


def sub_env_seeds(seeds: np.ndarray, envs_per_run: int) -> list[int]:
    """Training env seeds of every run's ``envs_per_run`` sub-envs, run-major (run k's envs
    are ``k E .. k E + E - 1``). Env 0 of a run is its env seed of :func:`run_streams`, so one
    env per run is the plain case; env e > 0 has a branch of its own."""
    env_seeds, _ = run_streams(seeds)
    out = []
    for seed, first in zip(seeds, env_seeds):
        out.append(first)
        out += [int(np.random.SeedSequence(int(seed), spawn_key=(5, e)).generate_state(1)[0])
                for e in range(1, envs_per_run)]
    return out


def eval_seeds(seeds: np.ndarray) -> list[int]:
    """Env seeds for greedy evaluation after training: the third child of each
    run's SeedSequence, so evaluation starts are fresh (never training's)."""
    return [int(np.random.SeedSequence(int(s)).spawn(3)[2].generate_state(1)[0]) for s in seeds]


def check_seeds(seeds: np.ndarray, check) -> list[int]:
    """Env seeds of periodic check ``check`` (one, or one per seed): a branch no other stream uses."""
    return [int(np.random.SeedSequence(int(s), spawn_key=(3, int(c))).generate_state(1)[0])
            for s, c in zip(seeds, np.broadcast_to(check, len(seeds)))]


def check_explore_rngs(seeds: np.ndarray, check) -> list[np.random.Generator]:
    """Exploration streams of periodic check ``check`` (one, or one per seed), for
    ``runner.eval_epsilon`` > 0: fresh per check and per run, so a run's check never
    depends on how long another run's checks were."""
    return [np.random.Generator(np.random.PCG64(np.random.SeedSequence(int(s), spawn_key=(4, int(c)))))
            for s, c in zip(seeds, np.broadcast_to(check, len(seeds)))]
