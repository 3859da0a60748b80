"""``rl-lab-compare``: overlay the averaged curves of several experiments.

    rl-lab-compare sweep=outputs/multirun/2026-12-13/20-23-13      # a Hydra sweep dir ...
    rl-lab-compare sweep=<value of the rl_lab.sweep_dir tag>       # ... or its MLflow tag
    rl-lab-compare runs=<parent id>,<parent id> metric=return_mean
    rl-lab-compare filter="tags.rl_lab.env = 'cartpole'"           # any MLflow search filter
    rl-lab-compare sweep=... group_by=runner.seed                  # pool jobs that differ only in the seed
    rl-lab -m experiment=compare_cartpole_steps && rl-lab-compare sweep=<its sweep dir> x=steps

Arguments are ``key=value`` like the other rl-lab commands; ``tracking_uri``
(default ``sqlite:///outputs/mlflow.db``), ``experiment`` (``rl-lab``),
``window`` (moving average for display), ``x`` (``episodes`` or ``steps``: the
curves by episode or on the env-step grid), ``out`` (folder) and ``log``
(``true``: log the figure and table to a new MLflow run tagged
``rl_lab.mode=compare``) complete them.

Each experiment (an MLflow parent run) is labelled by what differs between
them: the Hydra overrides whose values are not the same in every job. The
table holds the summary metrics with their CIs, sorted by the final return,
printed and saved as CSV and Markdown next to ``compare.png``.
"""

from __future__ import annotations

import contextlib
import inspect
import shlex
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import pandas as pd

from rl_lab import aggregate

DEFAULTS = {
    "sweep": None,
    "runs": None,
    "filter": None,
    "metric": "return_mean",
    "tracking_uri": "sqlite:///outputs/mlflow.db",
    "experiment": "rl-lab",
    "group_by": None,
    "window": "1",
    "out": None,
    "log": "true",
    "ci": "0.95",
    "x": "episodes",
    "aggregates": "true",
    "seed": "0",
    "reps": "2000",
}
EXTRA = "compare"  # the optional extra that brings rliable: pip install 'rl-lab[compare]'
FINAL_SCORE = "final_return_mean"  # each child run's final score (runner.final_episodes)
TRUE, FALSE = ("1", "true", "yes"), ("0", "false", "no")
X_AXES = {"episodes": ("", "episode"), "steps": ("_by_step", "env steps per run")}
SUMMARY_COLUMNS = [
    "final_return_mean", "final_return_ci_low", "final_return_ci_high", "final_return_iqm",
    "return_auc", "episodes_to_threshold", "eval_return_mean", "eval_return_ci_low", "eval_return_ci_high",
    "eval_success_rate", "best_agent_eval_return_mean", "best_agent_eval_success_rate", "wall_time_s", "env_steps_per_s",
]


class CompareError(ValueError):
    pass


def saved(fig, ax, path: Path) -> Path:
    """A figure's grid and legend, laid out and written to ``path`` (the figure is closed)."""
    import matplotlib.pyplot as plt

    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path

def parse_args(argv: Sequence[str]) -> dict[str, Any]:
    args = dict(DEFAULTS)
    for item in argv:
        key, sep, value = item.partition("=")
        if not sep or key not in DEFAULTS:
            raise CompareError(f"argument {item!r}: expected key=value with key one of {', '.join(DEFAULTS)}")
        args[key] = value
    if args["x"] not in X_AXES:
        raise CompareError(f"x={args['x']}: allowed {', '.join(X_AXES)}")
    if sum(args[k] is not None for k in ("sweep", "runs", "filter")) != 1:
        raise CompareError("give exactly one of sweep=<dir or tag>, runs=<id,id,...>, filter=<MLflow filter>")
    if str(args["aggregates"]).lower() not in TRUE + FALSE:
        raise CompareError(f"aggregates={args['aggregates']}: allowed true or false")
    for key in ("seed", "reps"):
        try:
            value = int(args[key])
        except ValueError:
            value = -1
        if value < (0 if key == "seed" else 1):
            raise CompareError(f"{key}={args[key]}: expected an integer >= {0 if key == 'seed' else 1}")
    return args


