"""Gymnasium's Acrobot-v1 as one batched vector env, with one RNG per sub-env.

Gymnasium has no vector env for Acrobot: ``env=gym env.id=Acrobot-v1`` used to step a
``SyncVectorEnv``, one Python ``AcrobotEnv.step`` (a Python RK4 over numpy scalars) per
sub-env. :class:`AcrobotVectorEnv` steps all N = R x E sub-envs as array expressions:
Gymnasium's equations (``classic_control/acrobot.py``, its docstring is the spec), its
constants (links of length and mass 1, centres of mass at 0.5, moments of inertia 1,
g = 9.8, ``dt`` 0.2, velocities bounded at 4 pi and 9 pi, torques -1, 0, +1), the book's
dynamics (``book_or_nips = "book"``), its RK4 (``rk4``, ``_dsdt``, ``wrap``, ``bound``)
in its order and its dtypes, so each sub-env's numbers are the single env's bit for bit
(tests/test_acrobot_env.py).

>>> import gymnasium
>>> env = AcrobotVectorEnv(num_envs=3)
>>> obs, _ = env.reset(seed=[7, 8, 9])
>>> single = gymnasium.make("Acrobot-v1")
>>> want, _ = single.reset(seed=8)
>>> bool(np.array_equal(obs[1], want))
True
>>> obs, reward, terminated, truncated, _ = env.step(np.array([0, 2, 1]))
>>> want, r, *_ = single.step(2)
>>> bool(np.array_equal(obs[1], want)), bool(reward[1] == r)
(True, True)
"""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any, Optional

import numpy as np
from gymnasium import spaces
from gymnasium.envs.classic_control import utils

from rl_lab.batched.numerics import like
from rl_lab.envs.classic import ClassicVectorEnv

__all__ = ["AcrobotVectorEnv"]

_PI = np.pi  # acrobot.py's ``from numpy import pi``: a Python float


