"""Checks before the CA serves: data directory modes, migrations, keys, the signed high-water mark.

`veriros serve` runs them before uvicorn starts (so a refusal is one clear line and exit status 1, not a
traceback) and the application's lifespan runs them again (idempotent), so an embedded app gets the same.
"""

from __future__ import annotations

from dataclasses import dataclass

from sqlalchemy.engine import Engine

from app import datadir, highwater
from app.certs.keys import KeyStore
from app.clock import STEADY
from app.config import Settings
from app.db import make_engine, run, upgrade
from app.ledger.hashing import parse_recorded_at


@dataclass
class Prepared:
    """What the checks built: the key store (pinned) and the ledger head at start."""

    keystore: KeyStore
    head: highwater.Mark


def holds_certificates(engine: Engine) -> bool:
    """True when the database already issued certificates (a new signing key would orphan them)."""
    with engine.connect() as conn:
        row = run(conn, "SELECT EXISTS (SELECT 1 FROM certificates)").fetchone()
    return bool(row and row[0])


def prepare(settings: Settings, *, accept_rollback: bool = False) -> Prepared:
    """Run every start-up check; raises a VerirosError whose message says what is wrong and how to fix it."""
    datadir.prepare(settings.data_dir, settings.database_url)
    upgrade(settings.database_url)
    engine = make_engine(settings.database_url, begin="DEFERRED")
    try:
        keystore = KeyStore(settings.data_dir)
        keystore.ensure(create=not holds_certificates(engine))
        head = highwater.check(settings.data_dir, keystore, engine, accept_rollback=accept_rollback)
        with engine.connect() as conn:
            row = run(conn, "SELECT recorded_at FROM ledger_entries ORDER BY seq DESC LIMIT 1").fetchone()
        if row is not None:  # a clock stepped back across a restart does not take the CA back in time
            STEADY.floor(parse_recorded_at(row[0]))
    finally:
        engine.dispose()
    return Prepared(keystore, head)
