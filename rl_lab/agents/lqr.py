r"""The LQR reference controller for DPOAC (the double pendulum on a cart).

:func:`linearize` differentiates the model (:mod:`rl_lab.envs.dpoac.model`)
numerically at the upright equilibrium (central differences of
:func:`~rl_lab.envs.dpoac.dynamics`, nothing typed in), :func:`lqr_gain`
solves the continuous-time algebraic Riccati equation with
:func:`scipy.linalg.solve_continuous_are` for Bogdanov's (2004, "Optimal
control of a double inverted pendulum on a cart") weights
``Q = diag(5, 50, 50, 20, 700, 700)``, ``R = 1``; :func:`lqr_action` snaps
``u = -K s`` to the nearest available force level and :func:`lqr_force` gives
it unsnapped, clipped to ``[-force_max, force_max]``, for the continuous env
(``force_levels=None``). :class:`LQRAgent` is the same controller as rl-lab's
``agent=lqr``, on either action space. How often it balances at each force
setting: ``python benchmarks/bench_dpoac.py`` (figures in docs/benchmarks.md).

>>> from rl_lab.envs.dpoac import DPOACEnv
>>> env = DPOACEnv()
>>> _ = env.reset(seed=0)
>>> K = lqr_gain(env.params)
>>> steps = 0
>>> while True:
...     action = int(lqr_action(env.state, K, env.forces))
...     obs, reward, terminated, truncated, info = env.step(action)
...     steps += 1
...     if terminated or truncated:
...         break
>>> steps, terminated, truncated
(500, False, True)

With a continuous force the action is the force itself:

>>> env = DPOACEnv(force_levels=None)
>>> _ = env.reset(seed=0)
>>> u = lqr_force(env.state, K, env.settings.force_max)
>>> obs, *_ = env.step(np.array([u], dtype=np.float32))
>>> bool(env.state[3] * u > 0)  # the cart moves the way it was pushed
True
"""

from __future__ import annotations

import gymnasium
import numpy as np

from rl_lab.agents.base import Agent
from rl_lab.config import ConfigError, LQRConfig
from rl_lab.envs.dpoac import DPOACParams, dynamics, force_values

__all__ = ["BOGDANOV_Q", "BOGDANOV_R", "linearize", "lqr_gain", "nearest_level", "lqr_action", "lqr_force", "LQRAgent"]

#: Bogdanov's (2004) LQR weights on (x, th1, th2, x', th1', th2') and on u: ``agent=lqr``'s defaults.
BOGDANOV_Q = np.diag(LQRConfig().q_diag)
BOGDANOV_R = np.array([[LQRConfig.r]])


def linearize(params: DPOACParams | None = None, eps: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """``(A, B)`` of ``s' ~ A s + B u`` at upright rest, from the model itself.

    Central differences of :func:`~rl_lab.envs.dpoac.dynamics` around
    ``s = 0, u = 0`` (error O(eps^2)), so the LQR follows any parameter change.
    """
    params = DPOACParams() if params is None else params
    basis = np.eye(6) * eps
    # columns j: (f(+eps e_j) - f(-eps e_j)) / 2 eps, all six at once as a batch
    A = ((dynamics(basis, 0.0, params) - dynamics(-basis, 0.0, params)) / (2.0 * eps)).T
    zero = np.zeros((1, 6))
    B = (dynamics(zero, eps, params) - dynamics(zero, -eps, params)) / (2.0 * eps)
    return A, B.reshape(6, 1)


def lqr_gain(
    params: DPOACParams | None = None,
    Q: np.ndarray | None = None,
    R: np.ndarray | float | None = None,
) -> np.ndarray:
    """Continuous-time LQR gain ``K`` (1, 6) for ``u = -K s`` at upright.

    Solves ``A'P + PA - P B R^-1 B' P + Q = 0`` with
    :func:`scipy.linalg.solve_continuous_are`; ``K = R^-1 B' P``. Defaults are
    Bogdanov's weights :data:`BOGDANOV_Q`, :data:`BOGDANOV_R`.
    """
    from scipy.linalg import solve_continuous_are

    A, B = linearize(params)
    Q = BOGDANOV_Q if Q is None else np.asarray(Q, dtype=np.float64)
    R = BOGDANOV_R if R is None else np.atleast_2d(np.asarray(R, dtype=np.float64))
    P = solve_continuous_are(A, B, Q, R)
    return np.linalg.solve(R, B.T @ P)


def nearest_level(u: np.ndarray | float, forces: np.ndarray) -> np.ndarray:
    """Index of the force level nearest to each ``u`` (ties: the lower level)."""
    u = np.asarray(u, dtype=np.float64)
    return np.abs(u[..., None] - np.asarray(forces, dtype=np.float64)).argmin(axis=-1)


def lqr_action(states: np.ndarray, K: np.ndarray, forces: np.ndarray) -> np.ndarray:
    """Discrete actions for ``u = -K s`` snapped to ``forces``, vectorised.

    ``states`` (N, 6) gives (N,) action indices; a single (6,) state gives a
    0-d index (``int(...)`` it for ``env.step``).
    """
    s = np.asarray(states, dtype=np.float64)
    u = -(s @ np.asarray(K, dtype=np.float64).reshape(6))
    return nearest_level(u, forces)


def lqr_force(states: np.ndarray, K: np.ndarray, force_max: float) -> np.ndarray:
    """``u = -K s`` clipped to ``[-force_max, force_max]`` (the continuous env's force), float64, vectorised.

    ``states`` (N, 6) gives (N,) forces, a single (6,) state a 0-d array. The
    env clips too; clipping here makes the returned action the force applied.
    """
    s = np.asarray(states, dtype=np.float64)
    return np.clip(-(s @ np.asarray(K, dtype=np.float64).reshape(6)), -force_max, force_max)


class LQRAgent(Agent):
    """u = -K s from the DPOAC model's continuous-time LQR.

    On ``Discrete`` actions (``force_levels`` levels) ``act`` returns the
    index (R,) int64 of the level nearest to ``u``; on the continuous env's
    ``Box`` (``force_levels=None``) the unsnapped ``u`` clipped to
    ``[-force_max, force_max]``, float32 (R, 1) as the Box holds it. The gain
    follows the env config's physical parameters. A controller does not
    explore: ``act`` ignores epsilon.
    """

    action_spaces = ("discrete", "box")
    only_envs = ("dpoac",)  # it controls the double pendulum only (its model gives K)

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        env_cfg = self.env_config
        if getattr(env_cfg, "name", None) != "dpoac":
            raise ConfigError(f"agent 'lqr' controls env=dpoac only, not env={getattr(env_cfg, 'name', None)}")
        self.K = lqr_gain(DPOACParams.of(env_cfg), Q=np.diag(self.config.q_diag), R=self.config.r)
        self.force_max = float(env_cfg.force_max)
        self.forces = force_values(env_cfg.force_max, env_cfg.force_levels)  # None: continuous
        self.continuous = isinstance(self.action_space, gymnasium.spaces.Box)
        if self.continuous != (self.forces is None):
            # the env config and the space must describe the same env (they do when the runner builds both)
            raise ConfigError(
                f"agent 'lqr': env.force_levels={env_cfg.force_levels} does not match the action space "
                f"{self.action_space}"
            )

    def act(self, obs_RO: np.ndarray, epsilon_R: np.ndarray) -> np.ndarray:
        if self.continuous:
            return lqr_force(obs_RO, self.K, self.force_max).astype(np.float32).reshape(-1, 1)
        return lqr_action(obs_RO, self.K, self.forces).astype(np.int64)
