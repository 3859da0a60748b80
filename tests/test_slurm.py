"""A sweep on a real one-node SLURM cluster (hydra/launcher=submitit_slurm), one job requeued
mid-run with ``scontrol requeue`` as a preemption does: it resumes from its checkpoint into
the same MLflow runs, and its results equal an uninterrupted run's.

Needs Debian's SLURM and munge (apt-get install -y slurm-wlm munge) and root: without them
the test fails and says so (tests/slurm.py), it does not skip."""

from __future__ import annotations

import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.slurm import SlurmCluster
from tests.test_sweeps import assert_complete, parents_and_children

pytestmark = pytest.mark.e2e

RUNS, EPISODES = 4, 900  # tabular Q on CartPole: ~35 s of training on one free core, most of it late
EXPERIMENT = ["experiment=cartpole_tabular", f"runner.runs={RUNS}", f"runner.episodes={EPISODES}",
              "runner.checkpoint_every=50", "runner.log_every=30", "runner.eval_episodes=0", "runner.progress=none"]
CHILD_METRICS = ("episode_return", "episode_length", "epsilon", "episode_env_steps")
RL_LAB = str(Path(sys.executable).with_name("rl-lab"))


def wait_for(what: str, ready, timeout: float, sweep: subprocess.Popen, log: Path, poll: float = 0.5):
    deadline = time.time() + timeout
    while True:
        value = ready()
        if value:
            return value
        if sweep.poll() is not None:
            raise AssertionError(f"the sweep exited {sweep.returncode} while waiting for {what}:\n"
                                 f"{log.read_text(errors='replace')[-4000:]}")
        if time.time() > deadline:
            raise AssertionError(f"no {what} after {timeout:.0f} s:\n{log.read_text(errors='replace')[-4000:]}")
        time.sleep(poll)


