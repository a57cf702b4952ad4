"""Readiness checks for `GET /readyz` (SPEC §14): database writable, signing key loaded, worker lease and lag.

Each check is a function of the app state returning a `Check`; others (the transparency log's checkpoint
age and witness refusals) add theirs to `app.state.ready_checks`. Readiness is the conjunction.
"""

from __future__ import annotations

import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime
from typing import Any

from sqlalchemy.engine import Engine

from app.db import run

MIN_FREE_BYTES = 64 * 1024 * 1024  # below this a burst of evidence could fill the disk mid-commit


@dataclass
class Check:
    """One named check: ok or not, and the figures behind it."""

    name: str
    ok: bool
    detail: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"ok": self.ok, **self.detail}


ReadyCheck = Callable[[Any], Check]


def database_writable(state: Any) -> Check:
    """The write lock can be taken (BEGIN IMMEDIATE, 2 s at most), the file is writable and the disk not full."""
    engine: Engine = state.engine
    detail: dict[str, Any] = {}
    try:
        if engine.dialect.name == "sqlite":
            raw = engine.raw_connection()  # the pool's connection, in autocommit: we issue BEGIN ourselves
            try:
                cur = raw.cursor()
                cur.execute("PRAGMA busy_timeout=2000")
                try:
                    cur.execute("BEGIN IMMEDIATE")  # takes the write lock: we could write now
                    cur.execute("ROLLBACK")
                finally:
                    cur.execute("PRAGMA busy_timeout=30000")
                    cur.close()
            finally:
                raw.close()
        else:
            with engine.begin() as conn:
                run(conn, "SELECT 1")
    except Exception as exc:  # noqa: BLE001 - any failure to take the lock is "not writable", with its reason
        return Check("database_writable", False, {"error": type(exc).__name__ + ": " + str(exc).splitlines()[0]})
    settings = state.settings
    if engine.dialect.name == "sqlite" and settings.db_url is None:
        db = settings.data_dir / "veriros.db"
        if not os.access(db, os.W_OK) or not os.access(settings.data_dir, os.W_OK):
            return Check("database_writable", False, {"error": f"{db} or its directory is not writable"})
        free = shutil.disk_usage(settings.data_dir).free
        detail["free_bytes"] = free
        if free < MIN_FREE_BYTES:
            return Check("database_writable", False, {**detail, "error": "less than 64 MiB free on the data disk"})
    return Check("database_writable", True, detail)


def signing_key_loaded(state: Any) -> Check:
    """The current signing key can be read and signs (a throwaway message, verified with its public key)."""
    try:
        kid, key = state.keystore.current()
        key.public_key().verify(key.sign(b"veriros readiness"), b"veriros readiness")
    except Exception as exc:  # noqa: BLE001 - the key store never puts key material in its messages
        return Check("signing_key_loaded", False, {"error": str(exc).splitlines()[0] if str(exc) else type(exc).__name__})
    return Check("signing_key_loaded", True, {"kid": kid})


def _epoch(text: str) -> float | None:
    try:
        return datetime.fromisoformat(text.replace("Z", "+00:00")).timestamp()
    except ValueError:
        return None


def worker_lease(state: Any, now: Callable[[], float] = time.time) -> Check:
    """Some worker holds the lease, and it is at most `ready_max_lag_entries` / `ready_max_lag_s` behind."""
    settings = state.settings
    with state.read_engine.connect() as conn:
        row = run(conn, "SELECT cursor, holder, lease_until FROM policy_worker WHERE id = 1").first()
        head = run(conn, "SELECT MAX(seq) FROM ledger_entries").scalar() or 0
        cursor, holder, lease_until = (int(row[0]), row[1], float(row[2])) if row else (0, None, 0.0)
        oldest = None
        if head > cursor:
            oldest = run(conn, "SELECT recorded_at FROM ledger_entries WHERE seq = ?",
                                          (cursor + 1,)).scalar()
    current = now()
    lag_entries = int(head) - cursor
    recorded = _epoch(oldest) if isinstance(oldest, str) else None
    lag_s = round(max(0.0, current - recorded), 3) if recorded is not None else 0.0
    held = holder is not None and lease_until >= current
    detail = {"holder": holder if held else None, "lag_entries": lag_entries, "lag_s": lag_s,
              "max_lag_entries": settings.ready_max_lag_entries, "max_lag_s": settings.ready_max_lag_s}
    problems = []
    if not held:
        problems.append("no worker holds the lease (start `veriros worker` or serve without --no-worker)")
    if lag_entries > settings.ready_max_lag_entries:
        problems.append(f"{lag_entries} entries behind (max {settings.ready_max_lag_entries})")
    if lag_s > settings.ready_max_lag_s:
        problems.append(f"oldest unapplied entry is {lag_s} s old (max {settings.ready_max_lag_s})")
    if problems:
        detail["error"] = "; ".join(problems)
    return Check("worker_lease", not problems, detail)


DEFAULT_CHECKS: tuple[ReadyCheck, ...] = (database_writable, signing_key_loaded, worker_lease)


def run_checks(state: Any) -> tuple[bool, dict[str, Any]]:
    """(ready, {"status", "checks", "failing"}) over the default checks and `state.ready_checks`."""
    checks: list[Check] = []
    for fn in (*DEFAULT_CHECKS, *getattr(state, "ready_checks", ())):
        try:
            checks.append(fn(state))
        except Exception as exc:  # noqa: BLE001 - a check that cannot run is a failing check, not a 500
            name = getattr(fn, "__name__", "check")
            checks.append(Check(name, False, {"error": type(exc).__name__ + ": " + str(exc).splitlines()[0]
                                              if str(exc) else type(exc).__name__}))
    failing = [c.name for c in checks if not c.ok]
    return not failing, {"status": "ready" if not failing else "not_ready", "failing": failing,
                         "checks": {c.name: c.to_dict() for c in checks}}
