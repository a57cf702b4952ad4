"""Several `veriros serve --no-worker` processes and `veriros worker` processes on one data directory and one
database, driven like one server by the soak code (url, client, token, kill, start): requests go round-robin
to the API processes that are alive, `kill()` SIGKILLs a random process (API or worker), `start()` restarts
whatever was killed."""

from __future__ import annotations

import random
import subprocess
import threading
import time
from pathlib import Path
from typing import Any

import httpx

from app.localserver import VERIROS, LocalServer


class Worker(LocalServer):
    """One `veriros worker` process (LocalServer's kill and stop; it has no port to answer on)."""

    def __init__(self, data_dir: Path, env: dict[str, str], name: str) -> None:
        super().__init__(data_dir, env)
        self.log_path = data_dir / f"{name}.log"

    def start(self, *extra: str) -> "Worker":
        with open(self.log_path, "ab") as log:
            self.proc = subprocess.Popen([VERIROS, "worker", "--data-dir", str(self.data_dir), *extra], stdout=log,
                                         stderr=subprocess.STDOUT, env=self.env)
        return self

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None


class Cluster:
    """`apis` API processes and `workers` worker processes on `data_dir` and `db_url` (None: the SQLite file)."""

    def __init__(self, data_dir: Path, db_url: str | None, *, apis: int, workers: int, seed: int = 0) -> None:
        self.data_dir = data_dir
        self.db_url = db_url
        self.env = {"VERIROS_DB_URL": db_url} if db_url else {}
        self.apis = [LocalServer(data_dir, self.env) for _ in range(apis)]
        for k, s in enumerate(self.apis):
            s.log_path = data_dir / f"serve-{k}.log"
        self.workers = [Worker(data_dir, self.env, f"worker-{k}") for k in range(workers)]
        self.rng = random.Random(seed)
        self.kills: list[str] = []
        self._next = 0

    def start(self) -> "Cluster":
        """Start everything not running: on a new data directory the first API alone first (it migrates and
        creates the key), then the others at once (each takes seconds to import and open the database)."""
        try:
            self._start()
        except BaseException:
            self.stop()  # never leave processes behind a failed start
            raise
        return self

    def _start(self) -> None:
        down = [s for s in self.apis if s.proc is None or s.proc.poll() is not None]
        if down and not (self.data_dir / "keys").exists():
            down.pop(0).start("--no-worker")
        for w in self.workers:
            if not w.alive():
                w.start()
        failures: list[BaseException] = []

        def run(s: LocalServer) -> None:
            try:
                s.start("--no-worker")
            except BaseException as exc:  # noqa: BLE001 - re-raised in the caller's thread
                failures.append(exc)

        threads = [threading.Thread(target=run, args=(s,)) for s in down]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        if failures:
            raise failures[0]

    def kill(self) -> None:
        """SIGKILL a random process, an API process and a worker in turn (never the last API alive: clients
        need one to retry on)."""
        live_apis = [s for s in self.apis if s.proc is not None and s.proc.poll() is None]
        workers = [w for w in self.workers if w.alive()]
        want_api = len(self.kills) % 2 == 0 and len(live_apis) > 1
        victim: Any = self.rng.choice(live_apis if want_api or not workers else workers)
        victim.kill()
        self.kills.append("worker" if isinstance(victim, Worker) else "api")

    def stop(self) -> None:
        for w in self.workers:
            w.stop()
        for s in self.apis:
            s.stop()

    @property
    def url(self) -> str:
        """The next live API process's URL (round-robin), so a retry after a failure goes elsewhere."""
        for _ in range(len(self.apis)):
            s = self.apis[self._next % len(self.apis)]
            self._next += 1
            if s.proc is not None and s.proc.poll() is None:
                return s.url
        return self.apis[0].url

    def client(self, token: str | None = None) -> httpx.Client:
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        return httpx.Client(base_url=self.url, headers=headers, timeout=60, trust_env=False)

    def settings(self) -> Any:
        from app.config import Settings

        return Settings(data_dir=self.data_dir, db_url=self.db_url)

    def token(self, role: str, robot_id: str | None = None) -> str:
        from sqlmodel import Session

        from app.auth import create_token
        from app.db import make_engine

        engine = make_engine(self.settings().database_url)
        try:
            with Session(engine) as s:
                return create_token(s, role, robot_id)[0]
        finally:
            engine.dispose()

    def cli(self, *args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
        return self.apis[0].cli(*args, timeout=timeout)

    def all_alive(self) -> bool:
        return all(s.proc is not None and s.proc.poll() is None for s in self.apis) and \
            all(w.alive() for w in self.workers)


def wait_healthy(cluster: Cluster, timeout: float = 60) -> None:
    """Every API process answers /readyz 200 (the database reachable again, the worker caught up)."""
    deadline = time.monotonic() + timeout
    for s in cluster.apis:
        while True:
            try:
                if httpx.get(s.url + "/readyz", timeout=2, trust_env=False).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert time.monotonic() < deadline, f"{s.url} not ready after {timeout} s"
            time.sleep(0.2)