class AcrobotVectorEnv(ClassicVectorEnv):
    """``num_envs`` Acrobot-v1 sub-envs stepped together; sub-env ``i`` with its own generator.

    **Seeding and autoreset** as :class:`rl_lab.envs.classic.ClassicVectorEnv`: sub-env ``i``
    seeded with ``s`` follows ``gymnasium.make("Acrobot-v1").reset(seed=s)`` step for step
    under the same actions, autoresets included. A reset draws ``uniform(low, high, size=4)``
    (-0.1, 0.1, or ``options``' ``low``, ``high``, as ``AcrobotEnv.reset``) as float32.

    **Step.** ``step`` takes N actions in {0, 1, 2} (torques -1, 0, +1; not checked against
    the action space, as ``AcrobotEnv.step`` does not). Per sub-env, Gymnasium's step::

        s'      = rk4(_dsdt, [theta1, theta2, dtheta1, dtheta2, torque], [0, dt])
        theta'  = wrap(theta', -pi, pi);  dtheta1' = bound(dtheta1', 4 pi);  dtheta2' = bound(., 9 pi)
        terminated = -cos(theta1') - cos(theta2' + theta1') > 1
        reward  = 0 if terminated else -1
        obs     = [cos theta1, sin theta1, cos theta2, sin theta2, dtheta1, dtheta2]   (float32)

    with ``_dsdt``'s expressions for all sub-envs at once. Its squares of numpy scalars
    (``dtheta1**2``, ``dtheta2**2``, ``d2**2``) are libm's ``pow``, about 1 in 1,000 one ulp
    off ``x * x``: ``np.float_power``'s float64 loop calls ``pow`` for each entry and gives the
    same bits (``np.square`` and ``np.power`` do not; tested). A multiplication by a constant
    that is exactly 1 (Gymnasium's masses and lengths) is left out: ``x * 1.0`` is ``x``. A
    reset's observation is computed from the float32 state in float32, a step's in float64, as
    the single env's are. Rewards are float64; ``truncated`` is ``TimeLimit``'s (500 steps for
    Acrobot-v1).

    Acrobot-v1 takes no keyword arguments in ``gymnasium.make``, and this env none but its
    time limit. ``dt`` and ``book_or_nips`` may be set on an instance, as on Gymnasium's
    (``env.dt = 0.05``, ``env.book_or_nips = "nips"``); the link constants are read when the
    env is made. ``torque_noise_max`` must stay 0 (Gymnasium's default): noise would draw from
    each sub-env's generator in every step, which breaks :meth:`side_by_side`'s contract.
    """

    metadata: dict[str, Any] = {**ClassicVectorEnv.metadata, "render_fps": 15}
    state_rows = 4
    single_env = "gymnasium.envs.classic_control.acrobot:AcrobotEnv"
    dt = 0.2
    LINK_LENGTH_1 = 1.0
    LINK_LENGTH_2 = 1.0
    LINK_MASS_1 = 1.0
    LINK_MASS_2 = 1.0
    LINK_COM_POS_1 = 0.5
    LINK_COM_POS_2 = 0.5
    LINK_MOI = 1.0
    MAX_VEL_1 = 4 * _PI
    MAX_VEL_2 = 9 * _PI
    AVAIL_TORQUE = [-1.0, 0.0, +1]
    torque_noise_max = 0.0
    book_or_nips = "book"

    def __init__(self, num_envs: int = 1, *, render_mode: Optional[str] = None,
                 max_episode_steps: Optional[int] = 500):
        high = np.array([1.0, 1.0, 1.0, 1.0, self.MAX_VEL_1, self.MAX_VEL_2], dtype=np.float32)
        self.single_observation_space = spaces.Box(low=-high, high=high, dtype=np.float32)
        self.single_action_space = spaces.Discrete(3)
        super().__init__(num_envs, render_mode, max_episode_steps, {})
        self._torques = np.array(self.AVAIL_TORQUE, dtype=np.float64)  # np.append(s, torque) makes it float64
        self._k = self._constants()
        self._trig: Optional[np.ndarray] = None  # cos and sin of the stepped state, for _observe

    def _constants(self) -> SimpleNamespace:
        """``_dsdt``'s constant factors, each the product Python forms left to right before it
        meets an array (``-m2 * l1 * lc2 * x`` is ``((-m2 * l1) * lc2) * x``), as arrays of one
        entry per sub-env (rl_lab.batched.numerics.like: the same bits, faster at small N)."""
        m1, m2, l1 = self.LINK_MASS_1, self.LINK_MASS_2, self.LINK_LENGTH_1
        lc1, lc2, i1, i2, g = self.LINK_COM_POS_1, self.LINK_COM_POS_2, self.LINK_MOI, self.LINK_MOI, 9.8
        values = {
            "d1_a": m1 * lc1**2, "d1_b": l1**2 + lc2**2, "d1_c": 2 * l1 * lc2, "m2": m2, "i1": i1, "i2": i2,
            "d2_a": lc2**2, "d2_b": l1 * lc2, "phi2": m2 * lc2 * g, "half_pi": _PI / 2.0,
            "phi1_a": -m2 * l1 * lc2, "phi1_b": 2 * m2 * l1 * lc2, "phi1_c": (m1 * lc1 + m2 * l1) * g,
            "book": m2 * l1 * lc2, "den": m2 * lc2**2 + i2, "pi": _PI, "two_pi": _PI - -_PI,  # wrap's M - m
        }
        arrays = like([np.array([float(v)]) for v in values.values()], (self.num_envs,))
        k = SimpleNamespace(**dict(zip(values, arrays)), unit={name for name, v in values.items() if v == 1.0})
        vel = np.array([[self.MAX_VEL_1], [self.MAX_VEL_2]])
        k.vel_low, k.vel_high = like([-vel, vel], (2, self.num_envs))
        return k

    def _times(self, name: str, x: np.ndarray) -> np.ndarray:
        """``constant * x``, Gymnasium's product; where the constant is exactly 1, ``x`` itself."""
        return x if name in self._k.unit else getattr(self._k, name) * x

    def _starts(self, which: np.ndarray, options: Optional[dict[str, Any]] = None) -> np.ndarray:
        """(4, k) float32 start states (as float64), one ``uniform(low, high, size=4)`` from each
        resetting sub-env's generator: numpy draws it as ``low + (high - low) u``, the same bits."""
        low, high = utils.maybe_parse_reset_bounds(options, -0.1, 0.1)
        u_K4 = np.array([self.sub_rngs[i].random(4) for i in which]).reshape(-1, 4)
        return (low + (high - low) * u_K4).astype(np.float32).T.astype(np.float64)

    def _dsdt(self, s: np.ndarray, torque: np.ndarray) -> np.ndarray:
        """``AcrobotEnv._dsdt`` of every sub-env: (4, N) derivatives of the (4, N) state."""
        k, times = self._k, self._times
        theta1, theta2, dtheta1, dtheta2 = s
        angles = np.empty((3, self.num_envs))
        angles[0], angles[1], angles[2] = theta2, theta1 + theta2 - k.half_pi, theta1 - k.half_pi
        cosines = np.cos(angles)
        cos2, sin2 = cosines[0], np.sin(theta2)
        d1 = k.d1_a + times("m2", k.d1_b + times("d1_c", cos2)) + k.i1 + k.i2
        d2 = times("m2", k.d2_a + times("d2_b", cos2)) + k.i2
        phi2 = times("phi2", cosines[1])
        squared = np.empty((3, self.num_envs))  # dtheta2**2, dtheta1**2, d2**2: numpy scalars' pow, libm's
        squared[0], squared[1], squared[2] = dtheta2, dtheta1, d2
        squared = np.float_power(squared, 2.0)
        phi1 = (times("phi1_a", squared[0]) * sin2 - times("phi1_b", dtheta2) * dtheta1 * sin2
                + times("phi1_c", cosines[2]) + phi2)
        if self.book_or_nips == "nips":
            ddtheta2 = (torque + d2 / d1 * phi1 - phi2) / (k.den - squared[2] / d1)
        else:
            ddtheta2 = (torque + d2 / d1 * phi1 - times("book", squared[1]) * sin2 - phi2) / (k.den - squared[2] / d1)
        ddtheta1 = -(d2 * ddtheta2 + phi1) / d1
        out = np.empty_like(s)
        out[0], out[1], out[2], out[3] = dtheta1, dtheta2, ddtheta1, ddtheta2
        return out

    def _rk4(self, y0: np.ndarray, torque: np.ndarray) -> np.ndarray:
        """acrobot.py's ``rk4(self._dsdt, s_augmented, [0, self.dt])`` for all sub-envs; the
        torque's derivative is 0, so it stays the torque and is left out of the state."""
        dt = self.dt - 0  # rk4's t[1] - t[0]
        dt2 = dt / 2.0
        k1 = self._dsdt(y0, torque)
        k2 = self._dsdt(y0 + dt2 * k1, torque)
        k3 = self._dsdt(y0 + dt2 * k2, torque)
        k4 = self._dsdt(y0 + dt * k3, torque)
        return y0 + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)

    def _physics(self, actions: Any) -> tuple[np.ndarray, np.ndarray]:
        if self.torque_noise_max > 0:
            raise NotImplementedError("torque_noise_max > 0: the batched Acrobot has no torque noise; "
                                      "use Gymnasium's envs (env.vectorization=sync)")
        k = self._k
        torque = self._torques[np.asarray(actions).reshape(self.num_envs)]
        ns = self._rk4(self.state, torque)
        angles = ns[:2]
        diff = k.two_pi
        while (over := angles > k.pi).any():  # wrap: while x > M: x = x - diff, for each entry
            angles[...] = np.where(over, angles - diff, angles)
        while (under := angles < -k.pi).any():
            angles[...] = np.where(under, angles + diff, angles)
        ns[2:] = np.minimum(np.maximum(ns[2:], k.vel_low), k.vel_high)  # bound: min(max(x, m), M)
        self.state = ns
        trig = np.empty((5, self.num_envs))
        trig[0], trig[1] = ns[0], ns[1]
        trig[2] = ns[1] + ns[0]
        trig[:3] = np.cos(trig[:3])
        trig[3:] = np.sin(ns[:2])
        self._trig = trig
        terminated = -trig[0] - trig[2] > 1.0
        return np.where(terminated, 0.0, -1.0), terminated

    def _observe(self) -> np.ndarray:
        """``AcrobotEnv._get_ob``: cos and sin of float64 angles after a step, of float32 ones
        after a reset (its state is float32 until the first step's ``np.append`` widens it)."""
        obs = np.empty((self.num_envs, 6), dtype=np.float32)
        s = self.state
        if self._trig is not None:
            trig = self._trig
            obs[:, 0], obs[:, 1], obs[:, 2], obs[:, 3] = trig[0], trig[3], trig[1], trig[4]
        else:
            obs[:, 0], obs[:, 2] = np.cos(s[0]), np.cos(s[1])
            obs[:, 1], obs[:, 3] = np.sin(s[0]), np.sin(s[1])
        obs[:, 4], obs[:, 5] = s[2], s[3]
        fresh = self.fresh.nonzero()[0]
        if fresh.size:
            s32 = s[:2, fresh].astype(np.float32)
            obs[fresh, 0], obs[fresh, 1] = np.cos(s32[0]), np.sin(s32[0])
            obs[fresh, 2], obs[fresh, 3] = np.cos(s32[1]), np.sin(s32[1])
        self._trig = None
        return obs

    def _copy_settings(self, other: ClassicVectorEnv) -> None:
        other.dt, other.book_or_nips = self.dt, self.book_or_nips
