"""A real `veriros serve` process on 127.0.0.1 and a free port, on a temporary data directory."""

from __future__ import annotations

import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest

from app.localserver import VERIROS, LocalServer, free_port
from tests.support.cli import run_cli


class Server(LocalServer):
    """A real `veriros serve`; the client commands a test runs against it (`cli`) run in this process.

    Its Z3 worker pool is off unless a test asks for it: the tests' admissions are far below the size that
    goes to the pool (`app.gate.parallel.POOL_MIN_JOBS`), and spawning two Z3 processes per server slowed
    every start; tests/e2e/test_gate_workers.py runs the pool.
    """

    def __init__(self, data_dir: Path, env: dict[str, str] | None = None) -> None:
        super().__init__(data_dir, env={"VERIROS_GATE_WORKERS": "0", **(env or {})})

    def cli(self, *args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
        # `timeout` bounded a child process; in-process commands are bounded by their own HTTP timeouts.
        return run_cli(*args, env=self.env)

__all__ = ["VERIROS", "Server", "free_port", "server"]


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    """One server per test module (starting one costs seconds); tests that kill or share a data directory
    between processes start their own `Server`."""
    srv = Server(tmp_path_factory.mktemp("ca")).start()
    try:
        yield srv
    finally:
        srv.stop()
