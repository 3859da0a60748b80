"""Across-run statistics and the plot."""

from __future__ import annotations

import numpy as np
import pytest

from rl_lab import aggregate
from rl_lab.runner import RunResult


def fake_result(returns_RE):
    R, E = returns_RE.shape
    return RunResult(
        seeds=np.arange(R), returns_RE=returns_RE, lengths_RE=returns_RE.astype(int),
        epsilon_RE=np.zeros((R, E)), env_steps=int(returns_RE.sum()), vector_steps=0, wall_time_s=2.0,
    )


def test_iqm_hand_computed():
    assert aggregate.iqm(np.array([1, 2, 3, 4, 5, 6, 7, 100.0])) == pytest.approx(4.5)


def test_moving_average_hand_computed():
    np.testing.assert_allclose(aggregate.moving_average(np.array([2.0, 4, 6, 8]), 2), [2, 3, 5, 7])
    np.testing.assert_array_equal(aggregate.moving_average(np.array([1.0, 5]), 1), [1, 5])


def test_curve_statistics():
    rng = np.random.default_rng(0)
    returns = rng.normal(100, 10, size=(20, 5))
    returns[:, 4] = 7.0  # every run equal at the last episode
    curve = aggregate.aggregate_curve(returns, confidence=0.95, n_resamples=2000, seed=0)
    np.testing.assert_allclose(curve["return_mean"], returns.mean(0))
    np.testing.assert_allclose(curve["return_std"], returns.std(0, ddof=1))
    assert (curve["return_ci_low"] < curve["return_mean"]).iloc[:4].all()
    assert (curve["return_ci_high"] > curve["return_mean"]).iloc[:4].all()
    # the percentile bootstrap CI of a mean of 20 normals is about +-1.96 sd/sqrt(20)
    half = (curve["return_ci_high"] - curve["return_ci_low"]).iloc[:4] / 2
    np.testing.assert_allclose(half, 1.96 * returns[:, :4].std(0) / np.sqrt(20), rtol=0.25)
    assert curve["return_ci_low"].iloc[4] == curve["return_ci_high"].iloc[4] == 7.0


def test_ci_is_reproducible_and_narrows_with_runs():
    rng = np.random.default_rng(1)
    few, many = rng.normal(0, 1, (5, 1)), rng.normal(0, 1, (200, 1))
    lo1, hi1 = aggregate.bootstrap_ci(few, confidence=0.95, n_resamples=1000, seed=3)
    lo2, hi2 = aggregate.bootstrap_ci(few, confidence=0.95, n_resamples=1000, seed=3)
    assert (lo1, hi1) == (lo2, hi2)
    lo3, hi3 = aggregate.bootstrap_ci(many, confidence=0.95, n_resamples=1000, seed=3)
    assert hi3 - lo3 < hi1 - lo1


def test_summary_final_window():
    returns = np.tile(np.arange(10.0), (4, 1)) + np.arange(4)[:, None]
    s = aggregate.summarize(fake_result(returns), final_episodes=2, confidence=0.95, n_resamples=1000)
    # each run's last two episodes: 8.5 + k, mean over k = 0..3 -> 10
    assert s["final_return_mean"] == pytest.approx(10.0)
    assert s["final_return_ci_low"] <= 10.0 <= s["final_return_ci_high"]
    assert s["env_steps_per_s"] == pytest.approx(returns.sum() / 2.0)


def test_curves_frame_long_format():
    returns = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    df = aggregate.curves_frame(fake_result(returns))
    assert list(df.columns) == ["run", "seed", "episode", "return", "length", "epsilon", "env_steps"]
    assert len(df) == 6
    assert df.query("run == 1 and episode == 2")["return"].item() == 6.0
    assert df.query("run == 1")["env_steps"].tolist() == [4, 9, 15]  # the running sum of the lengths


def test_plot_writes_png(tmp_path):
    import matplotlib.image as mpimg

    returns = np.random.default_rng(0).normal(50, 5, (6, 40))
    curve = aggregate.aggregate_curve(returns, confidence=0.9, n_resamples=500)
    path = aggregate.plot_learning_curve(returns, curve, tmp_path / "c.png", window=5, title="t")
    img = mpimg.imread(path)
    assert img.shape[0] > 300 and img.shape[1] > 500
    assert img[..., :3].std() > 0.05  # something is drawn
