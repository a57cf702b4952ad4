"""A local `veriros serve` process, for `veriros demo`, the end-to-end tests and the benchmarks."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx

VERIROS = str(Path(sys.executable).with_name("veriros"))
START_TIMEOUT_S = 120.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


class LocalServer:
    """One `veriros serve` process on 127.0.0.1 and a free port (the demo, the end-to-end tests, benchmarks)."""

    def __init__(self, data_dir: Path, env: dict[str, str] | None = None) -> None:
        self.data_dir = data_dir
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.env = {**os.environ, **(env or {})}
        self.proc: subprocess.Popen[bytes] | None = None
        self.log_path = data_dir / "serve.log"

    def command(self, *extra: str) -> list[str]:
        """The server's command line (a subclass may run something else that answers /healthz)."""
        return [VERIROS, "serve", "--host", "127.0.0.1", "--port", str(self.port), "--data-dir", str(self.data_dir),
                *extra]

    def start(self, *extra: str) -> "LocalServer":
        self.data_dir.mkdir(mode=0o700, parents=True, exist_ok=True)  # serve refuses a directory others may write
        log = open(self.log_path, "ab")
        self.proc = subprocess.Popen(self.command(*extra), stdout=log, stderr=subprocess.STDOUT, env=self.env)
        log.close()
        # Generous: on this 2-core machine under a loaded CI run, importing the server alone took 43 s of wall
        # clock (2 s of CPU); a server that fails exits, and that is reported at once.
        deadline = time.monotonic() + START_TIMEOUT_S
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"veriros serve exited: {self.log_path.read_text()[-3000:]}")
            try:
                if httpx.get(self.url + "/healthz", timeout=1, trust_env=False).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        self.stop()
        raise RuntimeError(f"veriros serve did not answer /healthz within {START_TIMEOUT_S:.0f} s")

    def cli(self, *args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
        return subprocess.run([VERIROS, *args], capture_output=True, text=True, timeout=timeout, env=self.env)

    def token(self, role: str, robot_id: str | None = None) -> str:
        """A new API token, written straight into the server's database (no `veriros` process to start)."""
        from sqlmodel import Session

        from app.auth import create_token
        from app.config import Settings
        from app.db import make_engine

        engine = make_engine(Settings(data_dir=self.data_dir, db_url=self.env.get("VERIROS_DB_URL")).database_url)
        try:
            with Session(engine) as s:
                token, _ = create_token(s, role, robot_id)
        finally:
            engine.dispose()
        return token

    def cli_token(self, role: str, robot_id: str | None = None) -> str:
        """A new API token made the way an operator makes one: `veriros token create`."""
        args = ["token", "create", "--role", role, "--data-dir", str(self.data_dir)]
        if robot_id:
            args += ["--robot-id", robot_id]
        out = self.cli(*args)
        if out.returncode != 0:
            raise RuntimeError(f"token create failed: {out.stderr}")
        return out.stdout.strip().splitlines()[-1]

    def client(self, token: str | None = None) -> httpx.Client:
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        return httpx.Client(base_url=self.url, headers=headers, timeout=60, trust_env=False)

    def kill(self) -> None:
        if self.proc and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(timeout=30)

    def stop(self) -> None:
        if self.proc and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
