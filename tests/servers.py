"""Real services the tracking tests start on loopback: ``mlflow server`` (killable and
restartable on the same port, for outage tests)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Optional


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until_healthy(url: str, proc: subprocess.Popen, timeout: float, log: Path) -> None:
    deadline = time.time() + timeout
    while True:
        try:
            with urllib.request.urlopen(f"{url}/health", timeout=2) as r:
                if r.status == 200:
                    return
        except urllib.error.HTTPError:  # it answers, if not to us (--allowed-hosts)
            return
        except OSError:
            pass
        if proc.poll() is not None or time.time() > deadline:
            why = "exited" if proc.poll() is not None else f"not healthy after {timeout:.0f} s"
            raise AssertionError(f"mlflow server {why}; its log ({log}):\n{log.read_text()[-3000:]}")
        time.sleep(0.3)


class MlflowServer:
    """``mlflow server`` on 127.0.0.1 over ``backend_uri``, artifacts proxied into ``root``.

    ``kill()`` is a SIGKILL of the whole process group (gunicorn/uvicorn workers included),
    as a crash or a lost machine would be; ``start()`` again serves the same store on the
    same port.
    """

    def __init__(self, root: Path, backend_uri: Optional[str] = None, port: Optional[int] = None, workers: int = 1,
                 extra_args: tuple[str, ...] = (), env: Optional[dict[str, str]] = None):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.backend_uri = backend_uri or f"sqlite:///{self.root / 'server.db'}"
        self.port = port or free_port()
        self.workers = workers
        self.extra_args = tuple(extra_args)
        self.env = dict(env or {})
        self.url = f"http://127.0.0.1:{self.port}"
        self.log = self.root / "server.log"
        self.proc: Optional[subprocess.Popen] = None

    def start(self, timeout: float = 120) -> "MlflowServer":
        exe = Path(sys.executable).with_name("mlflow")
        cmd = [str(exe), "server", "--backend-store-uri", self.backend_uri,
               "--artifacts-destination", str(self.root / "artifacts"), "--host", "127.0.0.1",
               "--port", str(self.port), "--workers", str(self.workers), *self.extra_args]
        # MLflow 3's job runner (background workers rl-lab never uses) costs ~20 s of start-up
        env = {**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false", **self.env}
        with open(self.log, "a") as out:
            self.proc = subprocess.Popen(cmd, cwd=self.root, stdout=out, stderr=subprocess.STDOUT,
                                         start_new_session=True, env=env)
        wait_until_healthy(self.url, self.proc, timeout, self.log)
        return self

    def kill(self) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait(timeout=30)
        # the port must be free again before a restart binds it
        deadline = time.time() + 30
        while time.time() < deadline:
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", self.port)) != 0:
                    return
            time.sleep(0.2)

    def stop(self) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        os.killpg(self.proc.pid, signal.SIGTERM)
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.kill()

    def __enter__(self) -> "MlflowServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
