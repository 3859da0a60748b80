"""Gymnasium's Pendulum-v1 as one batched vector env, with one RNG per sub-env.

Gymnasium has no vector env for Pendulum: ``env=gym env.id=Pendulum-v1`` used to
step a ``SyncVectorEnv``, one Python ``PendulumEnv.step`` per sub-env.
:class:`PendulumVectorEnv` steps all N = R x E sub-envs as array expressions:
Gymnasium's equations (``classic_control/pendulum.py``, its docstring is the spec),
its constants (``max_speed`` 8, ``max_torque`` 2, ``dt`` 0.05, ``g`` 10 by default,
``m`` = ``l`` = 1), its clipping and reward, in its order and its dtypes, so each
sub-env's numbers are the single env's bit for bit (tests/test_pendulum_env.py).

>>> env = PendulumVectorEnv(num_envs=3)
>>> obs, _ = env.reset(seed=[7, 8, 9])
>>> single = gymnasium.make("Pendulum-v1")
>>> want, _ = single.reset(seed=8)
>>> bool(np.array_equal(obs[1], want))
True
>>> torque = np.array([[0.5], [-1.5], [2.0]], dtype=np.float32)
>>> obs, reward, terminated, truncated, _ = env.step(torque)
>>> want, r, *_ = single.step(torque[1])
>>> bool(np.array_equal(obs[1], want)), bool(reward[1] == r)
(True, True)
"""

from __future__ import annotations

import math
from types import SimpleNamespace
from typing import Any, Optional

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.envs.classic_control import utils

from rl_lab.batched.numerics import like
from rl_lab.envs.classic import ClassicVectorEnv

__all__ = ["PendulumVectorEnv", "scalar_square"]

# Gymnasium's reset bounds (pendulum.py's DEFAULT_X, DEFAULT_Y): th in [-pi, pi], thdot in [-1, 1]
_DEFAULT_HIGH = np.array([np.pi, 1.0])
_SPLIT = 134217729.0  # 2**27 + 1: Dekker's split of a float64 into two halves whose products are exact
# a square whose exact value lies within this many ulps of a rounding midpoint is recomputed with
# the scalar power (libm pow): pow's result differs from the rounded square only there (its error
# is under 0.52 ulp; measured on 2M squares, every differing one lay beyond 0.494)
_NEAR_MIDPOINT = 0.45


def scalar_square(x: np.ndarray) -> np.ndarray:
    """``x ** 2`` as Gymnasium's scalar ``th ** 2`` computes it, elementwise, the same bits.

    A numpy scalar's ``** 2`` calls libm's ``pow``, which is not always correctly rounded: in
    about 1 of 1,000 squares it is one ulp off ``x * x`` (an array's ``** 2``, exactly rounded).
    The exact square's distance from the rounded one (Dekker's product for float64, float64
    arithmetic for float32) says where ``pow`` may differ: near a midpoint between two floats
    (or at a power of two, where the ulp changes). Those few entries, about 1 in 10, are
    recomputed as numpy scalars; every other entry is ``x * x``.

    >>> x = np.array([-14.50798156, 0.5, 3.0])
    >>> bool(np.array_equal(scalar_square(x), [np.float64(v) ** 2 for v in x]))
    True
    """
    x = np.ascontiguousarray(x)
    p = np.square(x)
    if x.dtype == np.float64:
        t = _SPLIT * x
        hi = t - (t - x)
        lo = x - hi
        err = ((hi * hi - p) + 2.0 * hi * lo) + lo * lo  # x*x - p, exactly
    elif x.dtype == np.float32:
        err = np.square(x.astype(np.float64)) - p  # exact: a float32's square fits a float64
    else:
        return np.array([v ** 2 for v in x], dtype=x.dtype)
    near = (np.abs(err) > _NEAR_MIDPOINT * np.spacing(p)) | (np.frexp(p)[0] == 0.5)
    which = np.flatnonzero(near)
    if which.size:
        flat, flat_p = x.reshape(-1), p.reshape(-1)  # views (x and p are contiguous)
        if x.dtype == np.float64:  # math.pow is libm's pow on Python floats: a float64 scalar's ** 2, faster
            flat_p[which] = [math.pow(v, 2) for v in flat[which].tolist()]
        else:
            flat_p[which] = [v ** 2 for v in flat[which]]
    return p


