"""DPOAC: the double inverted pendulum on a cart, as Gymnasium envs.

:mod:`~rl_lab.envs.dpoac.model` holds the physics (the Lagrangian derivation,
the equations of motion, the integrators), :mod:`~rl_lab.envs.dpoac.env` the
single env :class:`DPOACEnv` (its docstring is the env's spec),
:mod:`~rl_lab.envs.dpoac.vector` the vectorised :class:`DPOACVectorEnv` and
rl-lab's factory :func:`make_vector`, :mod:`~rl_lab.envs.dpoac.rendering` the
pygame drawing. The settings and their ranges are
:class:`rl_lab.config.DPOACConfig` (``force_levels=None``: a continuous force,
a ``Box`` action); the LQR reference controller is :mod:`rl_lab.agents.lqr`.
"""

from rl_lab.envs.dpoac.env import DPOACEnv, force_values, make_settings
from rl_lab.envs.dpoac.model import DOP853_ATOL, DOP853_RTOL, DPOACParams, dop853_step, dynamics, energy, rk4_step
from rl_lab.envs.dpoac.vector import DPOACVectorEnv, make_vector

__all__ = [
    "DPOACParams",
    "DPOACEnv",
    "DPOACVectorEnv",
    "dynamics",
    "energy",
    "rk4_step",
    "dop853_step",
    "force_values",
    "make_settings",
    "make_vector",
    "DOP853_RTOL",
    "DOP853_ATOL",
]
