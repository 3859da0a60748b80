"""Gymnasium's MountainCar-v0 and MountainCarContinuous-v0 as batched vector envs, one RNG per sub-env.

Gymnasium has no vector env for either: ``env=gym env.id=MountainCar-v0`` used to step a
``SyncVectorEnv``, one Python ``step`` per sub-env. :class:`MountainCarVectorEnv` and
:class:`MountainCarContinuousVectorEnv` step all N = R x E sub-envs as array expressions:
Gymnasium's equations (``classic_control/mountain_car.py`` and
``classic_control/continuous_mountain_car.py``, their docstrings are the spec), their
constants (positions in [-1.2, 0.6], speeds in [-0.07, 0.07], the goal at 0.5 and 0.45,
force 0.001 and gravity 0.0025, power 0.0015), their clipping and rewards, in their order
and their dtypes, so each sub-env's numbers are the single env's bit for bit
(tests/test_mountain_car_env.py).

>>> import gymnasium
>>> env = MountainCarVectorEnv(num_envs=3)
>>> obs, _ = env.reset(seed=[7, 8, 9])
>>> single = gymnasium.make("MountainCar-v0")
>>> want, _ = single.reset(seed=8)
>>> bool(np.array_equal(obs[1], want))
True
>>> obs, reward, terminated, truncated, _ = env.step(np.array([0, 2, 1]))
>>> want, r, *_ = single.step(2)
>>> bool(np.array_equal(obs[1], want)), bool(reward[1] == r)
(True, True)
>>> env = MountainCarContinuousVectorEnv(num_envs=2)
>>> obs, _ = env.reset(seed=[7, 8])
>>> single = gymnasium.make("MountainCarContinuous-v0")
>>> _ = single.reset(seed=8)
>>> force = np.array([[0.5], [-1.5]], dtype=np.float32)
>>> obs, reward, *_ = env.step(force)
>>> want, r, *_ = single.step(force[1])
>>> bool(np.array_equal(obs[1], want)), bool(reward[1] == r)
(True, True)
"""

from __future__ import annotations

import operator
from typing import Any, Callable, Optional

import numpy as np
from gymnasium import spaces
from gymnasium.envs.classic_control import utils

from rl_lab.batched.numerics import like
from rl_lab.envs.classic import ClassicVectorEnv

__all__ = ["MountainCarVectorEnv", "MountainCarContinuousVectorEnv"]


class _MountainCarBase(ClassicVectorEnv):
    """What the two share: the state (position, velocity), the start draw, the spaces' bounds."""

    state_rows = 2
    min_position, max_position, max_speed = -1.2, 0.6, 0.07
    goal_position: float

    def __init__(self, num_envs: int, render_mode: Optional[str], max_episode_steps: Optional[int],
                 goal_velocity: float):
        self.goal_velocity = goal_velocity
        low = np.array([self.min_position, -self.max_speed], dtype=np.float32)
        high = np.array([self.max_position, self.max_speed], dtype=np.float32)
        self.single_observation_space = spaces.Box(low, high, dtype=np.float32)
        super().__init__(num_envs, render_mode, max_episode_steps, {"goal_velocity": goal_velocity})

    def _starts(self, which: np.ndarray, options: Optional[dict[str, Any]] = None) -> np.ndarray:
        """(2, k) start states ``[uniform(low, high), 0]``, -0.6 and -0.4 or ``options``' ``low``,
        ``high``, one draw from each resetting sub-env's generator: numpy draws it as
        ``low + (high - low) u``, the same bits."""
        low, high = utils.maybe_parse_reset_bounds(options, -0.6, -0.4)
        u = np.array([self.sub_rngs[i].random() for i in which])
        out = np.zeros((2, len(which)))
        out[0] = low + (high - low) * u
        return out

    def _observe(self) -> np.ndarray:
        return self.state.T.astype(np.float32)

    def _render_kwargs(self) -> dict[str, Any]:
        return {"goal_velocity": self.goal_velocity}


