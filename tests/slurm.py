"""A throwaway one-node SLURM cluster for the end-to-end tests, from Debian's packages
(``apt-get install -y slurm-wlm munge``: slurmctld, slurmd, the client commands and munged).

    with SlurmCluster(tmp_path / "slurm") as cluster:
        subprocess.run(["sbatch", ...], env=cluster.env)   # SLURM_CONF points at its slurm.conf
        cluster.scontrol("requeue", "12_0")

Everything lives in ``root``: its own munge key and ``munged`` on its own socket (slurm.conf's
``AuthInfo=socket=...``, so the system's munged and /etc/munge are never used), slurm.conf,
the controller's state, pid files and logs; only the unix sockets (munged's, and those slurmd
makes in its spool dir) are in a short temporary folder, because a socket path is limited to
107 bytes and pytest's tmp paths under xdist come close. ``stop()`` removes that folder. The ports are free ones, so two
clusters on one machine do not clash. One node, the machine itself, with the CPUs and memory
``slurmd -C`` reports, in one partition ``debug``. No accounting (no slurmdbd, no database), so
``sacct`` answers "Slurm accounting storage is disabled".

Requeued jobs wait ``cred_expire + 1`` seconds before they may start again (slurm's default
is 121 s); the scheduler runs every 2 s instead of 60 s. Both only make the tests faster.

slurmd runs jobs as any user only as root, so the cluster needs root (here and in CI). What
cannot work is an AssertionError that says why and how to fix it: the tests fail, they never skip.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import tempfile
import time
import weakref
from pathlib import Path
from typing import Optional

from tests.servers import free_port

INSTALL = "apt-get install -y slurm-wlm munge"
DAEMONS = ("munged", "mungekey", "slurmctld", "slurmd")
CLIENTS = ("sbatch", "squeue", "scontrol", "sinfo", "scancel", "srun")


def find_binaries() -> dict[str, str]:
    """Absolute paths of the daemons and client commands (Debian puts the daemons in /usr/sbin)."""
    path = os.pathsep.join([os.environ.get("PATH", ""), "/usr/sbin", "/sbin", "/usr/bin"])
    found = {name: shutil.which(name, path=path) for name in DAEMONS + CLIENTS}
    missing = [name for name, where in found.items() if where is None]
    if missing:
        raise AssertionError(f"SLURM test cluster: {', '.join(missing)} not found; install them: {INSTALL}")
    return found  # type: ignore[return-value]


def _stop(proc: Optional[subprocess.Popen], timeout: float = 20) -> None:
    if proc is None or proc.poll() is not None:
        return
    proc.terminate()
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=10)


class SlurmCluster:
    """munged, slurmctld and slurmd for one node, all in ``root``; ``env`` is the environment
    for sbatch/squeue/scontrol/srun (and for anything that calls them, such as submitit)."""

    def __init__(self, root: Path, partition: str = "debug", cred_expire: int = 10, kill_wait: int = 30):
        self.root = Path(root).resolve()
        self.root.mkdir(parents=True, exist_ok=True)
        self.partition = partition
        self.cred_expire = cred_expire
        self.kill_wait = kill_wait
        self.bin = find_binaries()
        self.node = socket.gethostname().split(".")[0]
        self.conf = self.root / "slurm.conf"
        # unix sockets: in a short path (sun_path holds 107 bytes), removed by stop()
        self.sockets = Path(tempfile.mkdtemp(prefix="rl-lab-slurm-"))
        self._remove_sockets = weakref.finalize(self, shutil.rmtree, str(self.sockets), True)
        (self.root / "sockets").write_text(f"{self.sockets}\n")
        self.munge_socket = self.sockets / "munge" / "munge.socket"
        self.ctld_port: Optional[int] = None
        self.slurmd_port: Optional[int] = None
        self.procs: dict[str, subprocess.Popen] = {}

    # ------------------------------------------------------------------ environment and commands
    @property
    def env(self) -> dict[str, str]:
        """os.environ with SLURM_CONF set (and no SLURM_* job variables of an enclosing job)."""
        env = {k: v for k, v in os.environ.items() if not k.startswith(("SLURM_", "SBATCH_", "SRUN_", "SALLOC_"))}
        env["SLURM_CONF"] = str(self.conf)
        path = env.get("PATH", "")
        for d in {str(Path(p).parent) for p in self.bin.values()}:
            if d not in path.split(os.pathsep):
                path = f"{path}{os.pathsep}{d}" if path else d
        env["PATH"] = path
        return env

    def run(self, *cmd: str, check: bool = True, timeout: float = 30) -> subprocess.CompletedProcess:
        """A slurm client command (``sbatch``, ``squeue`` ...) against this cluster."""
        out = subprocess.run([self.bin.get(cmd[0], cmd[0]), *cmd[1:]], env=self.env, capture_output=True,
                             text=True, timeout=timeout)
        if check and out.returncode != 0:
            raise self._fail(f"{' '.join(cmd)} exited {out.returncode}:\n{out.stdout}{out.stderr}")
        return out

    def scontrol(self, *args: str, check: bool = True) -> subprocess.CompletedProcess:
        return self.run("scontrol", *args, check=check)

    def jobs(self) -> list[tuple[str, str]]:
        """(job id, state) of every job in the queue; array tasks as ``<array id>_<index>``."""
        out = self.run("squeue", "-h", "-r", "-o", "%i %T").stdout
        return [tuple(line.split()) for line in out.splitlines() if line.strip()]  # type: ignore[misc]

    def logs(self) -> str:
        text = []
        for name in ("munged.out", "munged.log", "slurmctld.out", "slurmctld.log", "slurmd.out", "slurmd.log"):
            path = self.root / "log" / name
            if path.exists():
                text.append(f"--- {path}\n{path.read_text(errors='replace')[-3000:]}")
        return "\n".join(text)

    def _fail(self, what: str) -> AssertionError:
        return AssertionError(f"SLURM test cluster ({self.root}): {what}\n{self.logs()}\n"
                              f"(needs root and Debian's packages: {INSTALL})")

    # ------------------------------------------------------------------ start
    def _start_munged(self) -> None:
        mdir = self.munge_socket.parent
        mdir.mkdir(mode=0o700, exist_ok=True)
        key = self.root / "munge.key"
        if not key.exists():
            out = subprocess.run([self.bin["mungekey"], "--create", "--keyfile", str(key)], capture_output=True, text=True)
            if out.returncode != 0:
                raise self._fail(f"mungekey failed: {out.stderr}")
        key.chmod(0o600)
        (self.root / "log").mkdir(exist_ok=True)
        log = self.root / "log" / "munged.log"
        # -F: in the foreground, so it is our child; -f: run although the pytest tmp dirs' modes
        # are not what munged wants for the socket's folder
        self.procs["munged"] = subprocess.Popen(
            [self.bin["munged"], "-F", "-f", f"--socket={self.munge_socket}", f"--key-file={key}",
             f"--pid-file={mdir / 'munged.pid'}", f"--seed-file={mdir / 'munged.seed'}", f"--log-file={log}"],
            stdout=open(self.root / "log" / "munged.out", "a"), stderr=subprocess.STDOUT, start_new_session=True)
        self._wait(lambda: self.munge_socket.exists(), "munged", 20, "munged did not create its socket")

    def _node_line(self) -> str:
        """slurmd -C's description of this machine (CPUs, sockets, cores, RealMemory) as our node."""
        out = subprocess.run([self.bin["slurmd"], "-C"], capture_output=True, text=True, timeout=30)
        words = out.stdout.splitlines()[0].split() if out.returncode == 0 and out.stdout else []
        keep = [w for w in words if w.split("=")[0] in ("CPUs", "Boards", "SocketsPerBoard", "CoresPerSocket",
                                                          "ThreadsPerCore", "RealMemory")]
        if not any(w.startswith("CPUs=") for w in keep):
            keep = [f"CPUs={os.cpu_count() or 1}"]
        return f"NodeName={self.node} NodeAddr=127.0.0.1 {' '.join(keep)} State=UNKNOWN"

    def _write_conf(self) -> None:
        r = self.root
        for d in ("state", "log"):
            (r / d).mkdir(exist_ok=True)
        (self.sockets / "spool").mkdir(exist_ok=True)
        self.conf.write_text(f"""\
# a one-node test cluster (tests/slurm.py); everything in {r}
ClusterName=rltest
SlurmctldHost={self.node}(127.0.0.1)
SlurmctldPort={self.ctld_port}
SlurmdPort={self.slurmd_port}
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket={self.munge_socket},cred_expire={self.cred_expire}
StateSaveLocation={r / 'state'}
SlurmdSpoolDir={self.sockets / 'spool'}
SlurmctldPidFile={r / 'slurmctld.pid'}
SlurmdPidFile={r / 'slurmd.pid'}
SlurmctldLogFile={r / 'log' / 'slurmctld.log'}
SlurmdLogFile={r / 'log' / 'slurmd.log'}
MailProg=/bin/true
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
MpiDefault=none
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
SchedulerType=sched/backfill
SchedulerParameters=sched_interval=2,bf_interval=2
AccountingStorageType=accounting_storage/none
JobAcctGatherType=jobacct_gather/none
JobCompType=jobcomp/none
JobRequeue=1
ReturnToService=2
KillWait={self.kill_wait}
SlurmctldTimeout=30
SlurmdTimeout=30
{self._node_line()}
PartitionName={self.partition} Nodes={self.node} Default=YES MaxTime=INFINITE State=UP
""")

    def _daemon(self, name: str) -> subprocess.Popen:
        out = open(self.root / "log" / f"{name}.out", "a")
        # -D: in the foreground, our child; it logs to the file slurm.conf names
        return subprocess.Popen([self.bin[name], "-D", "-f", str(self.conf)], env=self.env, stdout=out,
                                stderr=subprocess.STDOUT, start_new_session=True)

    def _wait(self, ready, name: str, timeout: float, what: str) -> None:
        deadline = time.time() + timeout
        while not ready():
            proc = self.procs.get(name)
            if proc is not None and proc.poll() is not None:
                raise self._fail(f"{name} exited {proc.returncode}: {what}")
            if time.time() > deadline:
                raise self._fail(f"{what} after {timeout:.0f} s")
            time.sleep(0.3)

    def _ping(self) -> bool:
        out = self.run("scontrol", "ping", check=False, timeout=10)
        return out.returncode == 0 and "UP" in out.stdout

    def _idle(self) -> bool:
        out = self.run("sinfo", "-h", "-n", self.node, "-o", "%T", check=False, timeout=10)
        return out.returncode == 0 and out.stdout.strip() == "idle"

    def start(self) -> "SlurmCluster":
        if os.geteuid() != 0:
            raise self._fail("slurmd must run as root to start jobs; run the tests as root")
        try:
            self._start_munged()
            for attempt in range(3):  # a free port may be taken by someone else before a daemon binds it
                self.ctld_port, self.slurmd_port = free_port(), free_port()
                self._write_conf()
                try:
                    self.procs["slurmctld"] = self._daemon("slurmctld")
                    self._wait(self._ping, "slurmctld", 30, "slurmctld does not answer scontrol ping")
                    self.procs["slurmd"] = self._daemon("slurmd")
                    self._wait(self._idle, "slurmd", 60, f"node {self.node} is not idle in sinfo")
                    break
                except AssertionError:
                    if attempt == 2:
                        raise
                    for name in ("slurmd", "slurmctld"):
                        _stop(self.procs.pop(name, None))
        except BaseException:
            self.stop()
            raise
        return self

    # ------------------------------------------------------------------ stop
    def _ours(self) -> list[int]:
        """Processes this cluster started that outlive slurmd: slurmstepd and the job's own processes
        carry our SLURM_CONF (slurmstepd from slurmd's environment, job tasks from sbatch's)."""
        mark = f"SLURM_CONF={self.conf}".encode()
        pids = []
        for entry in Path("/proc").iterdir():
            if not entry.name.isdigit() or int(entry.name) == os.getpid():
                continue
            try:
                if mark in (entry / "environ").read_bytes().split(b"\0"):
                    pids.append(int(entry.name))
            except OSError:
                continue
        return pids

    def stop(self) -> None:
        """Cancel every job, stop the daemons, and kill whatever process of ours is left."""
        if "slurmctld" in self.procs and self.procs["slurmctld"].poll() is None:
            self.run("scancel", "--full", "--user=root", check=False)
            deadline = time.time() + 15
            while time.time() < deadline and self.run("squeue", "-h", check=False).stdout.strip():
                time.sleep(0.5)
        for name in ("slurmd", "slurmctld", "munged"):
            _stop(self.procs.pop(name, None))
        for pid in self._ours():
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        self._remove_sockets()

    def __enter__(self) -> "SlurmCluster":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
