"""Across-run statistics (pandas, scipy.stats) and the learning-curve plot."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from scipy import stats

from rl_lab.runner import RunResult


def curves_frame(result: RunResult) -> pd.DataFrame:
    """Long table, one row per run and episode: run, seed, episode, return, length, epsilon."""
    runs, episodes = result.returns_RE.shape
    return pd.DataFrame(
        {
            "run": np.repeat(np.arange(runs), episodes),
            "seed": np.repeat(result.seeds, episodes),
            "episode": np.tile(np.arange(episodes), runs),
            "return": result.returns_RE.ravel(),
            "length": result.lengths_RE.ravel(),
            "epsilon": result.epsilon_RE.ravel(),
        }
    )


def iqm(x: np.ndarray, axis: int = 0) -> np.ndarray:
    """Interquartile mean (Agarwal et al. 2021): the mean of the middle 50%."""
    return stats.trim_mean(x, 0.25, axis=axis)


def bootstrap_ci(
    x_RN: np.ndarray, *, confidence: float, n_resamples: int, seed: int, method: str = "percentile"
) -> tuple[np.ndarray, np.ndarray]:
    """CI of the mean over runs (axis 0) for each column, by scipy.stats.bootstrap.

    Columns where every run has the same value have a zero-width interval
    (bootstrap would warn about a degenerate distribution).
    """
    x_RN = np.asarray(x_RN, dtype=np.float64)
    if x_RN.ndim == 1:
        x_RN = x_RN[:, None]
    mean_N = x_RN.mean(axis=0)
    low_N, high_N = mean_N.copy(), mean_N.copy()
    varied = np.ptp(x_RN, axis=0) > 0
    if x_RN.shape[0] > 1 and varied.any():
        res = stats.bootstrap(
            (x_RN[:, varied],),
            np.mean,
            axis=0,
            vectorized=True,
            confidence_level=confidence,
            n_resamples=n_resamples,
            method=method,
            batch=max(1, 2_000_000 // max(x_RN.size, 1)),
            rng=np.random.default_rng(seed),
        )
        low_N[varied] = res.confidence_interval.low
        high_N[varied] = res.confidence_interval.high
    return low_N, high_N


def aggregate_curve(returns_RE: np.ndarray, *, confidence: float, n_resamples: int, seed: int = 0) -> pd.DataFrame:
    """Per-episode mean, std, bootstrap CI and IQM of the return over runs."""
    low, high = bootstrap_ci(returns_RE, confidence=confidence, n_resamples=n_resamples, seed=seed)
    return pd.DataFrame(
        {
            "episode": np.arange(returns_RE.shape[1]),
            "return_mean": returns_RE.mean(axis=0),
            "return_std": returns_RE.std(axis=0, ddof=1) if returns_RE.shape[0] > 1 else 0.0,
            "return_ci_low": low,
            "return_ci_high": high,
            "return_iqm": iqm(returns_RE, axis=0),
        }
    )


def episodes_to_threshold(mean_E: np.ndarray, threshold: float, window: int) -> int | None:
    """First episode at which the trailing ``window``-episode average of the mean curve reaches ``threshold``."""
    reached = np.flatnonzero(moving_average(mean_E, window)[window - 1 :] >= threshold)
    return int(reached[0] + window - 1) if reached.size else None


def summarize(
    result: RunResult,
    *,
    final_episodes: int,
    confidence: float,
    n_resamples: int,
    seed: int = 0,
    threshold: float | None = None,
) -> dict[str, float]:
    """Summary metrics for comparison tables.

    ``final_return_*``: each run's mean over its last ``final_episodes``
    episodes, then mean/CI/IQM over runs. ``return_auc``: the area under the
    mean curve per episode (the mean return over all episodes: learning speed
    and level in one number). ``episodes_to_threshold``: see
    :func:`episodes_to_threshold` (absent when never reached).
    """
    final_R = result.returns_RE[:, -final_episodes:].mean(axis=1)
    low, high = bootstrap_ci(final_R, confidence=confidence, n_resamples=n_resamples, seed=seed, method="BCa")
    extra: dict[str, float] = {"return_auc": float(result.returns_RE.mean())}
    if threshold is not None:
        hit = episodes_to_threshold(result.returns_RE.mean(axis=0), threshold, min(final_episodes, result.returns_RE.shape[1]))
        if hit is not None:
            extra["episodes_to_threshold"] = float(hit)
    return extra | {
        "final_return_mean": float(final_R.mean()),
        "final_return_ci_low": float(low[0]),
        "final_return_ci_high": float(high[0]),
        "final_return_iqm": float(iqm(final_R)),
        "final_return_std": float(final_R.std(ddof=1)) if final_R.size > 1 else 0.0,
        "wall_time_s": result.wall_time_s,
        "env_steps": float(result.env_steps),
        "env_steps_per_s": result.env_steps / max(result.wall_time_s, 1e-9),
    }


def moving_average(x: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over ``window`` episodes (shorter at the start), along the last axis."""
    if window <= 1:
        return np.asarray(x, dtype=np.float64)
    c = np.cumsum(np.asarray(x, dtype=np.float64), axis=-1)
    out = c.copy()
    out[..., window:] = c[..., window:] - c[..., :-window]
    n = np.minimum(np.arange(1, x.shape[-1] + 1), window)
    return out / n


