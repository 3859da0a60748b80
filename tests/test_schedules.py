"""The DPOAC paper's linear decay and the constant schedule, on hand-computed values."""

from __future__ import annotations

import numpy as np
import pytest

from rl_lab.schedules import ConstantSchedule, LinearSchedule, make_schedule
from tests.conftest import make_cfg


@pytest.mark.parametrize(
    "start,end,horizon,n,expected",
    [
        (1.0, 0.1, 100, 0, 1.0),
        (1.0, 0.1, 100, 50, 0.55),  # r = 0.5: 0.9 * 0.5 + 0.1
        (1.0, 0.1, 100, 100, 0.1),
        (1.0, 0.1, 100, 250, 0.1),  # r = max(-1.5, 0) = 0
        (0.5, 0.05, 10, 3, 0.365),  # r = 0.7: 0.45 * 0.7 + 0.05
        (1.0, 0.0, 4, 1, 0.75),
    ],
)
def test_linear_matches_paper_formula(start, end, horizon, n, expected):
    eps = LinearSchedule(start=start, end=end, horizon=horizon)(np.array([n]))
    assert eps[0] == pytest.approx(expected, abs=1e-12)


def test_linear_is_per_run():
    eps = LinearSchedule(start=1.0, end=0.0, horizon=10)(np.array([0, 5, 10]))
    np.testing.assert_allclose(eps, [1.0, 0.5, 0.0])


def test_constant():
    np.testing.assert_array_equal(ConstantSchedule(value=0.1)(np.arange(4)), [0.1] * 4)


def test_make_schedule_from_config_uses_registry():
    s = make_schedule(make_cfg("schedule.start=0.8", "schedule.end=0.2", "schedule.horizon=6").schedule)
    assert isinstance(s, LinearSchedule)
    assert s(np.array([3]))[0] == pytest.approx(0.5)
    c = make_schedule(make_cfg("schedule=constant", "schedule.value=0.3").schedule)
    assert c(np.array([99]))[0] == 0.3
