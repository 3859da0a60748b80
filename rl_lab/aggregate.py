"""Across-run statistics (pandas, scipy.stats) and the learning-curve plot."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from scipy import stats

from rl_lab.runner import RunResult


def curves_frame(result: RunResult) -> pd.DataFrame:
    """Long table, one row per run and finished episode: run, seed, episode, return, length,
    epsilon, env_steps (the run's transitions when the episode ended)."""
    runs, width = result.returns_RE.shape
    have_RE = np.arange(width)[None, :] < result.episodes_R[:, None]  # a step budget's runs differ in episodes
    return pd.DataFrame(
        {
            "run": np.repeat(np.arange(runs), width),
            "seed": np.repeat(result.seeds, width),
            "episode": np.tile(np.arange(width), runs),
            "return": result.returns_RE.ravel(),
            "length": result.lengths_RE.ravel(),
            "epsilon": result.epsilon_RE.ravel(),
            "env_steps": result.env_steps_RE.ravel(),
        }
    )[have_RE.ravel()]


def result_from_curves(curves: pd.DataFrame) -> RunResult:
    """A :class:`RunResult` from a ``curves.csv`` table (one row per run and finished episode);
    a table without ``env_steps`` gets each run's running sum of episode lengths."""
    curves = curves.sort_values(["run", "episode"])
    if "env_steps" not in curves:
        curves = curves.assign(env_steps=curves.groupby("run")["length"].cumsum())
    wide = {col: curves.pivot(index="run", columns="episode", values=col)
            for col in ("return", "length", "epsilon", "env_steps")}
    episodes_R = curves.groupby("run")["episode"].size().to_numpy()
    return RunResult(seeds=curves.groupby("run")["seed"].first().to_numpy(),
                     returns_RE=wide["return"].to_numpy(dtype=float), lengths_RE=wide["length"].fillna(0).to_numpy(dtype=np.int64),
                     epsilon_RE=wide["epsilon"].to_numpy(dtype=float), env_steps=int(curves["length"].sum()),
                     vector_steps=0, wall_time_s=0.0,
                     env_steps_RE=wide["env_steps"].fillna(0).to_numpy(dtype=np.int64), episodes_R=episodes_R)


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


def aggregate_curve(returns_RE: np.ndarray, *, confidence: float, n_resamples: int, seed: int = 0,
                    x: np.ndarray | None = None, x_name: str = "episode") -> pd.DataFrame:
    """Mean, std, bootstrap CI and IQM of the return over runs at each column: per episode,
    or at the points ``x`` named ``x_name`` (the env-step grid of :func:`values_at_steps`)."""
    low, high = bootstrap_ci(returns_RE, confidence=confidence, n_resamples=n_resamples, seed=seed)
    return pd.DataFrame(
        {
            x_name: np.arange(returns_RE.shape[1]) if x is None else x,
            "return_mean": returns_RE.mean(axis=0),
            "return_std": returns_RE.std(axis=0, ddof=1) if returns_RE.shape[0] > 1 else 0.0,
            "return_ci_low": low,
            "return_ci_high": high,
            "return_iqm": iqm(returns_RE, axis=0),
        }
    )


def common_episodes(result: RunResult) -> np.ndarray:
    """(R, E') returns of the episodes every run finished (all E under an episode budget)."""
    return result.returns_RE[:, : int(result.episodes_R.min())]


def step_grid(result: RunResult, points: int) -> np.ndarray:
    """``points`` evenly spaced env-step counts where every run has finished an episode:
    from the latest first episode end to the earliest last one (all runs share the grid)."""
    first = int(result.env_steps_RE[:, 0].max())
    last = int(min(result.env_steps_RE[k, n - 1] for k, n in enumerate(result.episodes_R)))
    return np.unique(np.linspace(first, max(first, last), points).round().astype(np.int64))


def values_at_steps(result: RunResult, grid_G: np.ndarray, window: int = 1) -> np.ndarray:
    """(R, G): at each grid step, the mean return of the run's last ``window`` episodes
    finished by then (window 1: the last one's return), a step function of env steps."""
    out = np.empty((len(result.seeds), grid_G.size))
    for k, n in enumerate(result.episodes_R):  # a loop over runs, after training: each row is vectorised
        smoothed_E = moving_average(result.returns_RE[k, :n], window)
        last_G = np.searchsorted(result.env_steps_RE[k, :n], grid_G, side="right") - 1
        out[k] = smoothed_E[last_G]
    return out


def aggregate_steps_curve(result: RunResult, *, points: int, confidence: float, n_resamples: int,
                          seed: int = 0) -> pd.DataFrame:
    """:func:`aggregate_curve` on the common env-step grid (column ``env_step``)."""
    grid_G = step_grid(result, points)
    return aggregate_curve(values_at_steps(result, grid_G), confidence=confidence, n_resamples=n_resamples,
                           seed=seed, x=grid_G, x_name="env_step")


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
    grid_G: np.ndarray | None = None,
) -> dict[str, float]:
    """Summary metrics for comparison tables.

    ``final_return_*``: each run's mean over its last ``final_episodes``
    episodes, then mean/CI/IQM over runs. ``return_auc``: the mean return over
    all episodes of all runs (learning speed and level in one number).
    ``episodes_to_threshold``: see :func:`episodes_to_threshold`;
    ``steps_to_threshold``: the first point of the env-step grid ``grid_G``
    where the mean over runs of each run's last-``final_episodes`` average
    reaches ``threshold`` (both absent when never reached).
    """
    final_R = result.last_means(final_episodes)
    low, high = bootstrap_ci(final_R, confidence=confidence, n_resamples=n_resamples, seed=seed, method="BCa")
    extra: dict[str, float] = {"return_auc": float(np.nanmean(result.returns_RE))}
    if threshold is not None:
        common_RE = common_episodes(result)
        hit = episodes_to_threshold(common_RE.mean(axis=0), threshold, min(final_episodes, common_RE.shape[1]))
        if hit is not None:
            extra["episodes_to_threshold"] = float(hit)
        if grid_G is not None:
            reached = np.flatnonzero(values_at_steps(result, grid_G, final_episodes).mean(axis=0) >= threshold)
            if reached.size:
                extra["steps_to_threshold"] = float(grid_G[reached[0]])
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


