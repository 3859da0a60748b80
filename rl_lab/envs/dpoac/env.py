"""The DPOAC Gymnasium env and the settings and step arithmetic it shares with the vector env."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import logger, spaces
from omegaconf import OmegaConf
from omegaconf.errors import ConfigKeyError, ValidationError

from rl_lab.config import ConfigError, DPOACConfig, validate
from rl_lab.envs.dpoac.model import DPOACParams, _rk4_T, dop853_step
from rl_lab.envs.dpoac.rendering import SCREEN_SIZE, draw, frame, import_pygame

__all__ = ["DPOACEnv", "make_settings", "force_values"]


def make_settings(values: Mapping[str, Any]) -> DPOACConfig:
    """Env settings from keyword values: :class:`~rl_lab.config.DPOACConfig`'s defaults, types and ranges.

    OmegaConf's structured config converts and type-checks the values (as it
    does for rl-lab's ``env.*`` keys); :func:`rl_lab.config.validate` checks
    ranges and cross-field rules. An unknown name raises ``TypeError``, a bad
    value :class:`~rl_lab.config.ConfigError` (a ``ValueError``) naming it.
    """
    # OmegaConf takes Python scalars only; numpy scalars (e.g. random draws) are unwrapped
    plain = {k: v.item() if isinstance(v, np.generic) else v for k, v in values.items()}
    try:
        merged = OmegaConf.merge(OmegaConf.structured(DPOACConfig), plain)
    except ConfigKeyError as e:
        known = ", ".join(f.name for f in dataclasses.fields(DPOACConfig))
        raise TypeError(f"unknown DPOAC setting {e.key!r}; known: {known}") from None
    except ValidationError as e:
        raise ConfigError(f"{e.full_key}={e.value!r}: {str(e).splitlines()[0]}") from None
    settings = OmegaConf.to_object(merged)
    validate(settings)
    return settings


def force_values(force_max: float, force_levels: int | None) -> np.ndarray | None:
    """The ``force_levels`` evenly spaced forces in ``[-force_max, force_max]``; None for a continuous force."""
    return None if force_levels is None else np.linspace(-force_max, force_max, force_levels)


def check_render_mode(render_mode: str | None, allowed: list[str]) -> None:
    if render_mode is not None and render_mode not in allowed:
        raise ValueError(f"render_mode must be None or one of {allowed}, got {render_mode!r}")


class _Core:
    """Validated settings and the step arithmetic shared by both env classes.

    Both classes call the same methods on (N, 6) batches (N = 1 for the single
    env), so a single env and sub-env i of a vector env given the same seed and
    actions run through identical floating-point operations.
    """

    def __init__(self, settings: DPOACConfig):
        self.settings = settings
        self.params = DPOACParams.of(settings)
        self.continuous = settings.force_levels is None
        self.forces = force_values(settings.force_max, settings.force_levels)

    def action_space(self) -> spaces.Discrete | spaces.Box:
        s = self.settings
        if self.continuous:
            return spaces.Box(-s.force_max, s.force_max, shape=(1,), dtype=np.float32)
        return spaces.Discrete(s.force_levels)

    def box_forces(self, actions: Any, shapes: tuple[tuple[int, ...], ...], n: int) -> np.ndarray | None:
        """Forces (n,) float64 of continuous actions, or None if ``actions`` is not a finite number array of
        one of ``shapes`` (the caller raises, naming its action space).

        Out-of-range forces are clipped to ``[-force_max, force_max]`` rather than rejected: Box actions come
        from users, policies and noise, and may overshoot (Gymnasium's Pendulum and MountainCarContinuous clip
        too). Clipping in float64 against ``force_max`` itself also absorbs the float32 rounding of the Box
        bounds. The value is not rounded to float32: a float64 action is applied as given.
        """
        try:
            a = np.asarray(actions)
        except (ValueError, TypeError):  # ragged or otherwise not an array
            return None
        if a.shape not in shapes or a.dtype.kind not in "biuf" or not np.isfinite(a).all():
            return None
        f = self.settings.force_max
        return np.clip(a.astype(np.float64).reshape(n), -f, f)

    def observation_space(self) -> spaces.Box:
        # Positions: a state that just failed lies at most one step past a
        # threshold, so twice the thresholds bound every returned observation
        # (as CartPole does); velocities are unbounded.
        s = self.settings
        high = np.array(
            [2.0 * s.x_threshold, 2.0 * s.theta_threshold, 2.0 * s.theta_threshold, np.inf, np.inf, np.inf],
            dtype=np.float32,
        )
        return spaces.Box(-high, high, dtype=np.float32)

    def start_state(self, rng: np.random.Generator) -> np.ndarray:
        """One start state (6,), drawn from ``rng`` only (paper sec. 6)."""
        noise = self.settings.init_noise
        if self.settings.perturb_all:
            return rng.uniform(-noise, noise, size=6)
        s = np.zeros(6)
        s[1:3] = rng.uniform(-noise, noise, size=2)
        return s

    def advance(self, states: np.ndarray, u: np.ndarray, active: np.ndarray | None = None) -> np.ndarray:
        """States (N, 6) after one env step under the forces ``u`` (N,) float64, held for ``dt``.

        ``active`` (bool (N,)) limits the per-env DOP853 loop to sub-envs whose
        result is used; RK4 integrates the whole batch (cheaper than masking).
        """
        s = self.settings
        if s.integrator == "rk4":
            y = np.ascontiguousarray(states.T)
            return np.ascontiguousarray(_rk4_T(y, u, s.dt, s.substeps, self.params.coeffs).T)
        out = states.copy()
        for i in (range(states.shape[0]) if active is None else np.flatnonzero(active)):
            out[i] = dop853_step(states[i], u[i], s.dt, self.params)
        return out

    def terminated(self, states: np.ndarray) -> np.ndarray:
        # cart off the track or either rod below horizontal (paper sec. 6);
        # a NaN state (never from these equations) also counts as failure
        s = self.settings
        ok = (np.abs(states[:, 0]) <= s.x_threshold) & (np.abs(states[:, 1:3]) <= s.theta_threshold).all(axis=1)
        return ~ok

    def rewards(self, states: np.ndarray) -> np.ndarray:
        s = self.settings
        if s.reward == "alive":
            return np.ones(states.shape[0])
        # shaped: 1 at upright and centred, falling quadratically to 0 at the
        # failure bounds: 1 - mean((x/x_thr)^2, (th1/th_thr)^2, (th2/th_thr)^2)
        z = (
            (states[:, 0] / s.x_threshold) ** 2
            + (states[:, 1] / s.theta_threshold) ** 2
            + (states[:, 2] / s.theta_threshold) ** 2
        )
        return np.clip(1.0 - z / 3.0, 0.0, 1.0)


def _setting(name: str) -> property:
    return property(lambda self: getattr(self._core.settings, name), doc=f"The ``{name}`` setting (read-only).")


class SettingsViews:
    """Read-only views of the settings, for both env classes (which hold a ``_core``)."""

    _core: _Core
    params = property(lambda self: self._core.params, doc="Physical parameters (:class:`DPOACParams`).")
    forces = property(
        lambda self: None if self._core.forces is None else self._core.forces.copy(),
        doc="Force (N) of each action index; None with a continuous force (``force_levels=None``).",
    )
    settings = property(
        lambda self: dataclasses.replace(self._core.settings), doc="A copy of all settings (``DPOACConfig``)."
    )
    dt = _setting("dt")
    max_steps = _setting("max_steps")
    x_threshold = _setting("x_threshold")
    theta_threshold = _setting("theta_threshold")
    integrator = _setting("integrator")
    substeps = _setting("substeps")

    def _state_shape(self) -> tuple[int, ...]:
        raise NotImplementedError

    @property
    def state(self) -> np.ndarray | None:
        """The current state ``(x, th1, th2, x', th1', th2')``, float64 (one row per sub-env of a
        vector env); settable."""
        return self._state

    @state.setter
    def state(self, value: np.ndarray) -> None:
        s = np.array(value, dtype=np.float64)
        if s.shape != self._state_shape():
            raise ValueError(f"state must have shape {self._state_shape()}, got {s.shape}")
        self._state = s


class DPOACEnv(SettingsViews, gym.Env[np.ndarray, Any]):
    """Double inverted pendulum on a cart (DPOAC), balance task.

    ## Description

    A cart moves on a frictionless track of half-length ``x_threshold``; two
    uniform rods hang in series above it on frictionless hinges, both starting
    near upright. Pushing the cart left or right must keep both rods up. The
    dynamics are the Lagrangian model of Crowe-Wright (2018) and Bogdanov (2004)
    used by the DPOAC paper (2022); :mod:`rl_lab.envs.dpoac.model` derives
    them. The upright equilibrium is unstable and the free system is chaotic.

    ## Action Space

    ``Discrete(force_levels)``: action ``k`` applies the horizontal force
    ``-force_max + k * 2 force_max / (force_levels - 1)`` newtons, held for
    ``dt``. With the default 2 levels (the paper's):

    | Num | Action                          |
    |-----|---------------------------------|
    | 0   | push the cart left  (-30 N)     |
    | 1   | push the cart right (+30 N)     |

    ``force_levels=None``: a continuous force, ``Box(-force_max, force_max,
    (1,), float32)``; action ``[u]`` applies ``u`` newtons, held for ``dt``.

    | Num | Action                           | Min        | Max       |
    |-----|----------------------------------|------------|-----------|
    | 0   | horizontal force on the cart (N) | -force_max | force_max |

    The env clips ``u`` to ``[-force_max, force_max]`` (an action beyond the
    bounds pushes with ``force_max``, as Gymnasium's Pendulum does), so
    actions from a policy or with added noise need no clipping of their own;
    it takes ``u`` as float64 (a float32 action converts exactly) and raises
    ``ValueError`` for a non-finite ``u`` or a shape other than ``(1,)`` (a
    scalar is accepted too).

    ## Observation Space

    ``Box(6,)`` float32, the full state; angles are absolute, from upright,
    positive towards +x, not wrapped.

    | Num | Observation               | Min                 | Max                |
    |-----|---------------------------|---------------------|--------------------|
    | 0   | cart position x (m)       | -2 x_threshold      | 2 x_threshold      |
    | 1   | rod 1 angle theta1 (rad)  | -2 theta_threshold  | 2 theta_threshold  |
    | 2   | rod 2 angle theta2 (rad)  | -2 theta_threshold  | 2 theta_threshold  |
    | 3   | cart velocity (m/s)       | -inf                | inf                |
    | 4   | rod 1 angular vel. (rad/s)| -inf                | inf                |
    | 5   | rod 2 angular vel. (rad/s)| -inf                | inf                |

    A failing state is returned one step past a threshold, within the bounds.

    ## Rewards

    ``reward="alive"`` (default, as CartPole): +1 for every step taken,
    including the step that fails, so the return is the episode length
    (``max_steps`` at most). ``reward="shaped"``: ``1 - ((x/x_threshold)^2 +
    (theta1/theta_threshold)^2 + (theta2/theta_threshold)^2) / 3`` clipped to
    ``[0, 1]``, evaluated on the new state: 1 when upright and centred, 0 at
    the failure bounds.

    ## Starting State

    ``theta1, theta2 ~ U(-init_noise, init_noise)`` (default 0.1 rad), the other
    four components 0. With ``perturb_all=True`` all six components are drawn
    from ``U(-init_noise, init_noise)``.

    ## Episode End

    Termination: ``|x| > x_threshold`` (default 2.4 m: the cart leaves the
    track, as in Gymnasium's cartpole.py which the paper started from) or
    ``|theta1| > theta_threshold`` or ``|theta2| > theta_threshold`` (default
    pi/2: a rod below horizontal). Truncation: after ``max_steps`` steps
    (default 500 = 10 s); the env truncates itself, no TimeLimit wrapper is
    needed.

    ## Arguments

    Keyword arguments only: ``render_mode`` (``None``, ``"rgb_array"`` or
    ``"human"``) and the settings, the fields of
    :class:`rl_lab.config.DPOACConfig`, which defines their defaults and
    allowed ranges (the same as rl-lab's ``env.*`` keys): physical
    parameters ``m_cart, m1, m2`` (kg), ``L1, L2`` (m, full rod lengths),
    ``g`` (``env.unwrapped.params``); ``dt`` (s per step), ``max_steps``,
    ``x_threshold``, ``theta_threshold``, ``force_max`` (N), ``force_levels``
    (an int >= 2, or ``None`` for a continuous force),
    ``integrator`` (``"rk4"`` or the ``"dop853"`` reference), ``substeps``
    (RK4 steps per env step), ``init_noise``, ``perturb_all``, ``reward``.
    An invalid value raises ``ValueError`` naming the argument and its allowed
    range; an unknown name raises ``TypeError``.

    ``env.unwrapped.state`` (6,) float64 can be read and set (e.g. to start
    from a chosen state after ``reset``); ``env.unwrapped.forces`` holds the
    force of each action (``None`` with a continuous force),
    ``env.unwrapped.settings`` all settings. The LQR reference controller,
    for either action space, is :mod:`rl_lab.agents.lqr`.

    ## Version History

    * v0: initial version (rl-lab 0.1). Later in 0.1: ``force_levels=None``, a
      continuous force (the discrete env is unchanged, number for number, so
      the id stays v0).

    ## Example

    >>> import gymnasium as gym
    >>> import rl_lab  # registers rl_lab/DPOAC-v0
    >>> env = gym.make("rl_lab/DPOAC-v0", force_levels=5)
    >>> env.action_space
    Discrete(5)
    >>> obs, info = env.reset(seed=0)
    >>> obs.shape, obs.dtype
    ((6,), dtype('float32'))
    >>> obs, reward, terminated, truncated, info = env.step(4)  # push right at full force
    >>> reward, terminated, truncated, bool(obs[3] > 0)
    (1.0, False, False, True)
    >>> env = gym.make("rl_lab/DPOAC-v0", force_levels=None)  # a continuous force
    >>> env.action_space
    Box(-30.0, 30.0, (1,), float32)
    >>> _ = env.reset(seed=0)
    >>> obs, *_ = env.step(np.array([-12.5], dtype=np.float32))  # push left with 12.5 N
    >>> bool(obs[3] < 0), env.unwrapped.forces
    (True, None)
    >>> DPOACEnv(force_levels=1)
    Traceback (most recent call last):
    ...
    rl_lab.config.ConfigError: force_levels=1 is out of range: allowed 2 <= value
    """

    metadata: dict[str, Any] = {"render_modes": ["human", "rgb_array"], "render_fps": 50}

    def __init__(self, *, render_mode: str | None = None, **settings: Any):
        self._core = _Core(make_settings(settings))
        check_render_mode(render_mode, self.metadata["render_modes"])
        self.render_mode = render_mode
        self.metadata = {**type(self).metadata, "render_fps": max(1, round(1.0 / self._core.settings.dt))}
        self.action_space = self._core.action_space()
        self.observation_space = self._core.observation_space()
        self._state: np.ndarray | None = None
        self._steps = 0
        self._steps_beyond_terminated: int | None = None
        self._last_force = 0.0
        self._screen: Any = None
        self._clock: Any = None

    def _state_shape(self) -> tuple[int, ...]:
        return (6,)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._state = self._core.start_state(self.np_random)
        self._steps = 0
        self._steps_beyond_terminated = None
        self._last_force = 0.0
        if self.render_mode == "human":
            self.render()
        return self._state.astype(np.float32), {}

    def step(self, action: Any):
        if self._state is None:
            raise RuntimeError("Call reset before using step method.")
        if self._core.continuous:
            # not Box.contains: that rejects out-of-range actions, which the env clips instead
            u = self._core.box_forces(action, ((1,), ()), 1)
            if u is None:
                raise ValueError(f"{action!r} ({type(action)}) is not a valid action in {self.action_space}")
        elif self.action_space.contains(action):
            u = self._core.forces[np.array([int(action)])]
        else:
            raise ValueError(f"{action!r} ({type(action)}) is not a valid action in {self.action_space}")
        self._state = self._core.advance(self._state[None, :], u)[0]
        self._last_force = float(u[0])
        self._steps += 1
        terminated = bool(self._core.terminated(self._state[None, :])[0])
        truncated = self._steps >= self._core.settings.max_steps
        reward = float(self._core.rewards(self._state[None, :])[0])
        if self._steps_beyond_terminated is not None:
            # stepping a finished episode (CartPole's convention): no reward
            if self._steps_beyond_terminated == 0:
                logger.warn(
                    "You are calling 'step()' even though this environment has already returned "
                    "terminated = True. Call 'reset()' before stepping again."
                )
            self._steps_beyond_terminated += 1
            reward = 0.0
        elif terminated:
            self._steps_beyond_terminated = 0
        if self.render_mode == "human":
            self.render()
        return self._state.astype(np.float32), reward, terminated, truncated, {}

    def render(self):
        if self.render_mode is None:
            gym.logger.warn(
                "You are calling render method without specifying any render mode, "
                'e.g. gym.make("rl_lab/DPOAC-v0", render_mode="rgb_array")'
            )
            return None
        if self._state is None:
            raise RuntimeError("Call reset before rendering.")
        pygame, gfxdraw = import_pygame()
        if self._screen is None:
            # display only (pygame.init() would also open the audio mixer)
            if self.render_mode == "human":
                pygame.display.init()
                pygame.display.set_caption("DPOAC")
                self._screen = pygame.display.set_mode(SCREEN_SIZE)
            else:
                self._screen = pygame.Surface(SCREEN_SIZE)
        if self._clock is None:
            self._clock = pygame.time.Clock()
        self._screen.blit(draw(pygame, gfxdraw, self._state, self._last_force, self._core.settings), (0, 0))
        if self.render_mode == "human":
            pygame.event.pump()
            self._clock.tick(self.metadata["render_fps"])
            pygame.display.flip()
            return None
        return frame(pygame, self._screen)

    def close(self):
        if self._screen is not None:
            import pygame

            if self.render_mode == "human":
                pygame.display.quit()
            pygame.quit()
            self._screen = None
            self._clock = None
