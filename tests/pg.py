"""PostgreSQL for the test suite: one migrated template database per pytest process, one copy per test.

Several pytest runs share the server (127.0.0.1:5432 by default, `VERIROS_TEST_PG_URL` to change it), so every
database this process creates is named `vt_<pid>_<n>` (the template `vt_<pid>_tpl`); databases of processes
that no longer exist are dropped at the next start. A background thread keeps the next copy ready and drops
used ones (a DROP DATABASE waits for a checkpoint, ~0.7 s, and a copy takes ~0.3 s; no test waits for either);
the run waits for the drops at its end. Test databases commit without waiting for the WAL flush
(`synchronous_commit=off`): that only matters if the server itself crashes, which no test does, and the
suite runs on a server other runs share. When the server cannot be reached, the tests that need it are
deselected and the summary says so in one line.
"""

from __future__ import annotations

import contextlib
import itertools
import os
import queue
import re
import threading
from collections.abc import Iterator
from typing import Any

import pytest
from sqlalchemy.engine import make_url

from app.db import upgrade

SERVER_URL = os.environ.get("VERIROS_TEST_PG_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test")
MARK = "both_databases"
BACKENDS = ("sqlite", "postgresql")

_names = itertools.count(1)
# "deselected": tests taken out at collection (every xdist worker collects them all); "skipped": tests that
# found the server gone when they ran.
_state: dict[str, Any] = {"reachable": None, "error": "", "template": None, "databases": None, "skipped": 0,
                          "deselected": 0}
_lock = threading.RLock()


def url_for(database: str) -> str:
    """The server URL with another database name."""
    return make_url(SERVER_URL).set(database=database).render_as_string(hide_password=False)


def _admin() -> Any:
    """An autocommit psycopg connection to the server's maintenance database (CREATE/DROP DATABASE)."""
    import psycopg

    u = make_url(SERVER_URL)
    return psycopg.connect(host=u.host or "127.0.0.1", port=u.port or 5432, user=u.username or "postgres",
                           password=u.password, dbname=u.database or "postgres", autocommit=True,
                           connect_timeout=3)


def reachable() -> bool:
    """Whether the server answers (checked once per process)."""
    with _lock:
        if _state["reachable"] is None:
            try:
                with _admin():
                    pass
                _state["reachable"] = True
            except Exception as exc:  # noqa: BLE001 - any failure means "no PostgreSQL here"
                _state["reachable"], _state["error"] = False, str(exc).strip().splitlines()[0] if str(exc) else ""
        return bool(_state["reachable"])


def _drop_stale(conn: Any) -> None:
    """Drop test databases left by pytest processes that were killed before their clean-up."""
    for (name,) in conn.execute("SELECT datname FROM pg_database WHERE datname ~ '^vt_[0-9]+_'").fetchall():
        pid = int(re.match(r"vt_(\d+)_", name).group(1))  # type: ignore[union-attr]
        if pid != os.getpid() and not os.path.exists(f"/proc/{pid}"):
            conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


def _template() -> str:
    with _lock:
        if _state["template"] is None:
            name = f"vt_{os.getpid()}_tpl"
            with _admin() as conn:
                _drop_stale(conn)
                conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
                conn.execute(f'CREATE DATABASE "{name}"')
            upgrade(url_for(name))  # NullPool: no connection stays open, so the template can be copied
            _state["template"] = name
        return str(_state["template"])


SPARES = 2


