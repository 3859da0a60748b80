"""A throwaway PostgreSQL cluster for the team-server tests, from Debian's ``postgresql``
binaries (``/usr/lib/postgresql/<version>/bin``): TCP on 127.0.0.1 only, no unix socket,
every connection authenticated by password (scram-sha-256), so wrong credentials are refused.

    with PostgresCluster(tmp_path) as pg:
        pg.uri   # postgresql+psycopg://rl_lab:<password>@127.0.0.1:<port>/rl_lab

initdb and postgres refuse to run as root; as root (here and in CI) they run as Debian's
``postgres`` system user, in a folder that user owns. What cannot work is an AssertionError
that says why and how to fix it: the tests fail, they never skip.
"""

from __future__ import annotations

import os
import re
import secrets
import shutil
import subprocess
import tempfile
import weakref
from pathlib import Path
from typing import Optional

from tests.servers import free_port

INSTALL = "install PostgreSQL's server binaries: apt-get install -y postgresql"
PG_USER = "postgres"  # the system user Debian's package creates


def find_bindir() -> Path:
    """The newest ``/usr/lib/postgresql/<version>/bin`` with initdb and pg_ctl (else those on PATH)."""
    def version(path: Path) -> tuple:
        return tuple(int(p) for p in re.findall(r"\d+", path.parent.name)) or (0,)

    found = [d for d in Path("/usr/lib/postgresql").glob("*/bin") if (d / "initdb").exists() and (d / "pg_ctl").exists()]
    if found:
        return max(found, key=version)
    initdb, pg_ctl = shutil.which("initdb"), shutil.which("pg_ctl")
    if initdb and pg_ctl and Path(initdb).parent == Path(pg_ctl).parent:
        return Path(initdb).parent
    raise AssertionError(f"PostgreSQL's initdb and pg_ctl were not found in /usr/lib/postgresql/*/bin nor on PATH; {INSTALL}")


