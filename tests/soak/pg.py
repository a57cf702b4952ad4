"""A private PostgreSQL cluster (initdb + pg_ctl into a temporary directory, its own port) for the runs that
stop and start the database itself, and for benchmarks that count the database server's CPU: the shared
server (tests/pg.py) is never restarted or reconfigured, and other users' load never shows up in ours."""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import pytest

from app.localserver import free_port

PG_BIN = Path("/usr/lib/postgresql/15/bin")


def _admin(url: str, sql: str) -> None:
    import psycopg

    conninfo = url.replace("postgresql+psycopg://", "postgresql://", 1)
    with psycopg.connect(conninfo, autocommit=True, connect_timeout=5) as conn:
        conn.execute(sql)  # type: ignore[arg-type]


def _with_database(url: str, name: str) -> str:
    return url.rsplit("/", 1)[0] + "/" + name


class PrivatePostgres:
    """A PostgreSQL cluster of our own, run as the `postgres` OS user (the server refuses root) on a free port."""

    @staticmethod
    def unavailable() -> str | None:
        """Why a private cluster cannot run here, or None."""
        if not (PG_BIN / "initdb").exists():
            return f"no PostgreSQL binaries in {PG_BIN}"
        if os.geteuid() == 0 and shutil.which("runuser") is None:
            return "running as root without runuser (PostgreSQL refuses to run as root)"
        return None

    def __init__(self) -> None:
        why = self.unavailable()
        if why:
            pytest.skip(f"no private PostgreSQL cluster: {why}")
        self.root = Path(tempfile.mkdtemp(prefix="veriros-pg-"))
        if os.geteuid() == 0:
            shutil.chown(self.root, "postgres")
        self.data = self.root / "data"
        self.port = free_port()
        self.url = f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/postgres"

    def _as_postgres(self, *cmd: str) -> None:
        prefix = [] if os.geteuid() != 0 else ["runuser", "-u", "postgres", "--"]
        out = subprocess.run([*prefix, *cmd], capture_output=True, text=True, timeout=120, cwd=self.root)
        assert out.returncode == 0, f"{cmd[0]} failed: {out.stdout[-2000:]}{out.stderr[-2000:]}"

    def init(self) -> "PrivatePostgres":
        # fsync stays on: the runs check that every acknowledged write survives the database's own restarts.
        self._as_postgres(str(PG_BIN / "initdb"), "-D", str(self.data), "-A", "trust", "-U", "postgres",
                          "-E", "UTF8", "--no-sync")
        return self.start()

    def start(self) -> "PrivatePostgres":
        opts = f"-p {self.port} -k {self.root} -c listen_addresses=127.0.0.1 -c max_connections=200"
        self._as_postgres(str(PG_BIN / "pg_ctl"), "-D", str(self.data), "-o", opts, "-l", str(self.root / "log"),
                          "-w", "-t", "60", "start")
        return self

    def stop(self, mode: str = "fast") -> None:
        """`immediate` is a crash (no checkpoint; recovery replays the WAL on the next start)."""
        self._as_postgres(str(PG_BIN / "pg_ctl"), "-D", str(self.data), "-m", mode, "-w", "-t", "60", "stop")

    def destroy(self) -> None:
        if (self.data / "postmaster.pid").exists():
            self.stop("immediate")
        shutil.rmtree(self.root, ignore_errors=True)

    def database(self, name: str) -> str:
        _admin(self.url, f'CREATE DATABASE "{name}"')
        return _with_database(self.url, name)