def plot_learning_curve(
    returns_RE: np.ndarray,
    curve: pd.DataFrame,
    path: str | Path,
    *,
    window: int = 1,
    title: str = "",
    confidence: float = 0.95,
    reference: dict[str, Any] | None = None,
) -> Path:
    """Mean (solid), CI band, and each run drawn faintly behind (as the CartPole article's figure)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    episodes = curve["episode"].to_numpy()
    fig, ax = plt.subplots(figsize=(8, 4.5), dpi=120)
    for run_curve in moving_average(returns_RE, window):
        ax.plot(episodes, run_curve, color="tab:blue", alpha=0.12, linewidth=0.7)
    band_low = moving_average(curve["return_ci_low"].to_numpy(), window)
    band_high = moving_average(curve["return_ci_high"].to_numpy(), window)
    ax.fill_between(episodes, band_low, band_high, color="tab:blue", alpha=0.3, linewidth=0,
                    label=f"{confidence:.0%} bootstrap CI of the mean")
    ax.plot(episodes, moving_average(curve["return_mean"].to_numpy(), window), color="tab:blue",
            linewidth=2, label=f"mean of {returns_RE.shape[0]} runs")
    for label, value in (reference or {}).items():
        ax.axhline(value, color="gray", linestyle="--", linewidth=1, label=label)
    ax.set_xlabel("episode")
    ax.set_ylabel("return" + (f" ({window}-episode moving average)" if window > 1 else ""))
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path


def value_slice(agent: Any, *, n_dims: int, index: int, low: float, high: float, points: int = 101):
    """V(s) = max_a Q(s, a) along component ``index``, the others at 0 (the CartPole article's figure).

    Returns ``(grid_N, v_RN)``: one curve per run.
    """
    grid_N = np.linspace(low, high, points)
    obs_NO = np.zeros((points, n_dims), dtype=np.float32)
    obs_NO[:, index] = grid_N
    obs_RNO = np.broadcast_to(obs_NO, (agent.num_runs, points, n_dims))
    return grid_N, agent.q_values(obs_RNO).max(axis=-1)


def plot_value_slice(grid_N: np.ndarray, v_RN: np.ndarray, path: str | Path, *, xlabel: str, title: str = "") -> Path:
    """Each run's V slice drawn faintly, their mean in bold."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4), dpi=120)
    for v in v_RN:
        ax.plot(grid_N, v, color="tab:green", alpha=0.2, linewidth=0.8)
    ax.plot(grid_N, v_RN.mean(axis=0), color="tab:green", linewidth=2.2, label=f"mean of {len(v_RN)} runs")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("V(s) = max_a Q(s, a)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path
