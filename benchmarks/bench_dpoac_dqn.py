"""DPOAC: DQN and PPO against the paper's tabular Q, printed, never asserted by the tests.

The figure: the fraction of fresh starts a greedy agent (epsilon = 0) keeps
balanced for the whole 500-step episode, per run, averaged over runs. It is
measured for

* the DQN preset ``experiment=dpoac_dqn``: its best agents (``agents/``, chosen
  by periodic greedy evaluation during training) and its final agents
  (``agents_final/``);
* the PPO preset ``experiment=dpoac_ppo``: its final agents (``agents/``, no
  checkpoint picking);
* the reference, measured in the same invocation: the DPOAC paper's tabular Q
  set-up, ``experiment=dpoac_qtable_paper`` (55 of 500 steps on
  average after 8000 episodes, no start balanced).

All agents face the same starts: ``--starts`` episodes per run from env seeds
drawn here, none of them a training or in-training evaluation seed. The steps
balanced (mean episode length) are printed beside the rate.

Training the three presets takes about 45 minutes on 2 cores; ``--dqn DIR`` /
``--ppo DIR`` / ``--reference DIR`` evaluate existing output directories of
those presets instead of training them again.

    python benchmarks/bench_dpoac_dqn.py [--dqn DIR] [--ppo DIR] [--reference DIR] [--starts 100]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench_common import command, machine  # benchmarks/

# the starts' own SeedSequence: 32-bit env seeds unrelated to the runs' (training, periodic
# and final evaluation seeds are children of the run seeds), so a collision is a ~1e-8 event
BENCH_SEED = 20_261_213


def train(preset: str, out: Path) -> float:
    """Run the preset through the CLI (as a user would), MLflow off; returns the wall time."""
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "rl_lab.cli", f"experiment={preset}", "tracking.enabled=false",
                    "runner.progress=log", f"hydra.run.dir={out}"], check=True)
    return time.perf_counter() - start


def balanced(directory: Path, agents: str, starts: int) -> tuple[np.ndarray, np.ndarray, int]:
    """Per run: fraction of ``starts`` greedy episodes lasting the time limit, and mean length."""
    from rl_lab.evaluate import _agent_files, training_config
    from rl_lab.experiment import build
    from rl_lab.saving import load_agents

    cfg = training_config(directory / "config.yaml")
    built = build(cfg)
    built.agent.load_state_dict(load_agents(_agent_files(directory / agents), agent_name=cfg.agent.name))
    return greedy_balanced(cfg, built, starts)


def greedy_balanced(cfg, built, starts: int) -> tuple[np.ndarray, np.ndarray, int]:
    """``built.agent`` greedy on the benchmark's starts: per run, the fraction lasting the time
    limit and the mean length."""
    from rl_lab.experiment import make_env
    from rl_lab.runner import evaluate

    R = cfg.runner.runs
    env_seeds = [int(s) for s in np.random.SeedSequence(BENCH_SEED).generate_state(R)]
    res = evaluate(built.agent, make_env(cfg.env, R), episodes=starts, env_seeds=env_seeds, seeds=built.seeds)
    limit = cfg.env.max_steps
    return (res.lengths_RE >= limit).mean(axis=1), res.lengths_RE.mean(axis=1), limit


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dqn", type=Path, help="an output dir of experiment=dpoac_dqn (else trained now)")
    parser.add_argument("--ppo", type=Path, help="an output dir of experiment=dpoac_ppo (else trained now)")
    parser.add_argument("--reference", type=Path, help="an output dir of experiment=dpoac_qtable_paper (else trained now)")
    parser.add_argument("--starts", type=int, default=100, help="fresh starts per run (default 100)")
    args = parser.parse_args()
    print(f"== DPOAC, greedy balance of trained agents ({machine()})", flush=True)
    print(f"   {command()}", flush=True)
    tmp = Path(tempfile.mkdtemp(prefix="bench_dpoac_dqn-"))
    times = {}
    if args.reference is None:
        args.reference = tmp / "qtable"
        times["reference"] = train("dpoac_qtable_paper", args.reference)
    if args.dqn is None:
        args.dqn = tmp / "dqn"
        times["dqn"] = train("dpoac_dqn", args.dqn)
    if args.ppo is None:
        args.ppo = tmp / "ppo"
        times["ppo"] = train("dpoac_ppo", args.ppo)

    rows = [("tabular Q, the paper's set-up (reference)", args.reference, "agents"),
            ("DQN best agents (periodic evaluation)", args.dqn, "agents"),
            ("DQN final agents", args.dqn, "agents_final"),
            ("PPO final agents", args.ppo, "agents")]
    print(f"\nDPOAC, greedy, {args.starts} fresh starts per run:")
    print(f"{'agents':<44} {'runs':>4} {'balanced (mean)':>16} {'worst run':>10} {'steps (mean)':>13}")
    rates = {}
    for label, directory, which in rows:
        rate_R, length_R, limit = balanced(directory, which, args.starts)
        rates[label] = rate_R.mean()
        print(f"{label:<44} {rate_R.size:>4} {rate_R.mean():>16.1%} {rate_R.min():>10.1%} {length_R.mean():>9.1f}/{limit}")
    for name, seconds in times.items():
        print(f"trained {name} in {seconds / 60:.1f} min")
    best, ppo = rates["DQN best agents (periodic evaluation)"], rates["PPO final agents"]
    print(f"DQN best agents balance {best:.1%} of starts (target 80%, aim 95%), its final agents "
          f"{rates['DQN final agents']:.1%}; PPO's final agents {ppo:.1%} (target 95%); "
          f"reference {rates[rows[0][0]]:.1%}")
    return 0 if best >= 0.80 and ppo >= 0.95 else 1


if __name__ == "__main__":
    sys.exit(main())
