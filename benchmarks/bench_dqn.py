"""DQN throughput figures, printed, never asserted by the test suite.

1. The reference: the article's loop (benchmarks/reference_dqn_loop.py), one run
   per process, run the way a user would use this 2-core machine: two processes
   at once (one torch thread each), each for the first ``--steps`` env steps.
   Their combined throughput is the sum of the two rates.
2. rl-lab: ``experiment=cartpole_dqn_article`` (20 runs, the article's agent and
   epsilon) through rl-lab's own runner until every run has made ``--steps``
   env steps; env steps per second summed over runs. Run in a fresh process
   per core count (1 and 2; the CLI gives a lone job all cores): on 1 core
   one process; on 2 the default ``agent.workers`` shares the gradient step
   with a helper process, half the runs each (rl_lab/batched/workers.py).
   The helper's start is inside the measured time.
3. The ratio, and the update step's achieved GFLOP/s (learn() on a full replay
   buffer, FLOPs counted from the layer sizes) against the machine's measured
   fp32 matmul peak at the same thread count.

4. The whole command a user types, ``rl-lab experiment=cartpole_dqn_article
   runner.episodes=300`` (start-up, training with its periodic checks and uneven
   tail, the final greedy evaluations and the report, into a fresh sqlite store):
   its training env steps over its wall time, against the steady-state figure of
   the same run (2. on all cores); then where its seconds go (a timing callback,
   benchmarks/step_timing.py): before the loop, its steps by the number of runs
   still playing (the uneven tail), its end, after it; this one with
   ``runner.shards=1`` (the timing callback needs the runner that steps). Then the
   command as typed: the preset's ``runner.shards=null`` gives 2 shard processes of
   10 runs, each training its own from start to end (rl_lab/shards.py), against the
   steady state of 2 processes x 10 runs.
5. Greedy evaluation: the 20 agents that command saved, 100 episodes per run played
   side by side (what rl-lab does) against one after another, the same episodes.

    python benchmarks/bench_dqn.py [--steps 20000] [--threads 1,2] [--backprop auto,autograd]
                                   [--command-episodes 300]

``--backprop`` times ``agent.backprop=auto`` (the preset's ReLU MLP on the
hand-written batched forward/backward, rl_lab/batched/stacked.py ReluMLPStack)
and ``agent.backprop=autograd`` (the generic torch.func path every other
network takes) in the same call.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from bench_common import command, machine  # benchmarks/

HERE = Path(__file__).resolve().parent


def ours(steps: int, threads: int, runs: int | None = None, seed: int = 0, flops: bool = True,
         backprop: str = "auto", compile: bool = False) -> dict:
    import torch

    torch.set_num_threads(threads)
    peak = matmul_peak() if flops else None  # before the helpers: they leave this process one thread
    import rl_lab  # noqa: F401
    from rl_lab.config import register_configs, to_object
    from rl_lab.experiment import build
    from rl_lab.runner import Runner

    from hydra import compose, initialize_config_module

    register_configs()
    with initialize_config_module("rl_lab.conf", version_base="1.3"):
        extra = [f"runner.runs={runs}", f"runner.seed={seed}"] if runs else []
        cfg = to_object(compose("config", overrides=["experiment=cartpole_dqn_article", f"agent.backprop={backprop}",
                                                     f"agent.compile={str(compile).lower()}", *extra]))
    built = build(cfg)
    agent = built.agent
    # a step budget: every run takes `steps` transitions (agent.compile's fused step included, which
    # does not go through agent.learn)
    runner = Runner(env=built.env, agent=agent, schedule=built.schedule, episodes=None, steps=steps,
                    seeds=built.seeds, env_seeds=built.env_seeds)
    start = time.perf_counter()
    runner.run()
    wall = time.perf_counter() - start
    total = int(agent.env_steps_R.sum())
    episodes = int(agent.episodes_R.sum())
    update = update_flops(agent, peak) if flops else {}
    agent.close()
    return {"threads": threads, "workers": agent.workers, "runs": cfg.runner.runs, "steps": total, "seconds": wall,
            "path": "hand-written ReLU MLP" if agent.net.hand else "generic (torch.func vmap + grad)",
            "steps_per_s": total / wall, "episodes": episodes, **update}


def matmul_peak() -> float:
    """fp32 GFLOP/s of a large matmul at the current torch thread count."""
    import torch

    a = torch.randn(2048, 2048)
    a @ a
    t = time.perf_counter()
    for _ in range(5):
        a @ a
    return 5 * 2 * 2048**3 / (time.perf_counter() - t) / 1e9


def update_flops(agent, peak: float, calls: int = 200) -> dict:
    """learn() alone on a full buffer: time per call, GFLOP/s, and the matmul peak."""
    import numpy as np
    import torch

    from rl_lab.agents.base import Transitions

    R, O = agent.num_runs, agent.n_obs
    rng = np.random.default_rng(0)
    rows = [Transitions(rng.normal(size=(R, O)).astype(np.float32), rng.integers(2, size=R), np.ones(R),
                        rng.normal(size=(R, O)).astype(np.float32), rng.random(R) < 0.05, np.zeros(R, bool),
                        np.ones(R, bool)) for _ in range(calls)]
    learn = type(agent).learn
    for b in rows[:20]:
        learn(agent, b)
    start = time.perf_counter()
    for b in rows:
        learn(agent, b)
    per_call = (time.perf_counter() - start) / calls
    # multiply-adds per sample of one forward: sum over the Linear layers of in x out
    layers = [m for m in agent.net.module.modules() if isinstance(m, torch.nn.Linear)]
    macs = sum(m.in_features * m.out_features for m in layers)
    macs_no_first = macs - layers[0].in_features * layers[0].out_features
    B = agent.cfg.batch_size
    # online forward + target forward (+ online forward on s' for Double) + backward (dW everywhere, dX past layer 1)
    fwd = 2 * B * macs * (3 if agent.cfg.double else 2)
    flops = R * (fwd + 2 * B * macs + 2 * B * macs_no_first)
    # the tail of an experiment: a quarter of the runs still playing, the others done (masked);
    # learn() computes only the live runs, against the whole stack as it did before
    out = {"update_ms": per_call * 1e3, "update_gflops": flops / per_call / 1e9, "matmul_peak_gflops": peak,
           "update_mflop": flops / 1e6}
    if agent.workers > 1:  # the switch below reaches this process only, not a helper
        return out
    import rl_lab.agents.dqn as dqn_module

    live = np.zeros(R, bool)
    live[: max(1, R // 4)] = True
    tail = [dataclasses.replace(b, mask_R=live) for b in rows]
    tail_ms = {}
    for name, num in (("compact", dqn_module.COMPACT_NUM), ("full", 0)):
        saved, dqn_module.COMPACT_NUM = dqn_module.COMPACT_NUM, num
        try:
            start = time.perf_counter()
            for b in tail:
                learn(agent, b)
            tail_ms[name] = (time.perf_counter() - start) / calls * 1e3
        finally:
            dqn_module.COMPACT_NUM = saved
    return {**out, "tail_live": int(live.sum()), "tail_ms_compact": tail_ms["compact"], "tail_ms_full": tail_ms["full"]}


def reference(steps: int, procs: int = 2) -> dict:
    cmd = [sys.executable, str(HERE / "reference_dqn_loop.py"), "--steps", str(steps), "--threads", "1"]
    start = time.perf_counter()
    ps = [subprocess.Popen([*cmd, "--seed", str(i)], stdout=subprocess.PIPE, text=True) for i in range(procs)]
    outs = [json.loads(p.communicate()[0].strip().splitlines()[-1]) for p in ps]
    wall = time.perf_counter() - start
    return {"procs": outs, "steps_per_s": sum(o["steps_per_s"] for o in outs), "wall": wall}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=20_000, help="env steps per run")
    ap.add_argument("--threads", default="1,2", help="torch thread counts for rl-lab")
    ap.add_argument("--backprop", default="auto,autograd",
                    help="agent.backprop values to time: auto (the hand-written ReLU MLP path the preset gets), "
                         "autograd (the generic torch.func path any network gets)")
    ap.add_argument("--command-episodes", type=int, default=300,
                    help="runner.episodes of the whole-command figure (0: skip it and the evaluation figure)")
    ap.add_argument("--part", choices=("all", "ours", "eval"), default="all", help=argparse.SUPPRESS)
    ap.add_argument("--source", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--runs", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--seed", type=int, default=0, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.part == "ours":
        print(json.dumps(ours(args.steps, int(args.threads), args.runs, args.seed, flops=args.runs is None,
                              backprop=args.backprop)))
        return
    if args.part == "eval":
        print(json.dumps(evaluation(Path(args.source))))
        return
    print(f"== DQN throughput ({machine()})", flush=True)
    print(f"   {command()}", flush=True)
    print(f"reference: the article's loop, 2 processes x 1 thread at once, {args.steps} env steps each ...", flush=True)
    ref = reference(args.steps)
    for o in ref["procs"]:
        print(f"  process: {o['steps']} steps in {o['seconds']:.1f} s = {o['steps_per_s']:.0f} steps/s")
    print(f"  combined: {ref['steps_per_s']:.0f} env steps/s")
    steady = {}
    for backprop in args.backprop.split(","):
        for threads in [int(t) for t in args.threads.split(",")]:
            steady[backprop, threads] = ours_line(args.steps, threads, backprop, ref)
    sharded = split(args.steps, ref)
    if args.command_episodes > 0:
        cores = max(t for _, t in steady)
        command_line(args.command_episodes, steady.get(("auto", cores)), cores)
        sharded_command(args.command_episodes, sharded)


def command_line(episodes: int, steady: dict | None, cores: int) -> None:
    """The whole command (see the module docstring, 4. and 5.), printed."""
    import re
    import tempfile

    exe = Path(sys.executable).with_name("rl-lab")
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        timing = Path(tmp) / "timing.json"
        # one process (the timing callback needs the runner that steps): the update shared by agent.workers
        cmd = [str(exe), "experiment=cartpole_dqn_article", f"runner.episodes={episodes}", "runner.shards=1",
               f"tracking.uri=sqlite:///{tmp}/mlflow.db", f"hydra.run.dir={out}",
               f"runner.callbacks=[{{_target_: step_timing.StepTiming, path: '{timing}'}}]"]
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(HERE), os.environ.get("PYTHONPATH")]))}
        start = time.monotonic()  # the clock the timing callback reads (the same in every process)
        proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
        wall = time.monotonic() - start
        if proc.returncode != 0:
            sys.exit(proc.stderr[-3000:])
        found = re.search(r"wall time ([\d.]+) s, (\d+) env steps", proc.stdout)
        loop_s, steps = float(found.group(1)), int(found.group(2))
        rate = steps / wall
        against = ""
        if steady is not None:
            against = (f" = {100 * rate / steady['steps_per_s']:.0f}% of the steady state above "
                       f"({steady['steps_per_s']:.0f}/s on {cores} core(s); target >= 80%)")
        print(f"the whole command `rl-lab experiment=cartpole_dqn_article runner.episodes={episodes} runner.shards=1`: "
              f"{steps} env steps in {wall:.1f} s (training loop {loop_s:.1f} s) = {rate:.0f} env steps/s{against}")
        where_the_time_goes(json.loads(timing.read_text()), start, wall)
        ev = subprocess.run([sys.executable, __file__, "--part", "eval", "--source", str(out)], capture_output=True,
                            text=True)
        if ev.returncode != 0:
            sys.exit(ev.stderr[-3000:])
        e = json.loads(ev.stdout.strip().splitlines()[-1])
        print(f"  greedy evaluation of its {e['runs']} saved agents, {e['episodes']} episodes each: side by side "
              f"{e['side_by_side_s']:.1f} s ({e['side_by_side_steps']} steps), one after another "
              f"{e['in_a_row_s']:.1f} s ({e['in_a_row_steps']} steps): {e['in_a_row_s'] / e['side_by_side_s']:.1f}x, "
              f"the same returns: {e['equal']} (mean {e['mean']:.2f})")


def sharded_command(episodes: int, steady_rate: float) -> None:
    """The whole command as a user types it: the preset's ``runner.shards=null`` gives a lone
    job on 2 cores 2 shard processes of 10 runs. Printed against the steady state of 2
    processes x 10 runs above."""
    import re
    import tempfile

    exe = Path(sys.executable).with_name("rl-lab")
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [str(exe), "experiment=cartpole_dqn_article", f"runner.episodes={episodes}",
               f"tracking.uri=sqlite:///{tmp}/mlflow.db", f"hydra.run.dir={Path(tmp) / 'run'}"]
        start = time.monotonic()
        proc = subprocess.run(cmd, capture_output=True, text=True)
        wall = time.monotonic() - start
        if proc.returncode != 0:
            sys.exit(proc.stderr[-3000:])
        found = re.search(r"wall time ([\d.]+) s, (\d+) env steps", proc.stdout)
        loop_s, steps = float(found.group(1)), int(found.group(2))
        shards = re.search(r"runner\.shards=(\d+)", proc.stdout + proc.stderr)
        print(f"the whole command `rl-lab experiment=cartpole_dqn_article runner.episodes={episodes}` "
              f"(runner.shards={shards.group(1) if shards else 1}): "
              f"{steps} env steps in {wall:.1f} s (training loop {loop_s:.1f} s) = {steps / wall:.0f} env steps/s "
              f"= {100 * steps / wall / steady_rate:.0f}% of the 2 x 10-run steady state above ({steady_rate:.0f}/s)")


def where_the_time_goes(record: dict, start: float, wall: float) -> None:
    """The whole command's seconds: before the loop, the loop's steps by runs still playing
    (the uneven tail), the loop's end (the last periodic checks, the MLflow flush), after
    it; and what the steps would take at their full-width rate."""
    from step_timing import live_runs_table

    rows, runs = live_runs_table(record), record["runs"]
    before, steps, ending = record["start"] - start, record["last_step"] - record["start"], record["end"] - record["last_step"]
    print(f"  where its {wall:.1f} s go: {before:.1f} s before the training loop (imports, store, build), {steps:.1f} s "
          f"in its steps, {ending:.1f} s ending it (the last periodic checks, the MLflow flush), "
          f"{wall - (record['end'] - start):.1f} s after it (final evaluations, report)")
    for r in rows:
        print(f"    {r['live']:>5} of {runs} runs playing: {r['steps']:6d} vector steps, {r['seconds']:6.1f} s, "
              f"{r['ms_per_step']:.2f} ms per step, {r['env_steps_per_s']:6.0f} env steps/s")
    full = rows[0]
    if full["live"] == str(runs):
        ideal = sum(r["env_steps"] for r in rows) / full["env_steps_per_s"]
        print(f"    the loop's env steps at the rate of its {runs}-run steps throughout: {ideal:.1f} s")


def evaluation(source: Path, episodes: int = 100) -> dict:
    """The saved agents of ``source``: greedy episodes side by side and one after another."""
    import numpy as np
    import torch

    from rl_lab.evaluate import training_config
    from rl_lab.experiment import build, make_env
    from rl_lab.runner import Evaluation, Runner, evaluate
    from rl_lab.saving import load_agents
    from rl_lab.seeding import eval_seeds

    torch.set_num_threads(1)
    cfg = training_config(source / "config.yaml")
    cfg.agent.workers = 1
    built = build(cfg)
    paths = sorted((source / "agents").glob("run-*"), key=lambda p: int(p.stem.split("-")[1]))
    built.agent.load_state_dict(load_agents(paths, agent_name=cfg.agent.name))
    R, env_seeds = cfg.runner.runs, eval_seeds(built.seeds)
    start = time.perf_counter()
    wide = evaluate(built.agent, make_env(cfg.env, R), episodes=episodes, env_seeds=env_seeds, seeds=built.seeds)
    wide_s = time.perf_counter() - start
    start = time.perf_counter()
    row = Runner(env=make_env(cfg.env, R), agent=built.agent, schedule=None, episodes=episodes, seeds=built.seeds,
                 env_seeds=env_seeds, acting=Evaluation(built.agent, runs=R)).run()
    row_s = time.perf_counter() - start
    return {"runs": R, "episodes": episodes, "side_by_side_s": wide_s, "side_by_side_steps": wide.vector_steps,
            "in_a_row_s": row_s, "in_a_row_steps": row.vector_steps, "mean": float(wide.returns_RE.mean()),
            "equal": bool(np.array_equal(wide.returns_RE, row.returns_RE)
                          and np.array_equal(wide.lengths_RE, row.lengths_RE))}


def ours_line(steps: int, threads: int, backprop: str, ref: dict) -> dict:
    """One fresh process of :func:`ours`, printed against the reference."""
    proc = subprocess.run([sys.executable, __file__, "--part", "ours", "--steps", str(steps),
                           "--threads", str(threads), "--backprop", backprop], capture_output=True, text=True)
    if proc.returncode != 0:
        sys.exit(proc.stderr[-3000:])
    r = json.loads(proc.stdout.strip().splitlines()[-1])
    procs = "1 process" if r["workers"] == 1 else f"{r['workers']} processes sharing the update (agent.workers)"
    print(f"rl-lab experiment=cartpole_dqn_article agent.backprop={backprop} ({r['path']}), {r['runs']} runs, "
          f"{threads} core(s), {procs}: "
          f"{r['steps']} env steps in {r['seconds']:.1f} s = {r['steps_per_s']:.0f} env steps/s "
          f"-> {r['steps_per_s'] / ref['steps_per_s']:.1f}x the reference (target >= 12x: 20k/s where the issue measured it)")
    print(f"  update step (learn, all runs): {r['update_ms']:.2f} ms for {r['update_mflop']:.0f} MFLOP = "
          f"{r['update_gflops']:.0f} GFLOP/s; fp32 matmul peak measured on {threads} core(s): "
          f"{r['matmul_peak_gflops']:.0f} GFLOP/s ({100 * r['update_gflops'] / r['matmul_peak_gflops']:.0f}%)")
    if "tail_live" in r:
        print(f"  tail, {r['tail_live']} of {r['runs']} runs still playing: learn() {r['tail_ms_compact']:.2f} ms "
              f"computing the live runs only, {r['tail_ms_full']:.2f} ms computing the whole stack "
              f"({r['tail_ms_full'] / r['tail_ms_compact']:.1f}x)")
    return r


def split(steps: int, ref: dict) -> float:
    """The same 20 runs as two 10-run processes at once, one per core: what ``runner.shards=2``
    does (rl_lab/shards.py), and what ``rl-lab -m experiment=cartpole_dqn_article runner.runs=10
    runner.seed=0,10 hydra/launcher=joblib`` does as two experiments. Run k's streams come
    from seed + k, so the two hold exactly runs 0-19 of the single experiment (tested).
    Returns the combined rate."""
    cmd = [sys.executable, __file__, "--part", "ours", "--steps", str(steps), "--threads", "1", "--runs", "10",
           "--backprop", "auto"]
    ps = [subprocess.Popen([*cmd, "--seed", str(seed)], stdout=subprocess.PIPE, text=True) for seed in (0, 10)]
    outs = [json.loads(p.communicate()[0].strip().splitlines()[-1]) for p in ps]
    rate = sum(o["steps_per_s"] for o in outs)
    print(f"rl-lab, the same 20 runs as 2 processes x 10 runs at once (1 thread each; runner.shards=2): "
          + " + ".join(f"{o['steps_per_s']:.0f}" for o in outs)
          + f" = {rate:.0f} env steps/s -> {rate / ref['steps_per_s']:.1f}x the reference (target >= 12x)")
    return rate


if __name__ == "__main__":
    main()