class PendulumVectorEnv(ClassicVectorEnv):
    """``num_envs`` Pendulum-v1 sub-envs stepped together; sub-env ``i`` with its own generator.

    **Seeding and autoreset** as :class:`rl_lab.envs.classic.ClassicVectorEnv`. A reset draws
    ``uniform(-high, high)`` of ``high = [pi, 1]`` (or ``options``' ``x_init``, ``y_init``, as
    ``PendulumEnv.reset``) from that sub-env's generator, so sub-env ``i`` seeded with ``s``
    follows ``gymnasium.make("Pendulum-v1").reset(seed=s)`` step for step under the same
    actions, autoresets included.

    **Step.** ``step`` takes an (N, 1) (or (N,)) batch of torques of any float dtype; the
    arithmetic on the torque is done in that dtype, as the single env does it. Per sub-env,
    Gymnasium's equations::

        u        = clip(u, -2, 2)
        reward   = -(angle_normalize(th)^2 + 0.1 thdot^2 + 0.001 u^2)
        thdot'   = clip(thdot + (3 g / (2 l) sin(th) + 3 / (m l^2) u) dt, -8, 8)
        th'      = th + thdot' dt
        obs      = [cos th', sin th', thdot']   (float32)

    Rewards are float64 (``SyncVectorEnv``'s), ``terminated`` is always False and
    ``truncated`` is ``TimeLimit``'s (``max_episode_steps``, 200 for Pendulum-v1; ``None``:
    never). ``render()`` draws Gymnasium's frame with the last torque's arrow.
    """

    state_rows = 2  # th, thdot
    single_env = "gymnasium.envs.classic_control.pendulum:PendulumEnv"

    def __init__(self, num_envs: int = 1, *, render_mode: Optional[str] = None, g: float = 10.0,
                 max_episode_steps: Optional[int] = 200):
        self.max_speed, self.max_torque, self.dt, self.g, self.m, self.l = 8, 2.0, 0.05, g, 1.0, 1.0
        high = np.array([1.0, 1.0, self.max_speed], dtype=np.float32)
        self.single_action_space = spaces.Box(-self.max_torque, self.max_torque, shape=(1,), dtype=np.float32)
        self.single_observation_space = spaces.Box(-high, high, dtype=np.float32)
        super().__init__(num_envs, render_mode, max_episode_steps, {"g": g})
        # Gymnasium's constants, computed as its step computes them (Python numbers), then as arrays
        # of one entry per sub-env (rl_lab.batched.numerics.like: the same bits, faster at small N)
        gravity_term = 3 * g / (2 * self.l)
        values = [np.pi, 2 * np.pi, 0.1, gravity_term, self.dt, -self.max_speed, self.max_speed]
        consts = like([np.array([float(v)]) for v in values], (self.num_envs,))
        self._c = SimpleNamespace(**dict(zip(("pi", "two_pi", "tenth", "gravity_term", "dt", "min_speed",
                                              "max_speed"), consts)))
        self._torque_consts: dict[np.dtype, SimpleNamespace] = {}
        self.last_u = np.zeros(self.num_envs)  # the last clipped torque (rendering; none where fresh)
        self._sin: Optional[np.ndarray] = None  # sin(th) of the last observation, reused by the next step

    def _torque(self, dtype: np.dtype) -> SimpleNamespace:
        """The constants the torque meets, in its dtype (a Python number meets a numpy float as
        that float's dtype: ``0.001 * u**2`` of a float32 ``u`` is float32, as in Gymnasium)."""
        if dtype not in self._torque_consts:
            values = [-self.max_torque, self.max_torque, 0.001, 3.0 / (self.m * self.l ** 2)]
            arrays = like([np.array([v], dtype=dtype) for v in values], (self.num_envs,))
            self._torque_consts[dtype] = SimpleNamespace(**dict(zip(("low", "high", "thousandth", "three"), arrays)))
        return self._torque_consts[dtype]

    def _starts(self, which: np.ndarray, options: Optional[dict[str, Any]] = None) -> np.ndarray:
        """(2, k) start states, one ``uniform(-high, high)`` of 2 from each resetting sub-env's
        generator: numpy draws it as ``low + (high - low) u`` (the same bits), scaled here for all."""
        high = _DEFAULT_HIGH
        if options is not None:  # PendulumEnv.reset's custom bounds
            high = np.array([utils.verify_number_and_cast(options.get("x_init", _DEFAULT_HIGH[0])),
                             utils.verify_number_and_cast(options.get("y_init", _DEFAULT_HIGH[1]))])
        u_K2 = np.array([self.sub_rngs[i].random(2) for i in which]).reshape(-1, 2)
        low = -high
        return (low + (high - low) * u_K2).T

    def _observe(self) -> np.ndarray:
        th, thdot = self.state
        obs = np.empty((self.num_envs, 3), dtype=np.float32)
        self._sin = np.sin(th)
        obs[:, 0], obs[:, 1], obs[:, 2] = np.cos(th), self._sin, thdot  # float64, cast as np.array(dtype=float32)
        return obs

    def _physics(self, actions: Any) -> tuple[np.ndarray, np.ndarray]:
        """``PendulumEnv.step`` of every sub-env (class docstring)."""
        c = self._c
        u = np.asarray(actions)
        if u.dtype.kind != "f":  # np.clip of an integer torque with Python-float bounds gives float64
            u = u.astype(np.float64)
        u = u.reshape(self.num_envs, -1)[:, 0]  # Gymnasium's clip(u, ...)[0]: the first entry of each row
        k = self._torque(u.dtype)
        u = np.minimum(np.maximum(u, k.low), k.high)  # np.clip's values (NaN stays NaN), cheaper
        th, thdot = self.state
        angle = np.remainder(th + c.pi, c.two_pi) - c.pi  # angle_normalize(th)
        pair = np.empty_like(self.state)  # angle and thdot squared in one call
        pair[0], pair[1] = angle, thdot
        squares = scalar_square(pair)
        costs = squares[0] + c.tenth * squares[1] + k.thousandth * scalar_square(u)
        newthdot = thdot + (c.gravity_term * self._sin + k.three * u) * c.dt
        newthdot = np.minimum(np.maximum(newthdot, c.min_speed), c.max_speed)
        state = np.empty_like(self.state)
        state[0], state[1] = th + newthdot * c.dt, newthdot
        self.state, self.last_u = state, u.astype(np.float64)
        return np.negative(costs), np.zeros(self.num_envs, dtype=bool)

    def _paint(self, renderer: gymnasium.Env, i: int) -> None:
        renderer.state = self.state[:, i].copy()
        renderer.last_u = None if self.fresh[i] else float(self.last_u[i])  # no arrow before the first torque

    def _render_kwargs(self) -> dict[str, Any]:
        return {"g": self.g}

    def get_state(self) -> dict[str, Any]:
        return {**super().get_state(), "last_u": self.last_u.copy()}

    def set_state(self, saved: dict[str, Any]) -> None:
        if "fresh" not in saved:  # a checkpoint of the env before it moved onto ClassicVectorEnv
            saved = {**saved, "fresh": np.isnan(saved["last_u"]), "started": True}
        super().set_state(saved)
        self.last_u = np.nan_to_num(np.array(saved["last_u"], dtype=np.float64))
        self._observe()  # the cached sin(th)