class MountainCarVectorEnv(_MountainCarBase):
    """``num_envs`` MountainCar-v0 sub-envs stepped together; sub-env ``i`` with its own generator.

    **Seeding and autoreset** as :class:`rl_lab.envs.classic.ClassicVectorEnv`: sub-env ``i``
    seeded with ``s`` follows ``gymnasium.make("MountainCar-v0").reset(seed=s)`` step for step
    under the same actions, autoresets included.

    **Step.** ``step`` takes N actions in {0, 1, 2} (push left, none, right; not checked against
    the action space, which ``MountainCarEnv.step`` asserts). Per sub-env, in float64 as in
    Gymnasium (its state is a float64 array, its arithmetic numpy float64 scalars and
    ``math.cos``, which numpy's ``cos`` equals on float64)::

        v'  = clip(v + ((a - 1) 0.001 + cos(3 x) (-0.0025)), -0.07, 0.07)
        x'  = clip(x + v', -1.2, 0.6);  v' = 0 where x' = -1.2 and v' < 0
        terminated = x' >= 0.5 and v' >= goal_velocity;  reward = -1
        obs = [x', v']   (float32)

    Rewards are float64; ``truncated`` is ``TimeLimit``'s (200 steps for MountainCar-v0).
    ``goal_velocity`` (default 0) is Gymnasium's keyword argument.
    """

    single_env = "gymnasium.envs.classic_control.mountain_car:MountainCarEnv"
    goal_position, force, gravity = 0.5, 0.001, 0.0025

    def __init__(self, num_envs: int = 1, *, render_mode: Optional[str] = None, goal_velocity: float = 0,
                 max_episode_steps: Optional[int] = 200):
        self.single_action_space = spaces.Discrete(3)
        super().__init__(num_envs, render_mode, max_episode_steps, goal_velocity)
        # (action - 1) * force for each action, as Gymnasium's int64 action meets the float: the same bits
        self._push = (np.arange(3) - 1) * self.force
        values = [3.0, -self.gravity, -self.max_speed, self.max_speed, self.min_position, self.max_position,
                  self.goal_position]
        self._c = like([np.array([v]) for v in values], (self.num_envs,))

    def _physics(self, actions: Any) -> tuple[np.ndarray, np.ndarray]:
        three, minus_gravity, low_v, high_v, low_x, high_x, goal = self._c
        position, velocity = self.state
        velocity = velocity + (self._push[np.asarray(actions).reshape(self.num_envs)]
                               + np.cos(three * position) * minus_gravity)
        velocity = np.minimum(np.maximum(velocity, low_v), high_v)  # np.clip's values, cheaper
        position = np.minimum(np.maximum(position + velocity, low_x), high_x)
        velocity[(position == low_x) & (velocity < 0)] = 0.0
        terminated = (position >= goal) & (velocity >= self.goal_velocity)
        state = np.empty_like(self.state)
        state[0], state[1] = position, velocity
        self.state = state
        return np.full(self.num_envs, -1.0), terminated


# the dtypes of continuous_mountain_car.py's numbers, per entry: a Python float (NEP 50's weak
# scalar: it takes the dtype of the numpy number it meets), a numpy float32 or a numpy float64
_PY, _F32, _F64 = 0, 1, 2


def _kind_of(a: np.ndarray | float, b: np.ndarray | float, ka: Any, kb: Any) -> Any:
    """The dtype of ``a op b`` (NEP 50): a Python float takes its partner's, two numpy floats the wider."""
    if np.isscalar(ka) and np.isscalar(kb):
        return kb if ka == _PY else ka if kb == _PY else max(ka, kb)
    return np.where(ka == _PY, kb, np.where(kb == _PY, ka, np.maximum(ka, kb)))


def _typed(op: Callable[[Any, Any], Any], a: Any, ka: Any, b: Any, kb: Any) -> tuple[np.ndarray, Any]:
    """``a op b`` of numbers held as float64 values and their dtypes (``_PY``, ``_F32``, ``_F64``):
    its value and dtype as numpy computes it for those scalars. In float32 both operands are
    rounded to float32 (a numpy float32 already is; a Python float is cast, as numpy casts it),
    then the operation is float32's; else float64's. Comparisons follow the same rule."""
    kind = _kind_of(a, b, ka, kb)
    narrow = kind == _F32
    wide = op(a, b)
    if not np.any(narrow):
        return wide, kind
    short = op(np.asarray(a, dtype=np.float32), np.asarray(b, dtype=np.float32))
    if np.all(narrow):
        return short if short.dtype == np.bool_ else short.astype(np.float64), kind
    return np.where(narrow, short, wide), kind


