"""The policy worker on a real SQLite file: ledger order, exactly-once after crashes, the lease, races, timers."""

from __future__ import annotations

import json
import sqlite3
from collections.abc import Iterator
from decimal import Decimal
from pathlib import Path
from typing import Any

import pytest

from app import jsonio
from app.certificates.schemas import AdmissionRequest
from app.certificates.service import Lifecycle
from app.certs.keys import KeyStore
from app.clock import ManualClock
from app.config import Settings
from app.db import make_engine, run, upgrade
from app.errors import InvalidInput
from app.ledger import repository
from app.ledger.core import Ledger
from app.ledger.status import read_status
from app.policy.worker import PolicyWorker

D = Decimal


class Env:
    def __init__(self, path: Path, url: str | None = None) -> None:
        self.path = path
        path.mkdir(parents=True, exist_ok=True)
        self.url = url or f"sqlite:///{path / 'veriros.db'}"
        upgrade(self.url)
        self.engine = make_engine(self.url)
        self.read = make_engine(self.url, begin="DEFERRED")
        self.keystore = KeyStore(path)
        self.keystore.ensure()
        self.clock = ManualClock()          # admission, ingestion, expiry and the worker all read this one
        self.ledger = Ledger(self.engine, self.read, clock=self.clock)
        self.lifecycle = Lifecycle(self.engine, self.read, self.keystore, self.ledger,
                                   Settings(data_dir=path, ca_name="test", max_jobs=10), clock=self.clock)

    def admit(self, robot: str, **extra: Any) -> dict[str, Any]:
        req = {"robot_id": robot, "jobs": [{"id": "leg-1", "release": 0, "wcet": 1, "deadline": 10}], **extra}
        out = self.lifecycle.admit(AdmissionRequest.model_validate(req))
        assert out.decision == "admitted"
        cert: dict[str, Any] = jsonio.loads(jsonio.dumps(out.document))["certificate"]
        return cert

    def post(self, cert: dict[str, Any], tuples: list[dict[str, Any]]) -> Any:
        pta = cert["payload"]["pta"]["hash"]
        cfg = cert["payload"]["bindings"]["config_sha256"]
        full = [{"pta_hash": pta, "config_sha256": cfg, **t} for t in tuples]
        return self.ledger.post_evidence(cert["id"], "robot", cert["payload"]["sub"],
                                         jsonio.loads(jsonio.dumps({"tuples": full})))

    def status(self, cert: dict[str, Any]) -> Any:
        with self.read.connect() as conn:
            return read_status(conn, cert["id"], self.clock.now())

    def worker(self, **kw: Any) -> PolicyWorker:
        kw.setdefault("clock", self.clock)
        return PolicyWorker(self.engine, self.read, listeners=self.ledger.listeners, **kw)

    def snapshot(self) -> tuple[list[Any], list[Any], int]:
        """Everything the worker produced: status rows, its ledger entries (without timestamps), the cursor."""
        with self.read.connect() as conn:
            rows = [tuple(r) for r in run(
                conn, "SELECT certificate_id, status, reason, property_id, since_seq, revoked_seq, state "
                      "FROM certificate_status ORDER BY certificate_id").fetchall()]
            entries = [tuple(r) for r in run(conn, "SELECT kind, certificate_id, body FROM ledger_entries "
                                                   "WHERE kind IN ('status', 'revocation') ORDER BY seq").fetchall()]
            cursor = run(conn, "SELECT cursor FROM policy_worker").fetchone()[0]
        return rows, entries, cursor


def timing(seq: int, robustness: str, t: str | None = None) -> dict[str, Any]:
    return {"seq": seq, "t": D(t or str(seq)), "property_id": "leg_deadlines", "job_id": "leg-1",
            "robustness": D(robustness)}


def prob(seq: int, failures: int, trials: int) -> dict[str, Any]:
    return {"seq": seq, "t": D(seq), "property_id": "perception_fail",
            "counters": {"failures": failures, "trials": trials}}


pytestmark = pytest.mark.both_databases