def _draw_curve(ax: Any, x: np.ndarray, runs_RX: np.ndarray, mean_X: np.ndarray, low_X: np.ndarray,
                high_X: np.ndarray, confidence: float) -> None:
    for run_curve in runs_RX:
        ax.plot(x, run_curve, color="tab:blue", alpha=0.12, linewidth=0.7)
    ax.fill_between(x, low_X, high_X, color="tab:blue", alpha=0.3, linewidth=0,
                    label=f"{confidence:.0%} bootstrap CI of the mean")
    ax.plot(x, mean_X, color="tab:blue", linewidth=2, label=f"mean of {runs_RX.shape[0]} runs")


def plot_learning_curve(
    returns_RE: np.ndarray,
    curve: pd.DataFrame,
    path: str | Path,
    *,
    window: int = 1,
    title: str = "",
    confidence: float = 0.95,
    reference: dict[str, Any] | None = None,
    result: RunResult | None = None,
    x: str = "episodes",
    points: int = 200,
    n_resamples: int = 2000,
    seed: int = 0,
) -> Path:
    """Mean (solid), CI band, and each run drawn faintly behind (as the CartPole article's figure).

    ``x="episodes"``: ``returns_RE`` and its per-episode ``curve``, smoothed by a
    ``window``-episode moving average. ``x="steps"``: the runs of ``result`` on
    their common env-step grid, each run's value the mean of its last ``window``
    episodes (:func:`values_at_steps`), mean and band computed from those values.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5), dpi=120)
    if x == "steps":
        grid_G = step_grid(result, points)
        v_RG = values_at_steps(result, grid_G, window)
        low, high = bootstrap_ci(v_RG, confidence=confidence, n_resamples=n_resamples, seed=seed)
        _draw_curve(ax, grid_G, v_RG, v_RG.mean(axis=0), low, high, confidence)
        ax.set_xlabel("env steps per run")
        ylabel = "return" + (f" (mean of the last {window} episodes)" if window > 1 else " (last episode)")
    else:
        episodes = curve["episode"].to_numpy()
        _draw_curve(ax, episodes, moving_average(returns_RE, window),
                    moving_average(curve["return_mean"].to_numpy(), window),
                    moving_average(curve["return_ci_low"].to_numpy(), window),
                    moving_average(curve["return_ci_high"].to_numpy(), window), confidence)
        ax.set_xlabel("episode")
        ylabel = "return" + (f" ({window}-episode moving average)" if window > 1 else "")
    for label, value in (reference or {}).items():
        ax.axhline(value, color="gray", linestyle="--", linewidth=1, label=label)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="best")  # where it covers the fewest points: a curve rising to 0 (Pendulum) runs along the top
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