def _pick(mask: np.ndarray, a: Any, ka: Any, b: Any, kb: Any) -> tuple[np.ndarray, Any]:
    """``a if mask else b``, value and dtype, per entry."""
    return np.where(mask, a, b), np.where(mask, ka, kb)


class MountainCarContinuousVectorEnv(_MountainCarBase):
    """``num_envs`` MountainCarContinuous-v0 sub-envs stepped together; each with its own generator.

    **Seeding and autoreset** as :class:`MountainCarVectorEnv`.

    **Step.** ``step`` takes an (N, 1) (or (N,)) batch of forces, float32 (the action space's)
    or float64 (integers are taken as float64). Per sub-env, Gymnasium's equations::

        f   = min(max(a, -1), 1)
        v'  = clip(v + (f 0.0015 - 0.0025 cos(3 x)), -0.07, 0.07)
        x'  = clip(x + v', -1.2, 0.6);  v' = 0 where x' = -1.2 and v' < 0
        terminated = x' >= 0.45 and v' >= goal_velocity
        reward = 100 [terminated] - 0.1 a^2
        obs = [x', v']   (float32)

    computed in the dtypes the single env computes them in: its state is float64 after a reset
    and float32 after a step, its force the action's dtype unless clipped (then a Python float),
    ``math.cos`` and the reward in float64, and each operation in the dtype numpy gives its
    operands (NEP 50: a Python float takes the other operand's). Stepped sub-envs under float32
    forces are all float32 but for a few Python floats (:meth:`_step_float32`); the others
    track the dtype per sub-env and per number (:func:`_typed`). Either way the bits are the
    single env's. Rewards are float64; ``truncated`` is ``TimeLimit``'s (999 steps).
    ``goal_velocity`` (default 0) is Gymnasium's keyword argument.
    """

    single_env = "gymnasium.envs.classic_control.continuous_mountain_car:Continuous_MountainCarEnv"
    goal_position, power, min_action, max_action = 0.45, 0.0015, -1.0, 1.0

    def __init__(self, num_envs: int = 1, *, render_mode: Optional[str] = None, goal_velocity: float = 0,
                 max_episode_steps: Optional[int] = 999):
        self.single_action_space = spaces.Box(self.min_action, self.max_action, shape=(1,), dtype=np.float32)
        super().__init__(num_envs, render_mode, max_episode_steps, goal_velocity)
        values = [3.0, self.power, -self.max_speed, self.max_speed, self.min_position, self.max_position,
                  self.goal_position]
        self._c32 = like([np.array([v], dtype=np.float32) for v in values], (self.num_envs,))
        # a velocity clipped to +-0.07 or stopped at the wall is a Python number, compared with
        # goal_velocity in float64; a float32 one in float32. Where that makes no difference (at
        # goal_velocity 0), the float32 comparison serves all.
        self._goal32 = np.float32(goal_velocity)
        self._goal_by_py = {v: v >= goal_velocity for v in (0.0, self.max_speed, -self.max_speed)}
        self._goal_exact = all(bool(np.float32(v) >= self._goal32) == ge for v, ge in self._goal_by_py.items())

    def _actions(self, actions: Any) -> tuple[np.ndarray, int]:
        """The actions' first entries (Gymnasium's ``action[0]``) and their dtype (_F32 or _F64)."""
        a = np.asarray(actions)
        if a.dtype.kind in "iub":
            a = a.astype(np.float64)
        if a.dtype not in (np.float32, np.float64):
            raise TypeError(f"actions of dtype {a.dtype}: the batched MountainCarContinuous takes float32 "
                            "or float64 forces; for others use Gymnasium's envs (env.vectorization=sync)")
        return a.reshape(self.num_envs, -1)[:, 0], _F32 if a.dtype == np.float32 else _F64

    def _physics(self, actions: Any) -> tuple[np.ndarray, np.ndarray]:
        action, kind = self._actions(actions)
        if kind == _F32:
            position, velocity, terminated = self._step_float32(action)
            which = self.fresh.nonzero()[0]  # just reset: their state is float64
        else:
            position, velocity, terminated = np.empty(self.num_envs), np.empty(self.num_envs), np.empty(self.num_envs, bool)
            which = np.arange(self.num_envs)
        if which.size:
            kstate = np.where(self.fresh[which], _F64, _F32)
            x, v = self.state[:, which]
            position[which], velocity[which], terminated[which] = self._step_typed(
                x, v, kstate, action[which].astype(np.float64), kind)
        # reward = 0 (or 100.0) - math.pow(action[0], 2) * 0.1, Python floats: the square of a float32
        # is exact; of a float64, libm's pow, which np.float_power's float64 loop calls
        square = np.square(action, dtype=np.float64) if kind == _F32 else np.float_power(action, 2.0)
        reward = np.where(terminated, 100.0, 0.0) - square * 0.1
        state = np.empty_like(self.state)
        state[0], state[1] = position, velocity  # np.array([position, velocity], dtype=np.float32)
        self.state = state
        return reward, terminated

    def _step_float32(self, a: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Gymnasium's step of float32 states under float32 forces: its numbers are numpy float32s
        (a Python float they meet is cast to float32) but for a clipped force (a Python float, so
        its ``force * power - ...`` is float64 until it meets the float32 velocity) and a clipped or
        stopped velocity (a Python number in the goal comparison). Returns float32 position,
        velocity and terminated."""
        three, power, low_v, high_v, low_x, high_x, goal = self._c32
        x, v = self.state.astype(np.float32)
        cosine = 0.0025 * np.cos((three * x).astype(np.float64))  # math.cos(3 * position), a Python float
        delta = (a * power) - cosine.astype(np.float32)
        low, high = self.min_action > a, self.max_action < a  # min(max(a, -1.0), 1.0) gives a Python float
        clipped = (low | high).nonzero()[0]
        if clipped.size:
            delta[clipped] = np.where(low[clipped], self.min_action, self.max_action) * self.power - cosine[clipped]
        v = v + delta
        fast, slow = v > high_v, v < low_v
        v = np.where(fast, high_v, np.where(slow, low_v, v))
        x = x + v
        x = np.where(x > high_x, high_x, x)
        x = np.where(x < low_x, low_x, x)
        stop = (x == low_x) & (v < 0)
        v[stop] = 0
        moving = v >= self._goal32
        if not self._goal_exact:  # a Python velocity meets goal_velocity as a float64
            moving = np.where(stop, self._goal_by_py[0.0], np.where(
                fast, self._goal_by_py[self.max_speed], np.where(slow, self._goal_by_py[-self.max_speed], moving)))
        return x, v, (x >= goal) & moving

    def _step_typed(self, x: np.ndarray, v: np.ndarray, kstate: np.ndarray, a: np.ndarray,
                    kind: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Gymnasium's step with each number's dtype tracked (:func:`_typed`); the float32 results."""
        force, kforce = _pick(self.min_action > a, self.min_action, _PY, a, kind)  # max(a, -1.0)
        force, kforce = _pick(self.max_action < force, self.max_action, _PY, force, kforce)  # min(., 1.0)
        three_x, _ = _typed(operator.mul, 3.0, _PY, x, kstate)
        cosine = 0.0025 * np.cos(three_x)  # math.cos of the number as a float64, times a Python float
        push, kpush = _typed(operator.mul, force, kforce, self.power, _PY)
        delta, kdelta = _typed(operator.sub, push, kpush, cosine, _PY)
        v, kv = _typed(operator.add, v, kstate, delta, kdelta)
        v, kv = self._clip(v, kv, -self.max_speed, self.max_speed)
        x, kx = _typed(operator.add, x, kstate, v, kv)
        x, kx = self._clip(x, kx, self.min_position, self.max_position)
        stop = _typed(operator.eq, x, kx, self.min_position, _PY)[0] & (v < 0)
        v, kv = _pick(stop, 0.0, _PY, v, kv)  # Gymnasium's velocity = 0, a Python int
        terminated = (_typed(operator.ge, x, kx, self.goal_position, _PY)[0]
                      & _typed(operator.ge, v, kv, self.goal_velocity, _PY)[0])
        return x.astype(np.float32), v.astype(np.float32), terminated

    @staticmethod
    def _clip(x: np.ndarray, kx: Any, low: float, high: float) -> tuple[np.ndarray, Any]:
        """Gymnasium's ``if x > high: x = high`` then ``if x < low: x = low`` (Python floats)."""
        x, kx = _pick(_typed(operator.gt, x, kx, high, _PY)[0], high, _PY, x, kx)
        return _pick(_typed(operator.lt, x, kx, low, _PY)[0], low, _PY, x, kx)
