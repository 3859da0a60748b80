"""Epsilon schedules: per-run exploration rates from per-run counters.

A schedule maps each run's counter ``n_R`` (its environment steps, or its
finished episodes, by ``unit``) to that run's epsilon, vectorised over runs.

>>> s = LinearSchedule(start=1.0, end=0.1, horizon=10)
>>> s(np.array([0, 5, 10, 20])).round(3).tolist()
[1.0, 0.55, 0.1, 0.1]
"""

from __future__ import annotations

import numpy as np

from rl_lab.config import ConstantScheduleConfig, LinearScheduleConfig, ScheduleConfig
from rl_lab.registry import schedules


class LinearSchedule:
    """The DPOAC paper's decay ("Machine Learning Methods for Control of a Double Pendulum on A Cart", sec. 5.2.1).

    r = max((N - n) / N, 0) and eps = (s - e) r + e: epsilon falls linearly
    from ``start`` (s) at n = 0 to ``end`` (e) at n = N and stays there.
    """

    def __init__(self, *, start: float, end: float, horizon: int, unit: str = "steps"):
        self.start, self.end, self.horizon, self.unit = start, end, horizon, unit
        self.settled_from = horizon  # from this n on, epsilon is ``end`` (the runner reuses it)

    def __call__(self, n_R: np.ndarray) -> np.ndarray:
        r_R = np.maximum((self.horizon - n_R) / self.horizon, 0.0)
        return (self.start - self.end) * r_R + self.end

    @classmethod
    def from_config(cls, config: LinearScheduleConfig) -> "LinearSchedule":
        return cls(start=config.start, end=config.end, horizon=config.horizon, unit=config.unit)


class ConstantSchedule:
    """The same epsilon at every step (the CartPole article's DQN: 0.1)."""

    unit = "steps"
    settled_from = 0  # never changes (the runner reuses one array)

    def __init__(self, *, value: float):
        self.value = value

    def __call__(self, n_R: np.ndarray) -> np.ndarray:
        return np.full(np.shape(n_R), self.value, dtype=np.float64)

    @classmethod
    def from_config(cls, config: ConstantScheduleConfig) -> "ConstantSchedule":
        return cls(value=config.value)


def make_schedule(config: ScheduleConfig):
    """Build the schedule named by ``config.name`` through the registry."""
    return schedules.load(config.name).from_config(config)


schedules.register("linear", "rl_lab.schedules:LinearSchedule", description="DPOAC paper linear decay")
schedules.register("constant", "rl_lab.schedules:ConstantSchedule", description="fixed epsilon")
