"""The checkpointer: publishes only when the tree grew, at most every interval, never a smaller tree; witnesses."""

from __future__ import annotations

import sqlite3
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import httpx
import pytest
from sqlalchemy.engine import Engine

from app.db import make_engine, upgrade
from app.ledger import repository
from app.ledger.hashing import canonical_body
from app.transparency import checkpoints, merkle, store
from app.transparency.checkpoint import Checkpoint, open_checkpoint
from app.transparency.checkpoints import Checkpointer
from app.transparency.note import Signer, open_note
from app.transparency.submit import WitnessSubmitter, parse_witnesses
from app.transparency.witness import Witness, WitnessStore, load_or_create_key


class Clock:
    def __init__(self) -> None:
        self.t = 1_800_000_000.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def url(tmp_path: Path) -> str:
    u = f"sqlite:///{tmp_path / 'v.db'}"
    upgrade(u)
    return u


@pytest.fixture
def engines(url: str) -> tuple[Engine, Engine]:
    return make_engine(url), make_engine(url, begin="DEFERRED")


def _append(engine: Engine, n: int, tag: str = "a") -> None:
    with engine.begin() as conn:
        repository.append(conn, [("evidence", "c-1", canonical_body({"i": i, "tag": tag})) for i in range(n)],
                          "2026-12-16T12:00:00.000000Z")


def _checkpointer(engines: tuple[Engine, Engine], clock: Clock, signer: Signer, **kw: object) -> Checkpointer:
    return Checkpointer(engines[0], engines[1], signer, interval_ms=500, clock=clock, **kw)  # type: ignore[arg-type]


def test_publishes_when_the_tree_grew_and_the_interval_passed(engines: tuple[Engine, Engine]) -> None:
    clock, signer = Clock(), Signer.generate("ca.example/log")
    cp = _checkpointer(engines, clock, signer)
    first = cp.publish_if_due()
    assert first is not None and first.size == 0
    assert cp.publish_if_due() is None  # nothing new
    _append(engines[0], 3)
    clock.t += 0.2
    assert cp.publish_if_due() is None  # too soon
    clock.t += 0.3
    made = cp.publish_if_due()
    assert made is not None and made.size == 3
    parsed, _ = open_checkpoint(made.note, signer.verifier)
    with engines[1].connect() as conn:
        assert parsed == Checkpoint("ca.example/log", 3, store.root_hash(conn, 3))
        assert checkpoints.latest(conn) == made


def test_a_decision_is_published_promptly_evidence_waits_for_the_interval(engines: tuple[Engine, Engine]) -> None:
    clock, signer = Clock(), Signer.generate("ca.example/log")
    cp = _checkpointer(engines, clock, signer)
    cp.publish_if_due()
    _append(engines[0], 3)
    clock.t += (checkpoints.PROMPT_MS + 10) / 1000
    assert cp.publish_if_due() is None  # only evidence: it waits for the interval
    with engines[0].begin() as conn:
        repository.append(conn, [("status", "c-1", canonical_body({"status": "degraded"}))],
                          "2026-12-16T12:00:01.000000Z")
    _append(engines[0], 2)
    made = cp.publish_if_due()
    assert made is not None and made.size == 6  # the decision, and everything before and after it
    clock.t += 0.01
    with engines[0].begin() as conn:
        repository.append(conn, [("revocation", "c-1", canonical_body({"why": "x"}))], "2026-12-16T12:00:02.000000Z")
    assert cp.publish_if_due() is None  # even a decision waits PROMPT_MS after the last checkpoint
    clock.t += checkpoints.PROMPT_MS / 1000
    again = cp.publish_if_due()
    assert again is not None and again.size == 7


def test_the_thread_publishes_another_process_s_decision_without_being_woken(engines: tuple[Engine, Engine],
                                                                           url: str) -> None:
    signer = Signer.generate("ca.example/log")
    cp = Checkpointer(engines[0], engines[1], signer, interval_ms=3_600_000).start()
    try:
        other = make_engine(url)  # e.g. the worker child: its appends never call `wake` here
        with other.begin() as conn:
            repository.append(conn, [("status", "c-1", canonical_body({"status": "revoked"}))],
                              "2026-12-16T12:00:00.000000Z")
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            with engines[1].connect() as conn:
                last = checkpoints.latest(conn)
            if last is not None and last.size == 1:
                break
            time.sleep(0.01)
        assert last is not None and last.size == 1
    finally:
        cp.stop()


def test_the_interval_is_shared_by_processes_on_one_database(engines: tuple[Engine, Engine], url: str) -> None:
    clock, signer = Clock(), Signer.generate("ca.example/log")
    a = _checkpointer(engines, clock, signer)
    b = _checkpointer((make_engine(url), make_engine(url, begin="DEFERRED")), clock, signer)
    a.publish_if_due()
    _append(engines[0], 2)
    clock.t += 0.1
    assert b.publish_if_due() is None
    clock.t += 0.4
    assert b.publish_if_due() is not None
    assert a.publish_if_due() is None  # b's checkpoint covers the tree


