"""Gymnasium's CartPole-v1, vectorised with one RNG per sub-env.

Gymnasium's ``CartPoleVectorEnv`` steps all sub-envs with one numpy expression
(the physics we want, unchanged) but draws every reset from one shared
generator, so sub-env k's start states would depend on how many other sub-envs
reset before it. rl-lab needs run k's results to be independent of which runs
share its batch, so :class:`PerRunCartPoleVectorEnv` keeps Gymnasium's step and
replaces only the reset draws with per-sub-env generators, drawn exactly as
``CartPoleEnv.reset`` does (``uniform(-0.05, 0.05, size=4)``). Sub-env k seeded
with ``s`` therefore starts where ``gym.make("CartPole-v1").reset(seed=s)`` does.

>>> env = PerRunCartPoleVectorEnv(num_envs=3)
>>> obs, _ = env.reset(seed=[7, 8, 9])
>>> single, _ = gymnasium.make("CartPole-v1").reset(seed=8)
>>> bool(np.array_equal(obs[1], single))
True
"""

from __future__ import annotations

import math
from types import SimpleNamespace
from typing import Any, Sequence

import gymnasium
import numpy as np
from gymnasium.envs.classic_control.cartpole import CartPoleVectorEnv
from gymnasium.utils import seeding

from rl_lab.config import CartPoleConfig
from rl_lab.batched.numerics import like

# the physics constants the step multiplies by (Gymnasium's CartPoleVectorEnv attributes)
_CONSTANTS = ("gravity", "masspole", "total_mass", "length", "polemass_length", "tau", "x_threshold",
              "theta_threshold_radians")
_RATE_ROWS = np.array([1, 1, 3, 3])  # the state's rows x_dot and theta_dot, each twice
# sub-envs up to which a step is cheaper row by row in Python floats than as array expressions
# (benchmarks/bench_numerics.py prints both)
ROWS_MAX = 12


