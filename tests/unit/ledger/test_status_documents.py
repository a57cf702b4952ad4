"""Signed status documents are reused only while fresh, and a query skips the proof lookup only for a fresh
document that already carries a proof (app/ledger/documents.py, Lifecycle._signed)."""

from __future__ import annotations

from datetime import datetime, timedelta, timezone
from pathlib import Path

import pytest

from app import jsonio
from app.certs import KeyStore
from app.ledger.documents import STATUS_CACHE_S, StatusDocuments
from app.ledger.models import StatusView


class ManualClock:
    """Time that moves only when the test says so."""

    def __init__(self) -> None:
        self.t = 1000.0
        self.wall = datetime(2026, 12, 16, 12, 0, tzinfo=timezone.utc)

    def now(self) -> datetime:
        return self.wall + timedelta(seconds=self.t - 1000.0)

    def monotonic(self) -> float:
        return self.t


@pytest.fixture
def docs(tmp_path: Path) -> tuple[StatusDocuments, ManualClock]:
    ks = KeyStore(tmp_path / "data")
    ks.ensure()
    clock = ManualClock()
    return StatusDocuments(ks, 60, clock), clock  # type: ignore[arg-type]


VIEW = StatusView("cert_1", "valid", None, None, "2026-12-16T11:00:00.000000Z", 7)
LOG = {"entry_seq": 3, "checkpoint": "note", "inclusion": [], "entry": "{}"}


def test_a_document_with_a_proof_is_reused_while_fresh(docs: tuple[StatusDocuments, ManualClock]) -> None:
    d, clock = docs
    first = d.document(VIEW, LOG)
    assert d.recent_with_proof(VIEW) is first
    clock.t += STATUS_CACHE_S / 2
    assert d.recent_with_proof(VIEW) is first
    clock.t += STATUS_CACHE_S
    assert d.recent_with_proof(VIEW) is None        # stale: the next query signs anew
    again = d.document(VIEW, LOG)
    assert again is not first and again["produced_at"] > first["produced_at"]


def test_no_reuse_without_a_proof_or_for_another_view(docs: tuple[StatusDocuments, ManualClock]) -> None:
    d, _ = docs
    d.document(VIEW, None)
    assert d.recent_with_proof(VIEW) is None         # the proof must appear as soon as a checkpoint covers it
    d.document(VIEW, LOG)
    later = StatusView("cert_1", "valid", None, None, VIEW.since, 8)   # the policy moved on
    revoked = StatusView("cert_1", "revoked", "manual", None, "2026-12-16T11:30:00.000000Z", 9)
    assert d.recent_with_proof(later) is None and d.recent_with_proof(revoked) is None


def test_a_document_is_encoded_once_and_as_jsonio_writes_it(docs: tuple[StatusDocuments, ManualClock]) -> None:
    d, _ = docs
    doc = d.document(VIEW, LOG)
    data = d.encoded(doc)
    assert data == jsonio.dumps_bytes(doc)
    assert d.encoded(doc) is data
    other = d.document(StatusView("cert_2", "valid", None, None, VIEW.since, 7), None)
    assert jsonio.loads(d.encoded(other))["certificate_id"] == "cert_2"


def test_an_expired_view_always_looks_its_proof_up(docs: tuple[StatusDocuments, ManualClock]) -> None:
    # Expiry hides the stored status: a timer entry after expiry leaves the view as it was while the entry
    # behind it (and so its proof) moves on.
    d, _ = docs
    expired = StatusView("cert_1", "expired", None, None, VIEW.since, 7)
    d.document(expired, LOG)
    assert d.recent_with_proof(expired) is None