def find_parents(client: Any, experiment: str, args: dict[str, Any]) -> list[Any]:
    """The parent runs (experiments) selected by sweep=, runs= or filter=."""
    if args["runs"]:
        return [client.get_run(r.strip()) for r in args["runs"].split(",") if r.strip()]
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        raise CompareError(f"no MLflow experiment {experiment!r} in this store")
    if args["sweep"]:
        sweep = args["sweep"]
        tag = str(Path(sweep).resolve()) if Path(sweep).exists() else sweep
        query = f"tags.rl_lab.sweep_dir = '{tag}'"
    else:
        query = args["filter"]
    runs = client.search_runs([exp.experiment_id], filter_string=query, max_results=5000)
    parents = [r for r in runs if "mlflow.parentRunId" not in r.data.tags and r.data.tags.get("rl_lab.mode") is None]
    if not parents:
        raise CompareError(f"no rl-lab experiments match {query!r}")
    return sorted(parents, key=lambda r: (r.data.tags.get("rl_lab.job_num", ""), r.info.start_time))


def overrides_of(run: Any) -> dict[str, str]:
    items = shlex.split(run.data.tags.get("rl_lab.overrides", ""))
    return dict(item.split("=", 1) for item in items if "=" in item)


def display_key(key: str) -> str:
    """An override's key as a label shows it: ``+experiment@_global_`` (a preset swept by a
    compare preset, conf/experiment/compare_*.yaml) reads ``experiment``."""
    return key.lstrip("+").removesuffix("@_global_")


def labels(parents: Sequence[Any], ignore: Sequence[str] = ()) -> list[str]:
    """What differs between the jobs: their overrides whose values are not all equal."""
    ovs = [overrides_of(r) for r in parents]
    keys = sorted(k for k in {k for o in ovs for k in o} if k not in ignore and display_key(k) not in ignore)
    differing = [k for k in keys if len({o.get(k) for o in ovs}) > 1]
    if not differing:  # nothing in the overrides tells them apart: fall back to params
        params = [r.data.params for r in parents]
        pkeys = sorted({k for p in params for k in p} - set(ignore))
        differing = [k for k in pkeys if len({p.get(k) for p in params}) > 1]
        ovs = params
    if not differing:
        return [r.info.run_name or r.info.run_id[:8] for r in parents]
    return [", ".join(f"{display_key(k)}={o.get(k, '-')}" for k in differing) for o in ovs]


def curves_of(client: Any, run_id: str, metric: str, x: str = "episodes") -> pd.DataFrame:
    """Mean and CI band of one experiment per episode (``x=episodes``) or on its env-step
    grid (``x=steps``: the ``*_by_step`` metrics), from its MLflow metric history."""
    suffix = X_AXES[x][0]

    def history(name: str) -> pd.Series:
        pts = client.get_metric_history(run_id, name + suffix)
        return pd.Series({m.step: m.value for m in pts}, dtype=float).sort_index()

    df = pd.DataFrame({"mean": history(metric)})
    if metric == "return_mean":
        df["low"], df["high"] = history("return_ci_low"), history("return_ci_high")
    return df


def pooled_runs(client: Any, run_id: str, workdir: Path) -> pd.DataFrame:
    """One experiment's curves.csv artifact (a row per run and episode)."""
    local = Path(client.download_artifacts(run_id, "curves.csv", str(workdir / run_id)))
    return pd.read_csv(local)


def pooled_curve(frames: Sequence[pd.DataFrame], x: str, confidence: float) -> tuple[pd.DataFrame, Any]:
    """The runs of several experiments as one (runs renumbered): their curve and RunResult."""
    offset, parts = 0, []
    for df in frames:
        parts.append(df.assign(run=df["run"] + offset))
        offset += int(df["run"].max()) + 1
    result = aggregate.result_from_curves(pd.concat(parts))
    stats = dict(confidence=confidence, n_resamples=2000)
    if x == "steps":
        curve = aggregate.aggregate_steps_curve(result, points=200, **stats).set_index("env_step")
    else:
        curve = aggregate.aggregate_curve(aggregate.common_episodes(result), **stats).set_index("episode")
    return pd.DataFrame({"mean": curve["return_mean"], "low": curve["return_ci_low"],
                         "high": curve["return_ci_high"]}), result


