"""How fast a bad ``tracking.uri`` is refused, and with what line.

    python benchmarks/bench_bad_uris.py

For each case it times the start-up check alone (``rl_lab.mlflow_store.check_uri``, in this
process) and the whole ``rl-lab`` command (imports included) until it exits, and prints a
table: the case, both times, and the one line the command printed. The services the cases
need run for real on loopback: a PostgreSQL cluster (Debian's ``postgresql``), an
``mlflow server`` restricted by ``--allowed-hosts``, one with MLflow's basic-auth app.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import pandas as pd  # noqa: E402

from bench_common import command, machine  # noqa: E402  (benchmarks/)
from rl_lab.config import ConfigError  # noqa: E402
from rl_lab.mlflow_store import check_uri  # noqa: E402
from tests.conftest import rl_lab_cli  # noqa: E402
from tests.postgres import PostgresCluster  # noqa: E402
from tests.servers import MlflowServer, free_port  # noqa: E402


def time_case(name: str, uri: str, cwd: Path) -> dict:
    start = time.perf_counter()
    try:
        check_uri(uri)
        refused = False
    except ConfigError:
        refused = True
    check_s = time.perf_counter() - start
    start = time.perf_counter()
    proc = rl_lab_cli("runner.runs=1", "runner.episodes=2", f"tracking.uri={uri}", cwd=cwd, timeout=300)
    command_s = time.perf_counter() - start
    lines = proc.stderr.strip().splitlines()
    return {"case": name, "refused": refused and proc.returncode != 0, "check_s": round(check_s, 2),
            "command_s": round(command_s, 1), "lines": len(lines), "message": lines[-1] if lines else ""}


def main() -> None:
    print(f"== a bad tracking.uri, refused at start-up ({machine()})", flush=True)
    print(f"   {command()}", flush=True)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        dead = free_port()
        rows.append(time_case("no server on the port", f"http://127.0.0.1:{dead}", root))
        # another web service on the port (this sandbox answers every outbound address itself, so a host
        # that does not answer at all, the 5 s connect timeout, cannot be shown here)
        web, web_port = subprocess.Popen([sys.executable, "-m", "http.server", "--bind", "127.0.0.1", str(dead + 1)],
                                         cwd=root, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL), dead + 1
        time.sleep(2)
        try:
            rows.append(time_case("a web server that is not MLflow", f"http://127.0.0.1:{web_port}", root))
        finally:
            web.terminate()
        rows.append(time_case("unknown scheme", "mlfow://127.0.0.1:5000", root))
        rows.append(time_case("missing database driver", "mysql://u:p@127.0.0.1:3306/db", root))
        rows.append(time_case("no PostgreSQL on the port", f"postgresql+psycopg://u:p@127.0.0.1:{dead}/db", root))
        with PostgresCluster(root / "pg") as pg:
            rows.append(time_case("PostgreSQL, wrong password", pg.uri_for(pg.dbname, password="WRONG"), root))
        with MlflowServer(root / "server", extra_args=("--allowed-hosts", "mlflow.lab:5000")) as server:
            rows.append(time_case("server refusing the host name", server.url, root))
        password = "rl-lab-Admin-pass-1234"
        with MlflowServer(root / "auth", extra_args=("--app-name", "basic-auth"),
                          env={"MLFLOW_AUTH_ADMIN_PASSWORD": password, "MLFLOW_FLASK_SERVER_SECRET_KEY": "bench"}) as server:
            os.environ.update(MLFLOW_TRACKING_USERNAME="admin", MLFLOW_TRACKING_PASSWORD="wrong")
            try:
                rows.append(time_case("server refusing the credentials (basic auth)", server.url, root))
            finally:
                del os.environ["MLFLOW_TRACKING_USERNAME"], os.environ["MLFLOW_TRACKING_PASSWORD"]
    table = pd.DataFrame(rows)
    with pd.option_context("display.max_colwidth", 200, "display.width", 250):
        print(table.to_string(index=False))
    print("\nall refused in one line:", bool(table["refused"].all() and (table["lines"] == 1).all()))


if __name__ == "__main__":
    main()