class PostgresCluster:
    """A fresh cluster in ``root`` (or, as root when the ``postgres`` user cannot reach ``root``,
    in a temporary folder that user owns, removed by ``stop()``), with a user and a database
    that ``uri`` names. ``database(name)`` adds another database for the same user."""

    def __init__(self, root: Path, user: str = "rl_lab", database: str = "rl_lab"):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.user = user
        self.password = secrets.token_hex(12)
        self.dbname = database
        self.port: Optional[int] = None
        self.bindir = find_bindir()
        self.as_root = os.geteuid() == 0
        self.base: Optional[Path] = None  # the folder that holds the data dir and the log
        self._temp_base = False
        self._running = False
        self._created = False

    # paths and URIs

    @property
    def data(self) -> Path:
        return self.base / "data"

    @property
    def log(self) -> Path:
        return self.base / "postgres.log"

    def uri_for(self, database: str, password: Optional[str] = None, port: Optional[int] = None) -> str:
        return (f"postgresql+psycopg://{self.user}:{self.password if password is None else password}"
                f"@127.0.0.1:{self.port if port is None else port}/{database}")

    @property
    def uri(self) -> str:
        return self.uri_for(self.dbname)

    # running the server binaries

    def _run(self, *cmd: str, timeout: float = 120) -> subprocess.CompletedProcess:
        argv = [str(self.bindir / cmd[0]), *cmd[1:]]
        if self.as_root:
            argv = ["runuser", "-u", PG_USER, "--", *argv]
        # cwd: a folder the server's user may enter (initdb and pg_ctl look up the current directory)
        return subprocess.run(argv, cwd=self.base, capture_output=True, text=True, timeout=timeout,
                              env={**os.environ, "LC_ALL": "C.UTF-8"})

    def _fail(self, what: str, out: Optional[subprocess.CompletedProcess] = None) -> AssertionError:
        text = f"PostgreSQL test cluster: {what}"
        if out is not None:
            text += f"\n$ {' '.join(out.args)}\n{(out.stdout + out.stderr)[-3000:]}"
        if self.base is not None and self.log.exists():
            text += f"\nserver log ({self.log}):\n{self.log.read_text(errors='replace')[-3000:]}"
        return AssertionError(text + f"\nTo fix: {INSTALL} (a postgres system user, and initdb/pg_ctl in "
                                     "/usr/lib/postgresql/<version>/bin)")

    def _make_base(self) -> None:
        if not self.as_root:
            self.base = self.root
            return
        if shutil.which("runuser") is None:
            raise self._fail("running as root, and runuser (util-linux) is missing to run PostgreSQL as "
                             f"the {PG_USER} user")
        try:
            import pwd

            pw = pwd.getpwnam(PG_USER)
        except KeyError:
            raise self._fail(f"running as root, and there is no {PG_USER!r} system user to run initdb and "
                             "postgres as (Debian's postgresql package creates it)") from None
        os.chown(self.root, pw.pw_uid, pw.pw_gid)
        reach = subprocess.run(["runuser", "-u", PG_USER, "--", "test", "-w", str(self.root), "-a", "-x", str(self.root)])
        if reach.returncode == 0:
            self.base = self.root
        else:  # an ancestor of root is closed to others (pytest's /tmp/pytest-of-root is 0700)
            self.base = Path(tempfile.mkdtemp(prefix="rl-lab-pg-"))
            self._temp_base = True
            self._remove_temp = weakref.finalize(self, shutil.rmtree, str(self.base), True)
            os.chown(self.base, pw.pw_uid, pw.pw_gid)
            (self.root / "pg-cluster").write_text(f"{self.base}\n")

    def _init(self) -> None:
        pwfile = self.base / "superuser.pw"
        pwfile.write_text(self.password + "\n")
        if self.as_root:
            import pwd

            pw = pwd.getpwnam(PG_USER)
            os.chown(pwfile, pw.pw_uid, pw.pw_gid)
        out = self._run("initdb", "-D", str(self.data), "-U", "postgres", f"--pwfile={pwfile}",
                        "--auth=scram-sha-256", "-E", "UTF8", "--no-sync")
        pwfile.unlink()
        if out.returncode != 0:
            raise self._fail("initdb failed", out)
        # TCP on 127.0.0.1 only, no unix socket; throwaway data, so no durability
        with open(self.data / "postgresql.conf", "a") as conf:
            conf.write("\nlisten_addresses = '127.0.0.1'\nunix_socket_directories = ''\n"
                       "password_encryption = 'scram-sha-256'\nfsync = off\nsynchronous_commit = off\n"
                       "full_page_writes = off\nmax_connections = 200\n")
        # only password-authenticated TCP from loopback: wrong credentials are refused
        (self.data / "pg_hba.conf").write_text("host all all 127.0.0.1/32 scram-sha-256\n")

    def _pg_ctl_start(self) -> subprocess.CompletedProcess:
        return self._run("pg_ctl", "-D", str(self.data), "-l", str(self.log), "-w", "-t", "60",
                         "-o", f"-p {self.port}", "start", timeout=90)

    def start(self) -> "PostgresCluster":
        if self._running:
            return self
        try:
            self._start()
        except BaseException:
            self.close()
            raise
        return self

    def _start(self) -> None:
        if self.base is None:
            self._make_base()
            self._init()
        for attempt in range(3):  # free_port() may be taken by someone else before postgres binds it
            # a restart serves on the same port while it is free
            self.port = self.port if attempt == 0 and self.port else free_port()
            seen = self.log.stat().st_size if self.log.exists() else 0
            out = self._pg_ctl_start()
            if out.returncode == 0:
                break
            if "could not bind" not in (self.log.read_text(errors="replace")[seen:] if self.log.exists() else ""):
                raise self._fail("the server did not start", out)
        else:
            raise self._fail("the server could not bind a free port on 127.0.0.1 in 3 tries", out)
        self._running = True
        if not self._created:
            self._create_role_and_database()
            self._created = True

    def _connect(self, user: str, database: str):
        try:
            import psycopg
        except ImportError:
            raise AssertionError("psycopg is not installed: pip install -c constraints.txt -e '.[test]'") from None
        return psycopg.connect(host="127.0.0.1", port=self.port, user=user, password=self.password,
                               dbname=database, autocommit=True, connect_timeout=10)

    def _create_role_and_database(self) -> None:
        from psycopg import sql

        with self._connect("postgres", "postgres") as conn:
            conn.execute(sql.SQL("CREATE ROLE {} LOGIN PASSWORD {}").format(sql.Identifier(self.user),
                                                                            sql.Literal(self.password)))
        self.database(self.dbname)

    def database(self, name: str) -> str:
        """Create database ``name`` owned by the user; its URI."""
        from psycopg import sql

        with self._connect("postgres", "postgres") as conn:
            conn.execute(sql.SQL("CREATE DATABASE {} OWNER {}").format(sql.Identifier(name), sql.Identifier(self.user)))
        return self.uri_for(name)

    def stop(self) -> None:
        """Shut the server down (fast: open connections are closed); ``start()`` again serves the same data."""
        if self._running:
            self._run("pg_ctl", "-D", str(self.data), "-m", "fast", "-w", "-t", "60", "stop", timeout=90)
            self._running = False

    def close(self) -> None:
        """``stop()``, and remove the cluster if it lives in a temporary folder (its log is copied into root)."""
        self.stop()
        if self._temp_base and self.base is not None:
            if self.log.exists():
                shutil.copy(self.log, self.root / "postgres.log")
            self._remove_temp()
            self.base = None
            self._temp_base = False
            self._created = False

    def __enter__(self) -> "PostgresCluster":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()