# ---------------------------------------------------------------------------------------------
# Aggregate views of Agarwal et al. 2021 (rliable): IQM, performance profiles, P(X > Y)


@contextlib.contextmanager
def _pandas3_arch_compat():
    """rliable 1.2.0 needs arch < 8, and arch 7.2's import of ``arch.univariate`` calls pandas'
    private ``deprecate_kwarg(old, new)``, which pandas 3 made ``deprecate_kwarg(klass, old,
    new)``: for the import only, the old call is passed on with the warning class pandas 2 used."""
    try:
        from pandas.util import _decorators
        original = _decorators.deprecate_kwarg
        first = next(iter(inspect.signature(original).parameters), None)
    except (ImportError, AttributeError, TypeError, ValueError):
        yield
        return
    if first != "klass" or "arch" in sys.modules:
        yield
        return

    def deprecate_kwarg(*args: Any, **kwargs: Any) -> Any:
        if args and isinstance(args[0], str):
            args = (FutureWarning, *args)
        return original(*args, **kwargs)

    _decorators.deprecate_kwarg = deprecate_kwarg
    try:
        yield
    finally:
        _decorators.deprecate_kwarg = original


def require_rliable() -> None:
    """A CompareError naming the extra when rliable is not installed, without importing it
    (its import, arch and statsmodels, takes seconds: an error in the arguments or the runs
    should not wait for it)."""
    import importlib.util

    if importlib.util.find_spec("rliable") is None:
        raise CompareError("the aggregate views (IQM, performance profiles, probability of improvement) need "
                           f"rliable (not installed): pip install 'rl-lab[{EXTRA}]', or give aggregates=false")


def load_rliable() -> tuple[Any, Any]:
    """rliable's ``library`` and ``metrics`` modules; missing: a CompareError naming the extra."""
    try:
        with _pandas3_arch_compat():
            from rliable import library, metrics
    except ImportError as exc:
        raise CompareError(f"the aggregate views (IQM, performance profiles, probability of improvement) need "
                           f"rliable ({exc}): pip install 'rl-lab[{EXTRA}]', or give aggregates=false") from None
    return library, metrics


@contextlib.contextmanager
def seeded(seed: int):
    """rliable's stratified bootstraps draw from numpy's global generator: seeded for one
    estimate, and the caller's global state restored after it."""
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


def iqm_estimates(scores: dict[str, np.ndarray], *, confidence: float = 0.95, reps: int = 2000,
                  seed: int = 0) -> pd.DataFrame:
    """IQM of each experiment's (runs, tasks) score matrix, with its stratified bootstrap CI
    (percentile, over runs within each task): a row per experiment."""
    library, metrics = load_rliable()
    rows = []
    for name, s_RT in scores.items():
        with seeded(seed):
            point, interval = library.get_interval_estimates(
                {name: s_RT}, lambda x: np.array([metrics.aggregate_iqm(x)]), reps=reps,
                confidence_interval_size=confidence)
        rows.append({"label": name, "runs": s_RT.shape[0], "tasks": s_RT.shape[1], "iqm": float(point[name][0]),
                     "iqm_ci_low": float(interval[name][0, 0]), "iqm_ci_high": float(interval[name][1, 0]),
                     "min": float(s_RT.min()), "max": float(s_RT.max())})
    return pd.DataFrame(rows)


def tie_fraction(s_x: np.ndarray, s_y: np.ndarray) -> float:
    """The fraction of (run of X, run of Y) pairs with equal scores, averaged over tasks."""
    return float(np.mean([np.mean(s_x[:, t, None] == s_y[None, :, t]) for t in range(s_x.shape[1])]))


