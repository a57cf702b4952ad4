"""WorkerSupervisor with a real child on a test database: it takes the lease, a closed lifeline stops it and
releases the lease, a killed child is replaced, and notify never fails (no child, dead child)."""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Callable

from app.config import Settings
from app.db import make_engine
from app.ledger import repository as repo
from app.policy.supervisor import WorkerSupervisor


def wait_until(cond: Callable[[], bool], timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, what
        time.sleep(0.05)


def holder(settings: Settings) -> str | None:
    engine = make_engine(settings.database_url)
    try:
        with engine.connect() as conn:
            return repo.worker_cursor(conn)[1]
    finally:
        engine.dispose()


def test_child_takes_the_lease_and_releases_it_on_stop(settings: Settings) -> None:
    sup = WorkerSupervisor(settings.database_url)
    sup.notify()  # before start: nothing to wake, no error
    sup.start()
    try:
        pid = sup.pid
        assert pid is not None and pid != os.getpid()
        wait_until(lambda: holder(settings) is not None, 30, "the child should take the worker lease")
        assert f":{pid}:" in f":{holder(settings)}:", "the lease names the child's pid"
        sup.notify()
    finally:
        sup.stop()
    assert sup.pid is None
    assert holder(settings) is None, "a stopped child releases the lease at once"
    sup.notify()  # after stop: no error


def test_killed_child_is_replaced(settings: Settings) -> None:
    sup = WorkerSupervisor(settings.database_url).start()
    try:
        first = sup.pid
        assert first is not None
        os.kill(first, signal.SIGKILL)
        sup.notify()  # a dead child's pipe: swallowed
        wait_until(lambda: sup.pid not in (None, first), 30, "the supervisor should start a new child")
        assert sup.starts == 2
    finally:
        sup.stop()
    assert sup.pid is None