def test_a_requeued_slurm_job_resumes_from_its_checkpoint(tmp_path):
    t0 = time.perf_counter()
    with SlurmCluster(tmp_path / "slurm") as cluster:
        print(f"\nSLURM cluster up in {time.perf_counter() - t0:.1f} s")
        work, sweep_dir = tmp_path / "work", tmp_path / "work" / "multirun"
        work.mkdir()
        uri = f"sqlite:///{work / 'mlflow.db'}"
        log = work / "sweep.log"
        cmd = [RL_LAB, "-m", "hydra/launcher=submitit_slurm", "hydra.launcher.partition=debug",
               "hydra.launcher.cpus_per_task=1", "hydra.launcher.timeout_min=10", f"hydra.sweep.dir={sweep_dir}",
               f"tracking.uri={uri}", *EXPERIMENT, "runner.seed=0,1"]
        with open(log, "w") as out:
            sweep = subprocess.Popen(cmd, cwd=work, env={**cluster.env, "HYDRA_FULL_ERROR": "1"}, stdout=out,
                                     stderr=subprocess.STDOUT)
        reference = None
        try:
            def two_jobs():
                jobs = cluster.jobs()
                return jobs if len(jobs) == 2 else None

            ids = wait_for("two SLURM jobs", two_jobs, 120, sweep, log)
            # one array task per hydra job: hydra job n is <array id>_n
            job0, job1 = (next(i for i, _ in ids if i.endswith(f"_{n}")) for n in (0, 1))
            # the runs write checkpoint.pt in the job's output dir, every 50 episodes
            ckpt = sweep_dir / "0" / "checkpoint.pt"
            wait_for(f"{ckpt}", ckpt.exists, 120, sweep, log, poll=0.2)
            time.sleep(3)
            requeued_at = time.perf_counter()
            cluster.scontrol("requeue", job0)
            print(f"scontrol requeue {job0} at {requeued_at - t0:.1f} s")
            # the same config, uninterrupted, in its own dir and store (while job 0 waits to start again)
            (tmp_path / "ref").mkdir()
            reference = subprocess.Popen([RL_LAB, *EXPERIMENT, "runner.seed=0",
                                          f"tracking.uri=sqlite:///{tmp_path / 'ref' / 'mlflow.db'}"],
                                         cwd=tmp_path / "ref", stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                         text=True)
            rc = sweep.wait(timeout=300)
            ref_out, _ = reference.communicate(timeout=300)
        finally:
            for proc in (sweep, reference):
                if proc is not None and proc.poll() is None:
                    proc.kill()
        sweep_s = time.perf_counter() - t0
        text = log.read_text(errors="replace")
        assert rc == 0, text[-4000:]
        assert reference.returncode == 0, ref_out[-4000:]
        print(f"sweep done at {sweep_s:.1f} s")
        # the launcher returns once each job's result pickle is there; the job processes exit just after
        deadline = time.time() + 60
        while cluster.jobs() and time.time() < deadline:
            time.sleep(0.5)
        assert not cluster.jobs()
        # slurm's own record (no sacct here: scontrol knows finished jobs for MinJobAge, 300 s)
        job = cluster.scontrol("show", "job", job0).stdout
        assert "JobState=COMPLETED" in job and "Restarts=1" in job and "ExitCode=0:0" in job, job

    # job 0 ran twice: the requeue's SIGTERM stopped it after a checkpoint, then it resumed from it;
    # slurm opens the logs of a restarted job for appending, so both starts are in them
    stem = sweep_dir / ".submitit" / job0 / f"{job0}_0_log"
    out, err = Path(f"{stem}.out").read_text(errors="replace"), Path(f"{stem}.err").read_text(errors="replace")
    assert out.count("Starting with JobEnvironment") == 2, out[-3000:]
    assert "CANCELLED AT" in err and "DUE TO JOB REQUEUE" in err, err[-3000:]
    assert "rl-lab: stopped by signal 15; checkpoint at" in err, err[-3000:]  # SIGTERM, seen by rl-lab
    assert "Exited with exit code 143" in err, err[-3000:]  # 128 + SIGTERM: it stopped by itself, no SIGKILL
    assert "Killed" not in err, err[-3000:]
    job_log = (sweep_dir / "0" / "rl-lab.log").read_text()  # hydra's job log, appended to by both starts
    resumed = re.findall(r"resuming (\S+) from its checkpoint at episode (\d+) of the slowest run", job_log)
    assert len(resumed) == 1, job_log[-3000:]
    assert resumed[0][0] == str(sweep_dir / "0") and 0 < int(resumed[0][1]) < EPISODES
    print(f"job {job0} resumed at episode {resumed[0][1]} of {EPISODES}")
    assert "resuming" not in (sweep_dir / "1" / "rl-lab.log").read_text()
    other = (sweep_dir / ".submitit" / job1 / f"{job1}_0_log.out").read_text(errors="replace")
    assert other.count("Starting with JobEnvironment") == 1, other[-3000:]

    # MLflow: 2 parents with their children, all FINISHED, nothing more; every episode once
    client, parents, children = parents_and_children(uri)
    assert len(parents) == 2
    everything = client.search_runs([parents[0].info.experiment_id], max_results=1000)
    assert len(everything) == 2 * (1 + RUNS)
    assert_complete(client, parents, children, RUNS, EPISODES)
    for child in children:
        for name in CHILD_METRICS:
            steps = [m.step for m in client.get_metric_history(child.info.run_id, name)]
            assert sorted(steps) == list(range(EPISODES)), (child.info.run_id, name)
    for parent in parents:
        steps = [m.step for m in client.get_metric_history(parent.info.run_id, "return_mean")]
        assert sorted(steps) == list(range(EPISODES)), parent.info.run_id
    by_seed = {p.data.params["runner.seed"]: p for p in parents}
    assert by_seed["0"].data.tags["rl_lab.job_num"] == "0"

    # the requeued job's per-episode results equal the uninterrupted run's
    ref_curves = list((tmp_path / "ref" / "outputs" / "runs").rglob("curves.csv"))
    assert len(ref_curves) == 1
    assert (sweep_dir / "0" / "curves.csv").read_bytes() == ref_curves[0].read_bytes()
    print(f"test wall time {time.perf_counter() - t0:.1f} s")