def probability_of_improvement(s_x: np.ndarray, s_y: np.ndarray) -> float:
    """rliable's ``metrics.probability_of_improvement`` (per task Mann-Whitney U / (n m), averaged
    over tasks) by counting pairs at once: the same number, without a scipy test per resample."""
    per_task = [np.mean(s_x[:, t, None] > s_y[None, :, t]) + 0.5 * np.mean(s_x[:, t, None] == s_y[None, :, t])
                for t in range(s_x.shape[1])]
    return float(np.mean(per_task))


def improvement_probabilities(scores: dict[str, np.ndarray], *, confidence: float = 0.95, reps: int = 2000,
                              seed: int = 0) -> pd.DataFrame:
    """P(X > Y) for each ordered pair of experiments: on each task the chance that a random run
    of X scores above a random run of Y (a tie counts a half: rliable's Mann-Whitney U / (n m)),
    averaged over tasks, with a stratified bootstrap CI of X's and Y's runs resampled
    independently. P(Y > X) = 1 - P(X > Y), its CI mirrored; ``p_tie``: the tied pairs."""
    library, _ = load_rliable()
    names, rows = list(scores), []
    for i, x in enumerate(names):
        for y in names[i + 1:]:
            with seeded(seed):
                point, interval = library.get_interval_estimates(
                    {"p": [scores[x], scores[y]]}, probability_of_improvement, reps=reps,
                    confidence_interval_size=confidence)
            p, low, high = float(point["p"]), float(np.ravel(interval["p"])[0]), float(np.ravel(interval["p"])[1])
            tie = tie_fraction(scores[x], scores[y])
            rows.append({"x": x, "y": y, "p": p, "ci_low": low, "ci_high": high, "p_tie": tie})
            rows.append({"x": y, "y": x, "p": 1.0 - p, "ci_low": 1.0 - high, "ci_high": 1.0 - low, "p_tie": tie})
    frame = pd.DataFrame(rows, columns=["x", "y", "p", "ci_low", "ci_high", "p_tie"])
    order = {n: k for k, n in enumerate(names)}
    return frame.sort_values(["x", "y"], key=lambda c: c.map(order)).reset_index(drop=True)


def improvement_matrix(improvement: pd.DataFrame, names: Sequence[str]) -> pd.DataFrame:
    """P(row > column), NaN on the diagonal."""
    matrix = pd.DataFrame(np.nan, index=list(names), columns=list(names))
    for row in improvement.itertuples():
        matrix.loc[row.x, row.y] = row.p
    return matrix


def performance_profiles(scores: dict[str, np.ndarray], taus: np.ndarray, *, confidence: float = 0.95,
                         reps: int = 2000, seed: int = 0) -> dict[str, pd.DataFrame]:
    """Each experiment's score distribution (the fraction of its runs, over all tasks, whose
    final score is above each threshold in ``taus``) with its stratified bootstrap CI band."""
    library, _ = load_rliable()
    taus = np.asarray(taus, dtype=float)

    def above(s_RT: np.ndarray, tau_T: Any) -> np.ndarray:  # rliable's run_score_deviation, for every tau at once
        return (np.reshape(s_RT, (-1, 1)) > np.asarray(tau_T)[None, :]).mean(axis=0)

    out = {}
    for name, s_RT in scores.items():
        with seeded(seed):
            profile, interval = library.create_performance_profile(
                {name: s_RT}, taus, custom_profile_func=above, reps=reps, confidence_interval_size=confidence)
        out[name] = pd.DataFrame({"tau": taus, "fraction": profile[name], "low": interval[name][0],
                                  "high": interval[name][1]})
    return out


def final_scores(client: Any, parent: Any) -> np.ndarray:
    """Each completed run's final score (its child run's ``final_return_mean``), by run index."""
    children = client.search_runs([parent.info.experiment_id],
                                  filter_string=f"tags.mlflow.parentRunId = '{parent.info.run_id}'", max_results=50000)
    found = sorted((int(c.data.tags.get("rl_lab.run_index", 0)), c.data.metrics[FINAL_SCORE])
                   for c in children if FINAL_SCORE in c.data.metrics)
    return np.array([v for _, v in found], dtype=float)