class _Databases:
    """Makes copies of the template ahead of the tests that take them, and drops used ones (a thread each, so a
    copy never waits behind a drop's checkpoint)."""

    def __init__(self, template: str) -> None:
        self.template = template
        self.ready: queue.Queue[str] = queue.Queue()
        self.to_make: queue.Queue[bool] = queue.Queue()  # True = make a spare, False = stop
        self.to_drop: queue.Queue[str | None] = queue.Queue()
        self.threads = [threading.Thread(target=self._make_loop, name="pg-test-copies", daemon=True),
                        threading.Thread(target=self._drop_loop, name="pg-test-drops", daemon=True)]
        for t in self.threads:
            t.start()
        for _ in range(SPARES):
            self.to_make.put(True)

    def _make_loop(self) -> None:
        with _admin() as conn:
            while self.to_make.get():
                name = f"vt_{os.getpid()}_{next(_names)}"
                try:
                    self._create(conn, name)
                except Exception:  # noqa: BLE001 - the test that takes it makes its own and reports the error
                    name = ""
                self.ready.put(name)

    def _create(self, conn: Any, name: str) -> None:
        conn.execute(f'CREATE DATABASE "{name}" TEMPLATE "{self.template}"')
        conn.execute(f'ALTER DATABASE "{name}" SET synchronous_commit = off')

    def _drop_loop(self) -> None:
        with _admin() as conn:
            while (name := self.to_drop.get()) is not None:
                conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')

    def take(self) -> str:
        self.to_make.put(True)  # the spare for the test after this one
        name = self.ready.get(timeout=120)
        if not name:
            name = f"vt_{os.getpid()}_{next(_names)}"
            with _admin() as conn:
                self._create(conn, name)
        return name

    def give_back(self, name: str) -> None:
        self.to_drop.put(name)

    def finish(self) -> None:
        """Drop the spares and everything queued, then stop."""
        self.to_make.put(False)
        self.threads[0].join(timeout=120)
        while not self.ready.empty():
            if name := self.ready.get():
                self.to_drop.put(name)
        self.to_drop.put(None)
        self.threads[1].join(timeout=300)
        with contextlib.suppress(Exception), _admin() as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{self.template}" WITH (FORCE)')


@contextlib.contextmanager
def test_database() -> Iterator[str]:
    """A fresh copy of the migrated template for one test (its URL); skips the test without a server."""
    if not reachable():
        _state["skipped"] += 1
        u = make_url(SERVER_URL)
        pytest.skip(f"PostgreSQL at {u.host}:{u.port or 5432} is unreachable")
    with _lock:
        if _state["databases"] is None:
            _state["databases"] = _Databases(_template())
        dbs: _Databases = _state["databases"]
    name = dbs.take()
    try:
        yield url_for(name)
    finally:
        dbs.give_back(name)


def finish() -> None:
    """Drop every database this run made (end of the run)."""
    if _state["databases"] is not None:
        _state["databases"].finish()
        _state["databases"] = None


# ------------------------------------------------------------------------------------------------ pytest hooks


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", f"{MARK}: runs on SQLite and on PostgreSQL (param db_backend)")


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    chosen = any(m.args and m.args[0] == "db_backend" for m in metafunc.definition.iter_markers("parametrize"))
    if not chosen and "db_backend" in metafunc.fixturenames and metafunc.definition.get_closest_marker(MARK):
        metafunc.parametrize("db_backend", BACKENDS, indirect=True)


def needs_postgresql(item: pytest.Item) -> bool:
    callspec = getattr(item, "callspec", None)
    return (callspec is not None and callspec.params.get("db_backend") == "postgresql") or \
        "pg_url" in getattr(item, "fixturenames", ())


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    wanted = [i for i in items if needs_postgresql(i)]
    if wanted and not reachable():
        config.hook.pytest_deselected(items=wanted)
        items[:] = [i for i in items if not needs_postgresql(i)]
        _state["deselected"] += len(wanted)


class _WorkerCounts:
    """Under pytest-xdist the workers collect and run the tests: the controller adds up what they skipped."""

    def pytest_testnodedown(self, node: Any, error: Any) -> None:
        out = getattr(node, "workeroutput", {})
        _state["skipped"] += int(out.get("pg_skipped", 0))
        _state["deselected"] = max(_state["deselected"], int(out.get("pg_deselected", 0)))
        _state["error"] = _state["error"] or str(out.get("pg_error", ""))


def pytest_sessionstart(session: pytest.Session) -> None:
    if session.config.pluginmanager.hasplugin("xdist") and not hasattr(session.config, "workeroutput"):
        session.config.pluginmanager.register(_WorkerCounts(), "veriros-pg-worker-counts")


def pytest_sessionfinish(session: pytest.Session) -> None:
    finish()  # in every process that made databases (each xdist worker has its own template)
    out = getattr(session.config, "workeroutput", None)
    if out is not None:
        out["pg_skipped"], out["pg_deselected"], out["pg_error"] = (_state["skipped"], _state["deselected"],
                                                                    _state["error"])


def pytest_terminal_summary(terminalreporter: Any) -> None:
    missed = _state["skipped"] + _state["deselected"]
    if missed:
        u = make_url(SERVER_URL)
        terminalreporter.write_line(
            f"PostgreSQL at {u.host}:{u.port or 5432} is unreachable ({_state['error']}): {missed} "
            "tests that need it were not run", yellow=True)
