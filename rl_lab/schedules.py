"""Schedules: a value per run from a per-run counter, one type for every scheduled quantity.

Epsilon (the ``schedule`` group), step sizes (``agent.lr``), PPO's clip range
(``agent.clip_range``) and prioritized replay's beta (``agent.per_beta``) are
all a :class:`Schedule`, written in one config shape, :class:`ScheduleConfig`::

    schedule:  {name: linear, start: 1.0, end: 0.05, horizon: 40000, unit: steps}
    agent.lr:  {name: linear, start: 3.0e-4, end: 0.0, horizon: 1000000, unit: steps}
    agent.lr:  5.0e-4          # a number is that value held (name: constant)

A schedule maps each run's counter ``n_R`` (by ``unit``: its env steps, its
finished episodes, or its gradient updates) to that run's value, vectorised
over runs; each use says which units it counts.

>>> s = LinearSchedule(start=1.0, end=0.1, horizon=10)
>>> s(np.array([0, 5, 10, 20])).round(3).tolist()
[1.0, 0.55, 0.1, 0.1]
>>> make_schedule(3e-4, key="agent.lr")(np.array([0, 7])).tolist()
[0.0003, 0.0003]
"""

from __future__ import annotations

from typing import Any

import numpy as np

from rl_lab.config import ScheduleConfig, schedule_config
from rl_lab.registry import schedules


class Schedule:
    """The interface: ``schedule(n_R) -> values_R`` (float64), the ``unit`` n counts, and
    ``settled_from``, the n from which the value no longer changes (None: it may always
    change), which lets the runner reuse one array."""

    unit: str = "steps"
    settled_from: int | None = None

    def __call__(self, n_R: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    @classmethod
    def from_config(cls, config: ScheduleConfig) -> "Schedule":
        raise NotImplementedError


class LinearSchedule(Schedule):
    """The DPOAC paper's decay ("Machine Learning Methods for Control of a Double Pendulum on A Cart", sec. 5.2.1).

    r = max((N - n) / N, 0) and v = (s - e) r + e: the value falls (or rises) linearly
    from ``start`` (s) at n = 0 to ``end`` (e) at n = N and stays there.
    """

    def __init__(self, *, start: float, end: float, horizon: int, unit: str = "steps"):
        self.start, self.end, self.horizon, self.unit = start, end, horizon, unit
        self.settled_from = horizon  # from this n on, the value is ``end``

    def __call__(self, n_R: np.ndarray) -> np.ndarray:
        r_R = np.maximum((self.horizon - n_R) / self.horizon, 0.0)
        return (self.start - self.end) * r_R + self.end

    @classmethod
    def from_config(cls, config: ScheduleConfig) -> "LinearSchedule":
        return cls(start=config.start, end=config.end, horizon=config.horizon, unit=config.unit)


class ConstantSchedule(Schedule):
    """``start`` at every n (the CartPole article's DQN explored with 0.1 throughout)."""

    settled_from = 0  # never changes

    def __init__(self, *, start: float, unit: str = "steps"):
        self.start, self.unit = start, unit

    def __call__(self, n_R: np.ndarray) -> np.ndarray:
        return np.full(np.shape(n_R), self.start, dtype=np.float64)

    @classmethod
    def from_config(cls, config: ScheduleConfig) -> "ConstantSchedule":
        return cls(start=config.start, unit=config.unit)


def make_schedule(config: Any, key: str = "schedule") -> Schedule:
    """Build the schedule of a scheduled setting (a number, a mapping or a :class:`ScheduleConfig`)
    through the registry, by its ``name``."""
    config = schedule_config(config, key)
    return schedules.load(config.name).from_config(config)


schedules.register("linear", "rl_lab.schedules:LinearSchedule", description="DPOAC paper linear decay")
schedules.register("constant", "rl_lab.schedules:ConstantSchedule", description="a fixed value (start)")