def is_env_key(key: str) -> bool:
    key = display_key(key)
    return key == "env" or key.startswith("env.")


def score_matrices(client: Any, parents: Sequence[Any], row_labels: Sequence[str],
                   group_by: str | None) -> tuple[dict[str, np.ndarray], list[str], str | None, dict[str, str]]:
    """The (runs, tasks) final-score matrix of each experiment for rliable, one task per env.

    One env: an experiment is a row of the table (its label). Several: the jobs that differ only
    in the env (and ``group_by``) are one experiment, its label the overrides that tell the
    others apart, and each task's scores are min-max normalised over all its runs. Returns the
    matrices, the tasks, a note for the reader (or None) and each parent's experiment name."""
    task_of = [p.data.tags.get("rl_lab.env_id") or p.data.tags.get("rl_lab.env", "?") for p in parents]
    tasks = sorted(set(task_of))
    if len(tasks) == 1:
        names = list(row_labels)
    else:
        ignore = [k for p in parents for k in overrides_of(p) if is_env_key(k)] + ([group_by] if group_by else [])
        names = labels(parents, ignore=ignore)
    cells: dict[str, dict[str, list[float]]] = {}
    for parent, name, task in zip(parents, names, task_of):
        cells.setdefault(name, {}).setdefault(task, []).extend(final_scores(client, parent).tolist())
    note = None
    missing = {n: sorted(set(tasks) - set(by_task)) for n, by_task in cells.items() if set(by_task) != set(tasks)}
    if missing:
        raise CompareError("the aggregate views need every experiment on every env: "
                           + "; ".join(f"{n} lacks {', '.join(m)}" for n, m in missing.items())
                           + " (or give aggregates=false)")
    empty = [f"{n} on {t}" for n, by_task in cells.items() for t, v in by_task.items() if not v]
    if empty:
        raise CompareError(f"no completed run with a {FINAL_SCORE} for {', '.join(empty)} (or give aggregates=false)")
    if len(tasks) > 1:
        flat = {t: np.concatenate([np.asarray(cells[n][t]) for n in cells]) for t in tasks}
        low, span = {t: flat[t].min() for t in tasks}, {t: np.ptp(flat[t]) or 1.0 for t in tasks}
        note = (f"{len(tasks)} tasks ({', '.join(tasks)}): each task's final scores min-max normalised "
                "over all compared runs on it")
        uneven = [n for n, by_task in cells.items() if len({len(v) for v in by_task.values()}) > 1]
        if uneven:
            note += f"; {', '.join(uneven)}: the first runs of each task, as many as its fewest"
    scores = {}
    for name, by_task in cells.items():
        runs = min(len(v) for v in by_task.values())
        s_RT = np.stack([np.asarray(by_task[t][:runs], dtype=float) for t in tasks], axis=1)
        if len(tasks) > 1:
            s_RT = (s_RT - np.array([low[t] for t in tasks])) / np.array([span[t] for t in tasks])
        scores[name] = s_RT
    return scores, tasks, note, dict(zip((p.info.run_id for p in parents), names))


def aggregate_views(scores: dict[str, np.ndarray], out: Path, *, confidence: float, reps: int, seed: int,
                    score_label: str) -> dict[str, Any]:
    """IQM, probability of improvement and performance profiles of ``scores``, their figures
    written to ``out`` (compare_iqm.png, compare_profile.png) and the pairs to compare_improvement.csv."""
    stats = dict(confidence=confidence, reps=reps, seed=seed)
    iqm = iqm_estimates(scores, **stats)
    improvement = improvement_probabilities(scores, **stats)
    lo = min(float(s.min()) for s in scores.values())
    hi = max(float(s.max()) for s in scores.values())
    pad = 0.02 * (hi - lo) if hi > lo else 1.0  # from below the lowest score (all runs above) to above the highest
    taus = np.linspace(lo - pad, hi + pad, 101)
    profiles = performance_profiles(scores, taus, **stats)
    improvement_csv = out / "compare_improvement.csv"
    improvement.to_csv(improvement_csv, index=False)
    return {"iqm": iqm, "improvement": improvement, "improvement_matrix": improvement_matrix(improvement, list(scores)),
            "profiles": profiles, "improvement_csv": improvement_csv,
            "iqm_plot": plot_iqm(iqm, out / "compare_iqm.png", confidence=confidence, score_label=score_label),
            "profile_plot": plot_profiles(profiles, out / "compare_profile.png", confidence=confidence,
                                          score_label=score_label)}


