"""The ledger as one object per database, built in the app's lifespan (or by a test, a CLI command, a bench).

It owns what must be shared by every request of a process: the certificate-facts cache, the group committer
(one per write engine), the append listeners that wake the policy worker, and the long-lived status reader. Nothing here is global, so two
apps (or two tests) in one process never share a committer or a wake-up list.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

from sqlalchemy.engine import Engine

from app.clock import SYSTEM, Clock
from app.ledger.evidence import authorize_robot, prepare_evidence
from app.ledger.facts import CertFacts, CertMeta
from app.ledger.ingest import AppendListeners, GroupCommitter
from app.ledger.models import IngestResult, StatusView
from app.ledger.status import StatusReader


class Ledger:
    """Evidence in, status out, for one database (a write engine and a read engine on it)."""

    def __init__(self, engine: Engine, read_engine: Engine | None = None, *, clock: Clock = SYSTEM) -> None:
        self.engine = engine
        self.read_engine = read_engine or engine
        self.clock = clock
        self.cert_facts = CertFacts()
        self.listeners = AppendListeners()
        self.committer = GroupCommitter(engine, self.listeners, clock)
        self.status_reader = StatusReader(self.read_engine, clock)

    def facts(self, cert_id: str) -> CertMeta:
        """The certificate's immutable facts, or NotFound."""
        return self.cert_facts.get_from(self.read_engine, cert_id)

    def post_evidence(self, cert_id: str, role: str, robot_id: str | None, body: Any,
                      actor: Mapping[str, Any] | None = None) -> IngestResult:
        """Authorize (only the certificate's robot), validate (nothing locked yet), then store and commit.

        `actor` ({"token_id", "role", "robot_id"}) goes into every stored tuple's ledger body (SPEC §14)."""
        meta = self.facts(cert_id)
        authorize_robot(meta, role, robot_id)
        return self.committer.submit(meta, prepare_evidence(meta, body), actor)

    def status(self, cert_id: str) -> StatusView:
        """The certificate's status now (expiry applied), or NotFound."""
        return self.status_reader.view(cert_id)

    def on_append(self, fn: Callable[[], None]) -> Callable[[], None]:
        """Call `fn` after each committed append; returns an unregister function."""
        return self.listeners.add(fn)

    def appended(self) -> None:
        """Tell the listeners that a caller committed an append outside the committer (revoke, admit)."""
        self.listeners.notify()

    def stop(self) -> None:
        """Close the status reader's connection."""
        self.status_reader.stop()