def test_a_tree_smaller_than_the_last_checkpoint_is_reported_not_signed(engines: tuple[Engine, Engine],
                                                                        tmp_path: Path) -> None:
    clock, signer = Clock(), Signer.generate("ca.example/log")
    cp = _checkpointer(engines, clock, signer)
    _append(engines[0], 5)
    cp.publish_if_due()
    raw = sqlite3.connect(tmp_path / "v.db")
    raw.execute("DROP TRIGGER tlog_tiles_extend_only")
    raw.execute("UPDATE tlog_tiles SET hashes = substr(hashes, 1, 128) WHERE level = 0 AND idx = 0")
    raw.commit()
    raw.close()
    clock.t += 1
    assert cp.publish_if_due() is None
    assert cp.problem is not None and "rolled back" in cp.problem


def test_the_database_refuses_a_smaller_checkpoint(engines: tuple[Engine, Engine], tmp_path: Path) -> None:
    cp = _checkpointer(engines, Clock(), Signer.generate("ca.example/log"))
    _append(engines[0], 2)
    cp.publish_if_due()
    raw = sqlite3.connect(tmp_path / "v.db")
    with pytest.raises(sqlite3.IntegrityError, match="never shrinks"):
        raw.execute("INSERT INTO tlog_checkpoints VALUES (1, x'00', 'o', 'n', 't', 0)")
    with pytest.raises(sqlite3.IntegrityError, match="append-only"):
        raw.execute("UPDATE tlog_checkpoints SET note = 'x'")
    raw.close()


class FakeSubmitter:
    def __init__(self) -> None:
        self.calls: list[tuple[str, list[bytes]]] = []

    def submit(self, note: str, consistency: Callable[[int, int], Sequence[bytes]]) -> object:
        size = int(note.split("\n")[1])
        self.calls.append((note, list(consistency(1, size)) if size > 1 else []))

        class R:
            pass
        r = R()
        r.note = note + "\u2014 witness.example/w AAAAAAA=\n"  # type: ignore[attr-defined]
        return r


def test_the_stored_note_is_the_submitters_and_the_proof_is_consistent(engines: tuple[Engine, Engine]) -> None:
    fake = FakeSubmitter()
    cp = _checkpointer(engines, Clock(), Signer.generate("ca.example/log"), submitter=fake)
    _append(engines[0], 6)
    made = cp.publish_if_due()
    assert made is not None and made.note.endswith("\u2014 witness.example/w AAAAAAA=\n")
    mem = merkle.MemoryTree()
    with engines[1].connect() as conn:
        for e in repository.iter_entries(conn):
            mem.append(store.leaf_data(e.seq, e.kind, e.certificate_id, e.body_text, e.recorded_at))
    assert fake.calls[0][1] == merkle.consistency_proof(mem, 1, 6)


def test_real_witnesses_cosign_each_new_checkpoint_and_refuse_a_rollback(engines: tuple[Engine, Engine], url: str,
                                                                         tmp_path: Path) -> None:
    signer = Signer.generate("ca.example/log")
    witness = Witness(WitnessStore(tmp_path / "w.db"), load_or_create_key(tmp_path / "w"), [signer.verifier])

    def handler(request: httpx.Request) -> httpx.Response:
        a = witness.add_checkpoint(request.content)
        return httpx.Response(a.status, content=a.body, headers={"content-type": a.content_type})

    configs = parse_witnesses(f"http://w.example {witness.vkey}")
    clock = Clock()
    sub = WitnessSubmitter(configs, client=httpx.Client(transport=httpx.MockTransport(handler)))
    cp = _checkpointer(engines, clock, signer, submitter=sub)
    _append(engines[0], 3)
    backup = tmp_path / "old.db"
    with sqlite3.connect(tmp_path / "v.db") as src, sqlite3.connect(backup) as dst:
        src.backup(dst)
    first = cp.publish_if_due()
    assert first is not None
    _append(engines[0], 4)
    clock.t += 1
    second = cp.publish_if_due()
    assert second is not None and second.size == 7
    opened = open_note(second.note, [signer.verifier, configs[0].verifier])
    assert len(opened.verified) == 2
    # The operator swaps in the copy from size 3 and adds other entries: a fork the witness must refuse.
    old_url = f"sqlite:///{backup}"
    old_engines = (make_engine(old_url), make_engine(old_url, begin="DEFERRED"))
    _append(old_engines[0], 5, tag="forked")  # size 8: larger than the witness's 7, but not an extension of it
    restarted = WitnessSubmitter(configs, client=httpx.Client(transport=httpx.MockTransport(handler)))
    forked = Checkpointer(old_engines[0], old_engines[1], signer, interval_ms=500, clock=clock, submitter=restarted)
    clock.t += 1
    made = forked.publish_if_due()
    assert made is not None and made.size == 8
    assert len(open_note(made.note, [signer.verifier, configs[0].verifier]).verified) == 1  # no cosignature
    assert restarted.refusals_total == 1