def aggregates_markdown(views: dict[str, Any], *, confidence: float, reps: int, seed: int, note: str | None) -> str:
    """The IQM table and the P(row > column) matrix (with CIs) as Markdown sections."""
    iqm = views["iqm"].rename(columns={"label": "experiment"})
    ci = f"{confidence:.0%} stratified bootstrap CI, {reps} resamples, seed {seed}"
    lines = [f"\n## IQM of the final scores ({ci})\n"]
    if note:
        lines.append(f"{note}.\n")
    lines.append(iqm.to_markdown(index=False, floatfmt=".2f") + "\n")
    cells = {(r.x, r.y): f"{r.p:.2f} [{r.ci_low:.2f}, {r.ci_high:.2f}]" for r in views["improvement"].itertuples()}
    names = list(views["improvement_matrix"].index)
    matrix = pd.DataFrame([[cells.get((x, y), "-") for y in names] for x in names], index=names, columns=names)
    lines.append(f"\n## Probability of improvement P(row > column) ({ci}; a tie counts a half)\n")
    lines.append(matrix.rename_axis("P(row > column)").to_markdown() + "\n")
    lines.append("\n![IQM](compare_iqm.png)\n\n![performance profiles](compare_profile.png)\n")
    return "".join(lines)


def plot_iqm(iqm: pd.DataFrame, path: Path, *, confidence: float, score_label: str) -> Path:
    """Each experiment's IQM with its CI, as Agarwal et al.'s interval plots."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 0.6 * len(iqm) + 1.6), dpi=120)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for k, row in enumerate(iqm.itertuples()):
        color = colors[k % len(colors)]
        ax.barh(k, row.iqm_ci_high - row.iqm_ci_low, left=row.iqm_ci_low, height=0.6, color=color, alpha=0.6)
        ax.plot([row.iqm, row.iqm], [k - 0.3, k + 0.3], color="black", linewidth=2)
    ax.set_yticks(range(len(iqm)), iqm["label"], fontsize=8)
    ax.invert_yaxis()
    ax.margins(x=0.05)
    ax.set_xlabel(f"IQM of the {score_label}")
    ax.set_title(f"IQM with {confidence:.0%} stratified bootstrap CI")
    ax.grid(axis="x", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_profiles(profiles: dict[str, pd.DataFrame], path: Path, *, confidence: float, score_label: str) -> Path:
    """Performance profiles: the fraction of runs above each score, with CI bands."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5), dpi=120)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for k, (name, df) in enumerate(profiles.items()):
        color = colors[k % len(colors)]
        ax.plot(df["tau"], df["fraction"], color=color, linewidth=1.8, label=name)
        ax.fill_between(df["tau"], df["low"], df["high"], color=color, alpha=0.2, linewidth=0)
    ax.set_xlabel(f"{score_label} (threshold \N{GREEK SMALL LETTER TAU})")
    ax.set_ylabel("fraction of runs with score > \N{GREEK SMALL LETTER TAU}")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(f"performance profiles with {confidence:.0%} stratified bootstrap CI")
    return saved(fig, ax, path)


