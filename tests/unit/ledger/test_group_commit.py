"""Group commit: the batches of one transaction are judged one by one and appended as one run (both databases)."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from datetime import datetime, timezone
from typing import Any

import pytest
from sqlalchemy.engine import Engine

from app.config import Settings
from app.db import make_engine, run
from app.errors import Conflict
from app.ledger import repository
from app.ledger.evidence import PreparedTuple
from app.ledger.facts import CertMeta
from app.ledger.hashing import canonical_body
from app.ledger.ingest import Batch, GroupCommitter, store_batches
from app.policy.rules import CertificatePolicy

pytestmark = pytest.mark.both_databases
T = "2026-12-16T12:00:00.000000Z"
ACTOR = {"role": "robot", "robot_id": "r1", "token_id": "tok_1"}


@pytest.fixture
def engine(settings: Settings) -> Iterator[Engine]:
    e = make_engine(settings.database_url)
    yield e
    e.dispose()


def _meta(cid: str) -> CertMeta:
    when = datetime(2026, 1, 1, tzinfo=timezone.utc)
    policy = CertificatePolicy.from_payload({"properties": {"timing": [], "probabilistic": []}, "policy": {},
                                             "bindings": {}})
    return CertMeta(cid, "r1", "sha256:" + "a" * 64, None, when, when, policy, {}, {})


def _tuple(seq: int, value: str = "a") -> PreparedTuple:
    return PreparedTuple(seq, canonical_body({"seq": seq, "v": value}))


def _job(cid: str, *tuples: PreparedTuple) -> Batch:
    return Batch(_meta(cid), list(tuples), ACTOR)


def _stored(engine: Engine) -> set[tuple[str, int]]:
    with engine.connect() as conn:
        return {(r[0], int(r[1])) for r in run(conn, "SELECT certificate_id, robot_seq FROM evidence_index")}


def _outcome(job: Batch) -> Any:
    if job.error is not None:
        return type(job.error).__name__
    assert job.result is not None
    return (job.result.accepted, job.result.duplicates)


def test_batches_of_one_group_see_what_earlier_batches_of_the_group_accepted(engine: Engine) -> None:
    with engine.connect() as conn, conn.begin():
        store_batches(conn, [_job("c1", _tuple(1))], T)  # stored before: found by the database lookup
    jobs = [
        _job("c1", _tuple(1), _tuple(2), _tuple(3)),        # 1 a retry of the stored one
        _job("c1", _tuple(3), _tuple(4)),                   # 3 accepted by the batch before: a duplicate
        _job("c1", _tuple(5), _tuple(2, "other")),          # 2 taken with other content: refused whole
        _job("c1", _tuple(5, "mine"), _tuple(5, "mine")),   # 5 free again (the refused batch stored nothing)
        _job("c2", _tuple(1), _tuple(2)),                   # another certificate's seqs are its own
        _job("c2", _tuple(2, "other")),                     # refused against the batch before in the group
    ]
    with engine.connect() as conn, conn.begin():
        store_batches(conn, jobs, T)
    assert [_outcome(j) for j in jobs] == [(2, 1), (1, 1), "Conflict", (1, 1), (2, 0), "Conflict"]
    assert isinstance(jobs[2].error, Conflict) and jobs[2].error.field == "tuples[1].seq"
    assert _stored(engine) == {("c1", s) for s in range(1, 6)} | {("c2", 1), ("c2", 2)}
    with engine.connect() as conn:
        assert repository.verify(conn).to_dict() == {"ok": True, "entries": 7, "first_bad_seq": None}
        # the accepted tuples in batch order, after the earlier entry; each batch's head is its own last entry
        entries = repository.read_range(conn, 1, 100)
    assert [(e.certificate_id, e.body["seq"], e.body["v"]) for e in entries] == [
        ("c1", 1, "a"), ("c1", 2, "a"), ("c1", 3, "a"), ("c1", 4, "a"), ("c1", 5, "mine"), ("c2", 1, "a"),
        ("c2", 2, "a")]
    assert [j.result.ledger_head.seq for j in jobs if j.result] == [3, 4, 5, 7]
    assert all(e.body["actor"] == ACTOR for e in entries)


def test_a_group_of_only_retries_appends_nothing_and_answers_the_head(engine: Engine) -> None:
    with engine.connect() as conn, conn.begin():
        store_batches(conn, [_job("c1", _tuple(1), _tuple(2))], T)
    jobs = [_job("c1", _tuple(2)), _job("c1", _tuple(1), _tuple(2))]
    with engine.connect() as conn, conn.begin():
        store_batches(conn, jobs, T)
        head = repository.head(conn)
    assert [_outcome(j) for j in jobs] == [(0, 1), (0, 2)]
    assert head.seq == 2 and all(j.result is not None and j.result.ledger_head == head for j in jobs)


def _three_batches_queued_behind_another_writer(committer: GroupCommitter, settings: Settings) -> list[Any]:
    """Three one-tuple batches submitted while another connection's write transaction holds the lock, so all
    three queue (the leader for the lock, the others for it) before any commits; their results."""
    other = make_engine(settings.database_url)
    results: list[Any] = []
    try:
        with other.connect() as holder, holder.begin():
            threads = [threading.Thread(target=lambda i=i: results.append(
                committer.submit(_meta(f"c{i}"), [_tuple(1)], ACTOR))) for i in range(3)]
            for t in threads:
                t.start()
            deadline = time.monotonic() + 10
            while committer.queued < 3:
                assert time.monotonic() < deadline, "the batches did not queue"
                time.sleep(0.01)
        for t in threads:
            t.join(10)
    finally:
        other.dispose()
    return results


def test_batches_that_arrive_while_another_writer_holds_the_lock_join_one_transaction(
        engine: Engine, settings: Settings) -> None:
    committer = GroupCommitter(engine)
    results = _three_batches_queued_behind_another_writer(committer, settings)
    assert sorted(r.accepted for r in results) == [1, 1, 1]
    assert (committer.commits, committer.batches) == (1, 3)
    assert _stored(engine) == {("c0", 1), ("c1", 1), ("c2", 1)}


@pytest.mark.parametrize("limit", ["MAX_GROUP", "MAX_GROUP_BYTES"])
def test_a_full_group_leaves_the_rest_for_the_next_transaction(engine: Engine, settings: Settings,
                                                               limit: str) -> None:
    committer = GroupCommitter(engine)
    setattr(committer, limit, 2 if limit == "MAX_GROUP" else 2 * Batch(_meta("c"), [_tuple(1)], ACTOR).size)
    results = _three_batches_queued_behind_another_writer(committer, settings)
    assert sorted(r.accepted for r in results) == [1, 1, 1]
    assert (committer.commits, committer.batches) == (2, 3)
    assert _stored(engine) == {("c0", 1), ("c1", 1), ("c2", 1)}
