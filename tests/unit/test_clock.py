"""The steady clock: a system clock stepped back changes nothing the CA does with time (expiry, stale timers,
ledger order, `since` vs `produced_at`); a step forward is followed; a restart never reads earlier."""

from __future__ import annotations

from datetime import datetime, timedelta, timezone
from decimal import Decimal
from pathlib import Path
from typing import Any

from app.clock import SteadyClock
from app.db import make_engine, upgrade
from app.ledger import repository as repo
from app.ledger.documents import status_document
from app.ledger.hashing import format_recorded_at
from app.ledger.models import StatusView
from app.policy import rules


class Fake:
    def __init__(self) -> None:
        self.wall = 1_800_000_000.0
        self.mono = 50.0

    def step(self, seconds: float) -> None:  # both move: real time passes
        self.wall += seconds
        self.mono += seconds


def clock(f: Fake) -> SteadyClock:
    return SteadyClock(wall=lambda: f.wall, mono=lambda: f.mono)


def test_a_step_back_is_ignored_and_time_goes_on_at_the_monotonic_pace() -> None:
    f = Fake()
    c = clock(f)
    t0 = c.timestamp()
    f.wall -= 600  # the system clock is stepped back
    assert c.timestamp() == t0
    f.step(5)
    assert c.timestamp() == t0 + 5
    f.wall += 600 + 100  # corrected, and then some: followed
    assert c.timestamp() == f.wall


def test_floor_keeps_a_restarted_process_from_reading_earlier_than_the_ledger() -> None:
    f = Fake()
    c = clock(f)
    later = datetime.fromtimestamp(f.wall + 600, timezone.utc)
    c.floor(later)
    assert c.now() == later
    f.step(2)
    assert c.now() == later + timedelta(seconds=2)


def test_an_expired_certificate_stays_expired_after_a_step_back() -> None:
    f = Fake()
    c = clock(f)
    expires = datetime.fromtimestamp(f.wall + 10, timezone.utc)
    f.step(20)
    assert rules.effective_status("valid", None, None, expires, c.now())[0] == "expired"
    f.wall -= 600
    assert rules.effective_status("valid", None, None, expires, c.now())[0] == "expired"


def test_stale_evidence_is_detected_after_a_step_back() -> None:
    f = Fake()
    c = clock(f)
    policy = rules.CertificatePolicy.from_payload({
        "properties": {"timing": [{"id": "leg_deadlines", "kind": "deadlines", "min_slack": Decimal("2.4")}],
                       "probabilistic": []},
        "policy": {"stale_after_s": Decimal("30")}, "bindings": {"config_sha256": None}})
    state = rules.initial_state(c.now())
    f.wall -= 600
    f.mono += 31
    state, tr = rules.check_stale(policy, state, c.now())
    assert tr is not None and state.reason == "stale_evidence"


def test_recorded_at_never_goes_backwards_along_the_chain(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'v.db'}"
    upgrade(url)
    engine = make_engine(url)
    late = format_recorded_at(datetime(2026, 12, 16, 12, 0, tzinfo=timezone.utc))
    early = format_recorded_at(datetime(2026, 12, 16, 11, 50, tzinfo=timezone.utc))
    with engine.begin() as conn:
        repo.append(conn, [("evidence", None, "{}")], late)
        [e] = repo.append(conn, [("evidence", None, "{}")], early)  # a clock stepped back 600 s
    assert e.recorded_at == late
    with engine.connect() as conn:
        assert repo.verify(conn).ok


def test_since_is_never_after_produced_at(tmp_path: Path) -> None:
    class Keys:
        def current(self) -> Any:
            from app.certs.keys import KeyStore

            ks = KeyStore(tmp_path)
            ks.ensure()
            return ks.current()

    since = datetime(2026, 12, 16, 12, 0, tzinfo=timezone.utc)
    view = StatusView("c1", "valid", None, None, format_recorded_at(since), 3)
    doc = status_document(view, Keys(), 60, now=since - timedelta(seconds=600))
    assert doc["produced_at"] >= doc["since"]