def compare(args: dict[str, Any]) -> dict[str, Any]:
    from rl_lab.mlflow_store import RetryingClient, prepare_uri

    with_aggregates = args["aggregates"].lower() in TRUE
    if with_aggregates:
        require_rliable()  # a missing extra is one line before any work (the import itself waits)
    client = RetryingClient(prepare_uri(args["tracking_uri"]))
    parents = find_parents(client, args["experiment"], args)
    out = Path(args["out"] or f"outputs/compare/{time.strftime('%Y-%m-%d/%H-%M-%S')}")
    out.mkdir(parents=True, exist_ok=True)
    metric, window, confidence = args["metric"], int(args["window"]), float(args["ci"])
    group_by = args["group_by"]

    names = labels(parents, ignore=[group_by] if group_by else [])
    rows, curves = [], []
    if group_by:
        # pool the runs of jobs that share a label (differ only in group_by)
        for label in dict.fromkeys(names):
            members = [p for p, n in zip(parents, names) if n == label]
            curve, result = pooled_curve([pooled_runs(client, p.info.run_id, out / "artifacts") for p in members],
                                         args["x"], confidence)
            curves.append((label, curve))
            final_R = result.last_means(100)
            low, high = aggregate.bootstrap_ci(final_R, confidence=confidence, n_resamples=2000, seed=0, method="BCa")
            rows.append({"label": label, "jobs": len(members), "runs": len(final_R),
                         "final_return_mean": final_R.mean(), "final_return_ci_low": low[0],
                         "final_return_ci_high": high[0], "return_auc": float(np.nanmean(result.returns_RE)),
                         "run_ids": ",".join(p.info.run_id for p in members)})
    else:
        for parent, label in zip(parents, names):
            curves.append((label, curves_of(client, parent.info.run_id, metric, args["x"])))
            m = parent.data.metrics
            rows.append({"label": label, "runs": int(parent.data.params.get("runner.runs", 0)),
                         **{c: m.get(c, np.nan) for c in SUMMARY_COLUMNS}, "run_ids": parent.info.run_id})
    table = pd.DataFrame(rows).sort_values("final_return_mean", ascending=False, na_position="last")
    table = table.dropna(axis=1, how="all").reset_index(drop=True)
    plot_path = plot_curves(curves, out / "compare.png", metric=metric, window=window, confidence=confidence,
                            x_label=X_AXES[args["x"]][1])
    views, extra_md = None, ""
    seed, reps = int(args["seed"]), int(args["reps"])
    if with_aggregates:
        order = {label: k for k, label in enumerate(table["label"])}
        scores, tasks, note, name_of = score_matrices(client, parents, names, group_by)
        scores = dict(sorted(scores.items(), key=lambda kv: order.get(kv[0], len(order))))
        views = aggregate_views(scores, out, confidence=confidence, reps=reps, seed=seed,
                                score_label="final return" if len(tasks) == 1 else "normalised final return")
        views |= {"scores": scores, "tasks": tasks, "note": note}
        table = with_aggregate_columns(table, views, name_of)
        extra_md = aggregates_markdown(views, confidence=confidence, reps=reps, seed=seed, note=note)
    csv_path, md_path = out / "compare.csv", out / "compare.md"
    table.to_csv(csv_path, index=False)
    shown = table.drop(columns=["run_ids"])
    md_path.write_text(shown.astype(object).where(shown.notna(), None).to_markdown(
        index=False, missingval="-", floatfmt=[".2f" if c.startswith("P(") else ".1f" for c in shown.columns])
        + "\n" + extra_md)
    with pd.option_context("display.width", 200, "display.max_columns", 30):
        print(shown.drop(columns=[c for c in shown.columns if c.startswith("P(")])
              .to_string(index=False, float_format=lambda v: f"{v:.1f}"))
        if views is not None:
            print_aggregates(views, confidence=confidence, reps=reps, seed=seed)
    images = [plot_path] + ([views["iqm_plot"], views["profile_plot"]] if views else [])
    print(f"figure: {', '.join(map(str, images))}\ntable:  {csv_path} , {md_path}"
          + (f" , {views['improvement_csv']}" if views else ""))
    result = {"table": table, "plot": plot_path, "csv": csv_path, "markdown": md_path, "run_id": None,
              "curves": curves}
    if views is not None:
        result |= views
    if args["log"].lower() in TRUE:
        exp = client.get_experiment_by_name(args["experiment"])
        run = client.create_run(exp.experiment_id, run_name="compare", tags={
            "rl_lab.mode": "compare", "rl_lab.compared": ",".join(p.info.run_id for p in parents),
            "rl_lab.compare_args": " ".join(f"{k}={v}" for k, v in args.items() if v is not None)})
        for path in images + [csv_path, md_path] + ([views["improvement_csv"]] if views else []):
            client.log_artifact(run.info.run_id, str(path))
        client.set_terminated(run.info.run_id, "FINISHED")
        result["run_id"] = run.info.run_id
        print(f"MLflow: logged to run {run.info.run_id}")
    return result


