"""A tracking-server outage mid-experiment: does training stall, is anything lost?

    python benchmarks/bench_tracking_outage.py                  # the issue's set-up (~8 min)
    python benchmarks/bench_tracking_outage.py --down-s 20 --episodes 400

Runs the real ``rl-lab`` command (tabular Q on CartPole, 4 runs) against a real
``mlflow server`` on loopback (a fresh one each time), in interleaved pairs, in the same call:

* **undisturbed**: the server answers throughout;
* **outage**: the server is SIGKILLed ``--kill-after-s`` seconds after the first episode
  reaches it and started again ``--down-s`` seconds later (same store, same port).

It prints each training loop's wall time (the parent's ``wall_time_s``: the loop only, not
the wait for the server at the end), the ratio of their medians (identical runs on this 2-core machine vary by about 20%),
the command's whole wall time, and what
MLflow holds afterwards: parents, children, and points per episode metric (each must be
exactly the episode count, steps 0..E-1).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_common import command, machine  # noqa: E402  (benchmarks/)
from mlflow.tracking import MlflowClient  # noqa: E402

from rl_lab.mlflow_store import EPISODE_METRICS  # noqa: E402
from tests.servers import MlflowServer  # noqa: E402
from tests.test_outage import start_rl_lab, wait_for_first_points  # noqa: E402


def held(uri: str, parent_id: str) -> dict:
    """What MLflow holds for one experiment: children, statuses, points per metric."""
    client = MlflowClient(uri)
    parent = client.get_run(parent_id)
    children = client.search_runs([parent.info.experiment_id], f"tags.mlflow.parentRunId = '{parent_id}'")
    counts = {name: sorted({len(client.get_metric_history(c.info.run_id, name)) for c in children})
              for name in EPISODE_METRICS}
    return {"wall_time_s": parent.data.metrics["wall_time_s"], "children": len(children),
            "statuses": sorted({r.info.status for r in [parent, *children]}), "points": counts}


def one(root: Path, server: MlflowServer, args, outage: bool) -> dict:
    cwd = root / ("outage" if outage else "undisturbed")
    cwd.mkdir()
    start = time.perf_counter()
    proc = start_rl_lab(cwd, f"runner.runs={args.runs}", f"runner.episodes={args.episodes}", "runner.progress=none",
                        "runner.eval_episodes=20", f"tracking.uri={server.url}", "tracking.drain_timeout_s=900",
                        f"tracking.run_name={cwd.name}")
    if outage:
        wait_for_first_points(server.url, proc, run_name=cwd.name + "/")
        time.sleep(args.kill_after_s)
        server.kill()
        time.sleep(args.down_s)
        server.start()
    out, err = proc.communicate(timeout=3600)
    if proc.returncode != 0:
        raise SystemExit(f"rl-lab failed:\n{err[-3000:]}")
    parent_id = next(line.split("parent run ")[1].split()[0] for line in out.splitlines() if "parent run " in line)
    return {**held(server.url, parent_id), "command_s": time.perf_counter() - start}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=4)
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--kill-after-s", type=float, default=10.0)
    parser.add_argument("--down-s", type=float, default=150.0)
    parser.add_argument("--repeats", type=int, default=2, help="undisturbed/outage pairs, interleaved")
    args = parser.parse_args()
    print(f"== a tracking-server outage ({machine()})", flush=True)
    print(f"   {command()}", flush=True)
    results = {"undisturbed": [], "outage": []}
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(args.repeats):
            for name in results:  # a fresh server and store for each: a store's history costs its server time
                root = Path(tmp) / f"{name}-{k}"
                with MlflowServer(root / "server") as server:
                    results[name].append(one(root, server, args, outage=name == "outage"))
    print(f"tabular_q on cartpole, {args.runs} runs x {args.episodes} episodes; outage: server SIGKILLed "
          f"{args.kill_after_s:g} s into training, back {args.down_s:g} s later; {args.repeats} interleaved pairs")
    for name, rows in results.items():
        for r in rows:
            print(f"  {name:12s} training loop {r['wall_time_s']:7.1f} s   whole command {r['command_s']:7.1f} s   "
                  f"children {r['children']}  statuses {r['statuses']}  points per metric {r['points']}")
    base = statistics.median(r["wall_time_s"] for r in results["undisturbed"])
    hit = statistics.median(r["wall_time_s"] for r in results["outage"])
    print(f"  training loop, median: undisturbed {base:.1f} s, outage {hit:.1f} s, ratio {hit / base:.3f}")
    complete = all(r["points"][m] == [args.episodes] for rows in results.values() for r in rows for m in EPISODE_METRICS)
    print(f"  every episode metric exactly {args.episodes} points in every child: {complete}")


if __name__ == "__main__":
    main()