@pytest.fixture
def env(tmp_path: Path, settings: Settings) -> Iterator[Env]:
    """On the test's database (SQLite, or PostgreSQL for the second run)."""
    e = Env(tmp_path / "a", settings.database_url)
    yield e
    e.ledger.stop()
    e.engine.dispose()
    e.read.dispose()


def test_worker_applies_evidence_in_ledger_order_and_names_the_cause(env: Env) -> None:
    cert = env.admit("r1", policy={"k": 2, "delta_rev_s": 100})
    env.post(cert, [timing(1, "0")])
    res = env.post(cert, [timing(2, "5"), timing(3, "5")])
    assert env.status(cert).evaluated_through == 0
    env.worker().drain()
    st = env.status(cert)
    assert st.status == "valid" and st.evaluated_through >= res.ledger_head.seq
    rows, entries, _ = env.snapshot()
    bodies = [(k, json.loads(b)) for k, _, b in entries]
    assert [(k, b["status"], b["previous"]) for k, b in bodies] == [("status", "degraded", "valid"),
                                                                  ("status", "valid", "degraded")]
    with env.read.connect() as conn:
        evidence = [e for e in repository.read_range(conn, 1, 100) if e.kind == "evidence"]
    assert bodies[0][1]["cause"] == {"kind": "evidence", "seq": evidence[0].seq}
    assert bodies[1][1]["cause"] == {"kind": "evidence", "seq": evidence[2].seq}
    assert bodies[0][1]["detail"]["robustness"] == "0" and bodies[0][1]["detail"]["threshold"] == "4.5"


def test_paper_case_c_through_the_worker(env: Env) -> None:
    cert = env.admit("amr-c", properties={"probabilistic": [{"id": "perception_fail", "bound": D("0.05")}]},
                     policy={"k": 3}, bindings={"config_sha256": "c" * 64})
    w = env.worker()
    seen = []
    for i in range(1, 9):
        res = env.post(cert, [prob(i, 4, 50)])
        w.drain()
        st = env.status(cert)
        assert st.evaluated_through >= res.ledger_head.seq
        seen.append(st.status)
    assert seen == ["degraded"] * 6 + ["revoked"] * 2
    st = env.status(cert)
    assert (st.reason, st.property_id) == ("probabilistic", "perception_fail")


def _scenario(env: Env) -> list[dict[str, Any]]:
    a = env.admit("ra", policy={"k": 2, "delta_rev_s": 3})
    b = env.admit("rb", properties={"probabilistic": [{"id": "perception_fail", "bound": D("0.1")}]},
                  policy={"k": 3})
    c = env.admit("rc", bindings={"config_sha256": "c" * 64})
    seq = {"a": 0, "b": 0, "c": 0}
    pattern_a = ["0", "5", "0", "0", "5", "5", "5", "0", "5", "0", "0"]
    for i in range(len(pattern_a)):
        seq["a"] += 1
        env.post(a, [timing(seq["a"], pattern_a[i], t=str(i))])
        seq["b"] += 1
        env.post(b, [prob(seq["b"], i % 3, 10)])
        if i == 6:
            env.post(c, [{**timing(1, "5"), "config_sha256": "d" * 64}])
    env.post(b, [prob(seq["b"] + k, 0, 40) for k in range(1, 5)])
    return [a, b, c]