def with_aggregate_columns(table: pd.DataFrame, views: dict[str, Any], name_of: dict[str, str]) -> pd.DataFrame:
    """The table with each row's IQM and CI and its P(row > other) columns: one env, the IQM of
    the row's final returns (``final_return_iqm*``); several, its experiment's (column
    ``experiment``) IQM of normalised scores (``normalized_iqm*``)."""
    one_task = len(views["tasks"]) == 1
    key = "label" if one_task else "experiment"
    prefix = "final_return_iqm" if one_task else "normalized_iqm"
    table = table.drop(columns=[c for c in table.columns if c.startswith(prefix)])
    if not one_task:
        table.insert(1, "experiment", [name_of[ids.split(",")[0]] for ids in table["run_ids"]])
    iqm = views["iqm"].set_index("label")[["iqm", "iqm_ci_low", "iqm_ci_high"]]
    iqm.columns = [prefix, f"{prefix}_ci_low", f"{prefix}_ci_high"]
    matrix = views["improvement_matrix"].add_prefix("P(> ").rename(columns=lambda c: c + ")")
    extra = iqm.join(matrix)
    at = list(table.columns).index("final_return_mean") + 1 if "final_return_mean" in table else len(table.columns)
    joined = table.join(extra, on=key)
    cols = list(table.columns[:at]) + list(extra.columns) + list(table.columns[at:])
    return joined[cols]


def print_aggregates(views: dict[str, Any], *, confidence: float, reps: int, seed: int) -> None:
    ci = f"{confidence:.0%} stratified bootstrap CI, {reps} resamples, seed {seed}"
    if views["note"]:
        print(views["note"])
    print(f"\nIQM of the final scores ({ci}):")
    print(views["iqm"].to_string(index=False, float_format=lambda v: f"{v:.2f}"))
    print(f"\nprobability of improvement P(row > column) ({ci}; a tie counts a half):")
    cells = {(r.x, r.y): f"{r.p:.2f} [{r.ci_low:.2f}, {r.ci_high:.2f}]" for r in views["improvement"].itertuples()}
    names = list(views["improvement_matrix"].index)
    print(pd.DataFrame([[cells.get((x, y), "-") for y in names] for x in names], index=names,
                       columns=names).to_string())


def plot_curves(curves: Sequence[tuple[str, pd.DataFrame]], path: Path, *, metric: str, window: int, confidence: float,
                x_label: str = "episode") -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 5), dpi=120)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (label, df) in enumerate(curves):
        color = colors[i % len(colors)]
        x = df.index.to_numpy()
        ax.plot(x, aggregate.moving_average(df["mean"].to_numpy(), window), color=color, linewidth=1.8, label=label)
        if "low" in df:
            ax.fill_between(x, aggregate.moving_average(df["low"].to_numpy(), window),
                            aggregate.moving_average(df["high"].to_numpy(), window), color=color, alpha=0.2, linewidth=0)
    ax.set_xlabel(x_label)
    ax.set_ylabel(metric + (f" ({window}-point moving average)" if window > 1 else ""))
    ax.set_title(f"mean over runs with {confidence:.0%} bootstrap CI" if metric == "return_mean" else metric)
    return saved(fig, ax, path)


def main(argv: Sequence[str] | None = None) -> None:
    try:
        compare(parse_args(sys.argv[1:] if argv is None else argv))
    except CompareError as exc:
        print(f"rl-lab-compare: error: {exc}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