class PerRunCartPoleVectorEnv(CartPoleVectorEnv):
    """``CartPoleVectorEnv`` whose sub-env ``i`` draws resets from its own RNG.

    ``reset(seed=[s_0, ..., s_{N-1}])`` seeds each sub-env; ``reset(seed=s)``
    seeds sub-env ``i`` with ``s + i`` (Gymnasium's convention). Next-step
    autoreset is Gymnasium's: the step after a done returns the reset
    observation with reward 0 and ignores that sub-env's action.
    """

    def __init__(self, num_envs: int = 1, **kwargs: Any):
        super().__init__(num_envs=num_envs, **kwargs)  # Gymnasium's arguments and defaults
        self._kwargs = kwargs  # for side_by_side, a sibling with more sub-envs
        self._ones = np.ones(num_envs, np.float32)  # the reward of a step, copied (cheaper than made)
        # Gymnasium's constants as arrays of one entry per sub-env (rl_lab.batched.numerics: the same
        # values, so the same results, at a fraction of a scalar operand's cost per ufunc)
        per_env = like([np.array([float(getattr(self, name))]) for name in _CONSTANTS] + [np.array([4.0 / 3.0])],
                       (num_envs,))
        self._row_constants = tuple(float(getattr(self, name)) for name in (*_CONSTANTS, "force_mag"))  # Python floats
        self._c = SimpleNamespace(
            **dict(zip(_CONSTANTS + ("four_thirds",), per_env)),
            tau_4N=like([np.array([float(self.tau)])], (4, num_envs))[0],
            max_episode_steps=like([np.array([self.max_episode_steps], dtype=self.steps.dtype)], (num_envs,))[0],
            force=np.array([-self.force_mag, self.force_mag]),  # np.sign(action - 0.5) * force_mag, by action
        )
        self.sub_rngs: list[np.random.Generator] = [
            seeding.np_random(None)[0] for _ in range(num_envs)
        ]

    def _draw_starts(self, which: np.ndarray) -> np.ndarray:
        """(4, k) start states, one draw of 4 from each resetting sub-env's RNG: what
        ``uniform(low, high, size=4)`` draws (its ``low + (high - low) u``, the same bits;
        tests/test_runner.py), scaled for all of them at once."""
        u_K4 = np.array([self.sub_rngs[i].random(4) for i in which])
        return (self.low + (self.high - self.low) * u_K4).T

    def reset(
        self,
        *,
        seed: int | Sequence[int] | None = None,
        options: dict[str, Any] | None = None,
    ) -> tuple[np.ndarray, dict[str, Any]]:
        if seed is not None:
            seeds = (
                [seed + i for i in range(self.num_envs)] if isinstance(seed, (int, np.integer)) else list(seed)
            )
            if len(seeds) != self.num_envs:
                raise ValueError(f"reset got {len(seeds)} seeds for {self.num_envs} sub-envs")
            self.sub_rngs = [seeding.np_random(int(s))[0] for s in seeds]
        super().reset(seed=None, options=options)
        self.state = self._draw_starts(np.arange(self.num_envs))
        return self.state.T.astype(np.float32), {}

    def step(self, action: np.ndarray):
        """Gymnasium's ``CartPoleVectorEnv.step``, the same numbers (tested bit for bit), with the
        resets drawn from each sub-env's own generator. Its expressions are Gymnasium's, in
        Gymnasium's order. It leaves out what costs a vector step most at few sub-envs: checking
        the actions against the action space, and the shared generator's reset draws that the
        per-sub-env ones replace. Up to :data:`ROWS_MAX` sub-envs the physics steps row by row in
        Python floats (:meth:`_physics_rows`), above it as array expressions (:meth:`_physics_arrays`)."""
        c = self._c
        rows = None
        if self.num_envs <= ROWS_MAX:
            try:
                rows = self._physics_rows(action)
            except ValueError:  # math.cos of an infinite angle raises where np.cos gives NaN: the arrays' path
                pass
        if rows is not None:
            state, terminated = rows
        else:
            state = self._physics_arrays(action)
            # |x| > threshold is (x < -threshold) | (x > threshold), NaN included (both false)
            terminated = (np.abs(state[0]) > c.x_threshold) | (np.abs(state[2]) > c.theta_threshold_radians)
        self.state = state
        self.steps += 1
        truncated = self.steps >= c.max_episode_steps
        reward = -terminated.astype(np.float32) if self._sutton_barto_reward else self._ones.copy()
        resetting = self.prev_done.nonzero()[0]
        if resetting.size:  # next-step autoreset: these sub-envs start a new episode instead
            self.state[:, resetting] = self._draw_starts(resetting)
            self.steps[resetting] = 0
            reward[resetting] = 0.0
            terminated[resetting] = False
            truncated[resetting] = False
        self.prev_done = terminated | truncated
        return self.state.T.astype(np.float32), reward, terminated, truncated, {}

    def _physics_arrays(self, action: np.ndarray) -> np.ndarray:
        """The next ``(4, N)`` state as Gymnasium's array expressions, with the constants as
        per-sub-env arrays (:func:`rl_lab.batched.numerics.like`), the force looked up by action,
        and the four Euler updates as one."""
        c = self._c
        state = self.state
        x, x_dot, theta, theta_dot = state
        force = c.force[action]
        costheta = np.cos(theta)
        sintheta = np.sin(theta)
        temp = (force + c.polemass_length * np.square(theta_dot) * sintheta) / c.total_mass
        thetaacc = (c.gravity * sintheta - costheta * temp) / (
            c.length * (c.four_thirds - c.masspole * np.square(costheta) / c.total_mass))
        xacc = temp - c.polemass_length * thetaacc * costheta / c.total_mass
        if self.kinematics_integrator == "euler":  # the four updates x + tau x' as one (4, N) expression
            rate = state[_RATE_ROWS]  # x_dot, x_dot, theta_dot, theta_dot, then rows 1 and 3 replaced
            rate[1], rate[3] = xacc, thetaacc
            return state + c.tau_4N * rate
        x_dot = x_dot + c.tau * xacc  # semi-implicit euler
        x = x + c.tau * x_dot
        theta_dot = theta_dot + c.tau * thetaacc
        theta = theta + c.tau * theta_dot
        state = np.empty((4, self.num_envs))  # np.stack of the four rows, without its checks
        state[0], state[1], state[2], state[3] = x, x_dot, theta, theta_dot
        return state

    def _physics_rows(self, action: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The next ``(4, N)`` state and the terminations, one sub-env at a time in Python floats:
        ``CartPoleEnv.step``'s expressions in its order. A float64 ``+ - * /`` rounds the same in
        Python as in numpy, ``x * x`` is ``np.square``, and ``math.cos``/``math.sin`` give
        ``np.cos``/``np.sin``'s bits for float64 (both the C library's; the bit-for-bit test runs
        this path and the array one). At a few sub-envs this costs a fraction of the ~30 array
        calls of :meth:`_physics_arrays`, each of which has a fixed cost of its own."""
        g, mp, tm, length, pml, tau, x_max, theta_max, force_mag = self._row_constants
        euler = self.kinematics_integrator == "euler"
        rows, terminated = [], []
        for (x, x_dot, theta, theta_dot), a in zip(self.state.T.tolist(), action.tolist()):
            force = force_mag if a == 1 else -force_mag
            costheta, sintheta = math.cos(theta), math.sin(theta)
            temp = (force + pml * (theta_dot * theta_dot) * sintheta) / tm
            thetaacc = (g * sintheta - costheta * temp) / (length * (4.0 / 3.0 - mp * (costheta * costheta) / tm))
            xacc = temp - pml * thetaacc * costheta / tm
            if euler:
                x, x_dot, theta, theta_dot = x + tau * x_dot, x_dot + tau * xacc, theta + tau * theta_dot, theta_dot + tau * thetaacc
            else:
                x_dot = x_dot + tau * xacc
                x = x + tau * x_dot
                theta_dot = theta_dot + tau * thetaacc
                theta = theta + tau * theta_dot
            rows.append((x, x_dot, theta, theta_dot))
            terminated.append(abs(x) > x_max or abs(theta) > theta_max)  # NaN: both false, as in the arrays
        return np.array(rows).T, np.array(terminated)

    # ------------------------------------------------------------ as tensors (rl_lab.batched.fused)
    def draw_resets(self, starts_4N: np.ndarray, stepped: np.ndarray | None = None) -> None:
        """Before :meth:`step_tensors`: the start states of the sub-envs whose next step resets them
        (among ``stepped``, bool; None: all), into their columns of ``starts_4N``; the same draws, from
        the same generators, as :meth:`step` makes for them (a step draws nothing else, so drawing
        before the physics changes no number)."""
        resetting = (self.prev_done if stepped is None else self.prev_done & stepped).nonzero()[0]
        if resetting.size:
            starts_4N[:, resetting] = self._draw_starts(resetting)

    def step_tensors(self, state, steps, prev_done, starts, action):
        """:meth:`step` as torch operations, for a step traced into one ``torch.compile`` graph
        (``agent.compile=true``): ``state`` ``(4, N)`` float64, ``steps`` and ``prev_done`` are
        tensors sharing this env's own arrays (``torch.from_numpy``), written in place; ``starts``
        the resetting sub-envs' starts (:meth:`draw_resets`); ``action`` ``(N,)`` int64. Returns
        the observations ``(N, 4)`` float32, rewards, terminations and truncations. Gymnasium's
        expressions in float64, as :meth:`_physics_arrays`; Inductor's vectorised ``cos``/``sin``
        may round the last bit otherwise than the C library (tests/test_fused.py bounds it)."""
        import torch  # only the compiled path needs it

        stepped, terminated = physics_tensors(state, action, self._row_constants, self.kinematics_integrator == "euler")
        new_steps = steps + 1
        truncated = new_steps >= self.max_episode_steps
        reward = -terminated.to(torch.float32) if self._sutton_barto_reward else torch.ones_like(stepped[0], dtype=torch.float32)
        # next-step autoreset: the sub-envs done last step start their next episode instead
        state.copy_(torch.where(prev_done, starts, stepped))
        steps.copy_(torch.where(prev_done, 0, new_steps))
        reward = torch.where(prev_done, 0.0, reward)
        terminated, truncated = terminated & ~prev_done, truncated & ~prev_done
        prev_done.copy_(terminated | truncated)
        return state.t().to(torch.float32), reward, terminated, truncated

    def side_by_side(self, seeds: Sequence[int], episodes: int) -> tuple["PerRunCartPoleVectorEnv", np.ndarray]:
        """A new env of ``len(seeds) * episodes`` sub-envs, sub-env ``k * episodes + m`` at the
        start of episode m of a sub-env reset with ``seeds[k]``, and its observations.

        A reset draws ``uniform(-0.05, 0.05, size=4)`` from the sub-env's generator and a step
        draws nothing, so the m-th episode played one after another in a sub-env starts from
        the m-th draw of ``np_random(seeds[k])``; and the steps of an episode depend only on its
        start. M episodes in a row are therefore M sub-envs played side by side, step for step
        the same (rl_lab.runner.evaluate plays greedy evaluations this way). Each sub-env is
        meant for one episode: its autoresets draw from one generator shared by all.
        """
        wide = type(self)(num_envs=len(seeds) * episodes, **self._kwargs)
        wide.reset()
        starts = []
        for seed in seeds:  # the draws of reset(seed=[seed]) and of its next episodes' autoresets
            rng = seeding.np_random(int(seed))[0]
            starts += [rng.uniform(self.low, self.high, size=(4,)) for _ in range(episodes)]
        wide.state = np.stack(starts, axis=1)
        spare = seeding.np_random(0)[0]
        wide.sub_rngs = [spare] * wide.num_envs
        return wide, wide.state.T.astype(np.float32)

    def get_state(self) -> dict[str, Any]:
        """Everything the next steps depend on (rl-lab checkpoints): plain arrays and RNG states."""
        return {
            "state": np.array(self.state, dtype=np.float64),
            "steps": self.steps.copy(),
            "prev_done": self.prev_done.copy(),
            "sub_rngs": [rng.bit_generator.state for rng in self.sub_rngs],
        }

    def set_state(self, saved: dict[str, Any]) -> None:
        self.state = np.array(saved["state"], dtype=np.float64)
        self.steps = np.array(saved["steps"], dtype=np.int32)
        self.prev_done = np.array(saved["prev_done"], dtype=np.bool_)
        for rng, st in zip(self.sub_rngs, saved["sub_rngs"], strict=True):
            rng.bit_generator.state = st


def physics_tensors(state, action, constants: tuple[float, ...], euler: bool = True):
    """The next ``(4, N)`` state and the terminations as torch operations: Gymnasium's
    ``CartPoleVectorEnv.step`` expressions in its order, ``constants`` its gravity, masspole,
    total_mass, length, polemass_length, tau, x_threshold, theta_threshold_radians and force_mag."""
    import torch

    g, mp, tm, length, pml, tau, x_max, theta_max, force_mag = constants
    x, x_dot, theta, theta_dot = state.unbind(0)
    force = torch.where(action == 1, force_mag, -force_mag).to(state.dtype)
    costheta, sintheta = torch.cos(theta), torch.sin(theta)
    temp = (force + pml * theta_dot.square() * sintheta) / tm
    thetaacc = (g * sintheta - costheta * temp) / (length * (4.0 / 3.0 - mp * costheta.square() / tm))
    xacc = temp - pml * thetaacc * costheta / tm
    if euler:
        stepped = torch.stack([x + tau * x_dot, x_dot + tau * xacc, theta + tau * theta_dot, theta_dot + tau * thetaacc])
    else:  # semi-implicit euler
        x_dot = x_dot + tau * xacc
        theta_dot = theta_dot + tau * thetaacc
        stepped = torch.stack([x + tau * x_dot, x_dot, theta + tau * theta_dot, theta_dot])
    return stepped, (stepped[0].abs() > x_max) | (stepped[2].abs() > theta_max)


def make_vector(config: CartPoleConfig, num_envs: int, render_mode: str | None = None) -> PerRunCartPoleVectorEnv:
    """The registry's factory: one sub-env per run."""
    return PerRunCartPoleVectorEnv(
        num_envs=num_envs,
        max_episode_steps=config.max_episode_steps,
        sutton_barto_reward=config.sutton_barto_reward,
        render_mode=render_mode,
    )