def test_statuses_after_crashes_equal_an_uninterrupted_run(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    env_a = Env(tmp_path / "a")
    _scenario(env_a)
    env_b = Env(tmp_path / "b")
    env_b.engine.dispose()
    env_b.read.dispose()
    src = sqlite3.connect(tmp_path / "a" / "veriros.db")
    dst = sqlite3.connect(tmp_path / "b" / "veriros.db")
    src.backup(dst)
    src.close()
    dst.close()
    env_b = Env(tmp_path / "b")

    env_a.worker(batch=3).drain()
    expected = env_a.snapshot()
    assert expected[1], "the scenario must produce status changes"

    # Crash the worker inside its write transaction on every other pass, at different points.
    real_set_cursor, real_append = repository.set_cursor, repository.append
    calls = {"n": 0}

    def flaky_set_cursor(conn: Any, cursor: int) -> None:
        calls["n"] += 1
        if calls["n"] % 2 == 1:
            raise RuntimeError("simulated crash before commit")
        real_set_cursor(conn, cursor)

    def flaky_append(conn: Any, items: Any, recorded_at: str) -> Any:
        out = real_append(conn, items, recorded_at)
        if items and items[0][0] in ("status", "revocation") and calls["n"] % 3 == 0:
            calls["n"] += 1
            raise RuntimeError("simulated crash after appending status entries")
        return out

    monkeypatch.setattr(repository, "set_cursor", flaky_set_cursor)
    monkeypatch.setattr(repository, "append", flaky_append)
    crashes = 0
    for _ in range(500):
        fresh = env_b.worker(batch=3)  # a new process after each crash: only durable state survives
        try:
            fresh.drain(timeout=5)
            break
        except RuntimeError:
            crashes += 1
            fresh.stop()
    assert crashes > 3
    monkeypatch.undo()
    assert env_b.snapshot() == expected
    with env_b.read.connect() as conn:
        assert repository.verify(conn).ok


def test_one_worker_holds_the_lease_and_a_stopped_one_hands_over(env: Env) -> None:
    cert = env.admit("r1")
    w1, w2 = env.worker(lease_s=30), env.worker(lease_s=30)
    env.post(cert, [timing(1, "5")])
    assert w1.run_once().entries > 0
    env.post(cert, [timing(2, "5")])
    assert w2.run_once().entries == 0 and not w2.has_lease()
    w1.stop()
    assert w2.run_once().entries > 0 and w2.has_lease()
    with env.read.connect() as conn:
        assert repository.worker_cursor(conn)[1] == w2.holder


def test_a_lapsed_lease_is_taken_over_and_the_old_holder_is_fenced(env: Env) -> None:
    cert = env.admit("r1")
    w1 = env.worker(lease_s=30)
    w1.run_once()
    later_clock = ManualClock(env.clock.now())
    later = env.worker(lease_s=30, clock=later_clock)
    env.post(cert, [timing(1, "0")])
    assert later.run_once().entries == 0  # w1 holds the lease ...
    later_clock.advance(30)  # ... and has not renewed it for a whole lease period on `later`'s monotonic clock
    assert later.run_once().entries > 0
    env.post(cert, [timing(2, "0")])
    assert w1.has_lease()              # w1's clock has not moved: it still believes it holds the lease ...
    assert w1.run_once().entries == 0  # ... but the write transaction's fence refuses it
    assert not w1.has_lease()
    _, entries, _ = env.snapshot()
    assert len(entries) == 1  # only `later` wrote a status change (degraded at seq of tuple 1)


def test_a_manual_revocation_during_a_pass_wins(env: Env, monkeypatch: pytest.MonkeyPatch) -> None:
    cert = env.admit("r1", policy={"k": 5})
    env.post(cert, [timing(1, "0")])
    real = repository.load_statuses
    fired = {"done": False}

    def load_then_revoke(conn: Any, ids: Any) -> Any:
        out = real(conn, ids)
        if not fired["done"]:
            fired["done"] = True
            assert env.lifecycle.revoke(cert["id"])
        return out

    monkeypatch.setattr(repository, "load_statuses", load_then_revoke)
    env.worker().drain()
    st = env.status(cert)
    assert (st.status, st.reason) == ("revoked", "manual")
    _, entries, _ = env.snapshot()
    # The failing tuple was in the ledger before the revocation: it degrades first (SPEC §7, ledger order).
    assert [(k, json.loads(b)["reason"]) for k, _, b in entries] == [("status", "robustness"),
                                                                      ("revocation", "manual")]


def test_stale_evidence_timer(env: Env) -> None:
    cert = env.admit("r1", policy={"stale_after_s": D("0.2"), "k": 1})
    w = env.worker(timer_every_s=0)
    w.drain()
    assert env.status(cert).status == "valid"
    env.clock.advance(0.25)
    w.run_once()
    st = env.status(cert)
    assert (st.status, st.reason) == ("degraded", "stale_evidence")
    _, entries, _ = env.snapshot()
    assert json.loads(entries[-1][2])["cause"] == {"kind": "timer"}
    env.post(cert, [timing(1, "5")])
    w.drain()
    assert env.status(cert).status == "valid"  # k = 1 ok observation recovers


def test_a_silent_robot_turns_stale_while_others_keep_the_worker_busy(env: Env) -> None:
    silent = env.admit("quiet", policy={"stale_after_s": D("0.2"), "k": 1})
    busy = env.admit("chatty", policy={"stale_after_s": D("0.2"), "k": 1})
    w = env.worker(timer_every_s=0, batch=1)          # one entry a pass: there is always a backlog below
    w.drain()
    env.clock.advance(0.25)
    env.post(busy, [timing(i, "5") for i in range(1, 6)])
    w.run_once()                                       # applies one of chatty's tuples; 4 are still pending
    assert env.status(silent).reason == "stale_evidence"     # the timer did not wait for the backlog
    assert env.status(busy).status == "valid"          # its own unapplied evidence is left to the evidence pass
    w.drain()
    assert env.status(busy).status == "valid"


def test_revoked_certificate_keeps_storing_evidence(env: Env) -> None:
    cert = env.admit("r1")
    assert env.lifecycle.revoke(cert["id"])
    assert not env.lifecycle.revoke(cert["id"])  # already revoked: keeps its reason
    res = env.post(cert, [timing(1, "0"), timing(2, "0"), timing(3, "0")])
    assert res.accepted == 3
    env.worker().drain()
    st = env.status(cert)
    assert (st.status, st.reason) == ("revoked", "manual")
    _, entries, _ = env.snapshot()
    assert len(entries) == 1


def test_thread_loop_wakes_on_append(env: Env) -> None:
    cert = env.admit("r1")
    w = env.worker(poll_s=5).start()
    try:
        res = env.post(cert, [timing(1, "0")])
        assert w.wait_for(res.ledger_head.seq, timeout=3)   # woken by the append, not by its 5 s poll
        assert env.status(cert).status == "degraded"
    finally:
        w.stop()
    with env.read.connect() as conn:
        assert repository.worker_cursor(conn)[1] is None  # released on stop


def test_worker_processes_big_batches_without_losing_order(env: Env) -> None:
    certs = [env.admit(f"r{i}", policy={"k": 1000, "delta_rev_s": 10**6}) for i in range(3)]
    for b in range(5):
        for c in certs:
            env.post(c, [timing(b * 200 + j, "5" if j % 7 else "0") for j in range(200)])
    w = env.worker(batch=700)
    w.drain()
    rows, entries, cursor = env.snapshot()
    with env.read.connect() as conn:
        assert cursor == repository.head(conn).seq
    assert [r[1] for r in rows] == ["degraded"] * 3  # isolated fails: never k in a row, recovery needs 1000 oks
    assert len(entries) == 3
    states = {r[0]: json.loads(r[6]) for r in rows}
    for c in certs:
        assert states[c["id"]]["observations"] == 1000


def test_a_time_beyond_40_decimal_places_is_refused_not_rounded_into_a_revocation(env: Env) -> None:
    # Regression: evidence once had its own number parser without SPEC §1's 40-place bound, so t = 1e-500 was
    # stored, the span t - t_first was rounded to 5, and delta_rev_s = 5 revoked before k failures.
    cert = env.admit("r1", policy={"k": 5, "delta_rev_s": 5})
    with pytest.raises(InvalidInput) as info:
        env.post(cert, [timing(1, "-1", t="1e-500"), timing(2, "-1", t="5")])
    assert info.value.field == "tuples[0].t" and "40 decimal places" in info.value.message
    with env.read.connect() as conn:                   # nothing stored
        assert conn.exec_driver_sql("SELECT COUNT(*) FROM ledger_entries WHERE kind = 'evidence'").scalar() == 0
    # At the bound the span is computed exactly: 5 - 1e-40 < delta_rev_s, and 2 < k failures: not revoked.
    env.post(cert, [timing(1, "-1", t="1e-40"), timing(2, "-1", t="5")])
    w = env.worker()
    w.drain()
    assert env.status(cert).status == "degraded"
    env.post(cert, [timing(3, "-1", t="5.0000000001")])   # now the failing run spans more than 5 s
    w.drain()
    assert env.status(cert).status == "revoked"
