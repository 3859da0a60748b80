"""``rl-lab-compare``: overlay the averaged curves of several experiments.

    rl-lab-compare sweep=outputs/multirun/2026-12-13/20-23-13      # a Hydra sweep dir ...
    rl-lab-compare sweep=<value of the rl_lab.sweep_dir tag>       # ... or its MLflow tag
    rl-lab-compare runs=<parent id>,<parent id> metric=return_mean
    rl-lab-compare filter="tags.rl_lab.env = 'cartpole'"           # any MLflow search filter
    rl-lab-compare sweep=... group_by=runner.seed                  # pool jobs that differ only in the seed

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
}
X_AXES = {"episodes": ("", "episode"), "steps": ("_by_step", "env steps per run")}
SUMMARY_COLUMNS = [
    "final_return_mean", "final_return_ci_low", "final_return_ci_high", "final_return_iqm",
    "return_auc", "episodes_to_threshold", "eval_return_mean", "eval_return_ci_low", "eval_return_ci_high",
    "eval_success_rate", "best_agent_eval_return_mean", "best_agent_eval_success_rate", "wall_time_s", "env_steps_per_s",
]


class CompareError(ValueError):
    pass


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


def labels(parents: Sequence[Any], ignore: Sequence[str] = ()) -> list[str]:
    """What differs between the jobs: their overrides whose values are not all equal."""
    ovs = [overrides_of(r) for r in parents]
    keys = sorted({k for o in ovs for k in o} - set(ignore))
    differing = [k for k in keys if len({o.get(k) for o in ovs}) > 1]
    if not differing:  # nothing in the overrides tells them apart: fall back to params
        params = [r.data.params for r in parents]
        pkeys = sorted({k for p in params for k in p} - set(ignore))
        differing = [k for k in pkeys if len({p.get(k) for p in params}) > 1]
        ovs = params
    if not differing:
        return [r.info.run_name or r.info.run_id[:8] for r in parents]
    return [", ".join(f"{k}={o.get(k, '-')}" for k in differing) for o in ovs]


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


def compare(args: dict[str, Any]) -> dict[str, Any]:
    from rl_lab.mlflow_store import RetryingClient, prepare_uri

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
    csv_path, md_path = out / "compare.csv", out / "compare.md"
    table.to_csv(csv_path, index=False)
    md_path.write_text(table.drop(columns=["run_ids"]).to_markdown(index=False, floatfmt=".1f") + "\n")
    with pd.option_context("display.width", 200, "display.max_columns", 30):
        print(table.drop(columns=["run_ids"]).to_string(index=False, float_format=lambda v: f"{v:.1f}"))
    print(f"figure: {plot_path}\ntable:  {csv_path} , {md_path}")
    result = {"table": table, "plot": plot_path, "csv": csv_path, "markdown": md_path, "run_id": None,
              "curves": curves}
    if args["log"].lower() in ("1", "true", "yes"):
        exp = client.get_experiment_by_name(args["experiment"])
        run = client.create_run(exp.experiment_id, run_name="compare", tags={
            "rl_lab.mode": "compare", "rl_lab.compared": ",".join(p.info.run_id for p in parents),
            "rl_lab.compare_args": " ".join(f"{k}={v}" for k, v in args.items() if v is not None)})
        for path in (plot_path, csv_path, md_path):
            client.log_artifact(run.info.run_id, str(path))
        client.set_terminated(run.info.run_id, "FINISHED")
        result["run_id"] = run.info.run_id
        print(f"MLflow: logged to run {run.info.run_id}")
    return result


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
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def main(argv: Sequence[str] | None = None) -> None:
    try:
        compare(parse_args(sys.argv[1:] if argv is None else argv))
    except CompareError as exc:
        print(f"rl-lab-compare: error: {exc}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
