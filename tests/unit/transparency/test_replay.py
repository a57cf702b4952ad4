"""The policy replay on its own: the real CA's entries, fed whole, with entries left out, or with forged ones."""

from __future__ import annotations

import json
from datetime import datetime, timedelta, timezone
from decimal import Decimal
from typing import Any

import pytest

from app.certs.jws import TYP_CERT, verify_token
from app.ledger.hashing import LedgerEntry, canonical_body, format_recorded_at, ledger_value
from app.policy import rules, worker
from app.transparency.replay import BadEntry, PolicyReplay, observation
from tests.unit.transparency.staticlog import CA


def payloads(ca: CA) -> Any:
    jwks = ca.client.get("/.well-known/jwks.json").json()

    def get(cid: str, want: str) -> Any:
        r = ca.client.get(f"/v1/certificates/{cid}", headers={"Authorization": f"Bearer {ca.auditor}"})
        return verify_token(r.json()["jws"], jwks, typ=TYP_CERT).payload
    return get


def feed(replay: PolicyReplay, entries: list[dict[str, Any]]) -> None:
    for e in entries:
        replay.feed(e["seq"], e["kind"], e["certificate_id"], canonical_body(e["body"]), e["recorded_at"])


def find(ca: CA, kind: str, **body: Any) -> dict[str, Any]:
    return next(e for e in ca.entries if e["kind"] == kind and all(e["body"].get(k) == v for k, v in body.items()))


def test_every_change_of_the_real_ca_is_re_derived(ca: CA) -> None:
    replay = PolicyReplay(payloads(ca))
    feed(replay, ca.entries)
    s = replay.finish()
    assert s.confirmed == sum(e["kind"] in ("status", "revocation") for e in ca.entries)
    assert s.evidence == sum(e["kind"] == "evidence" for e in ca.entries) and s.pending == []


def test_a_skipped_change_is_named_by_the_next_change_of_that_certificate(ca: CA) -> None:
    degraded = find(ca, "status", status="degraded")
    replay = PolicyReplay(payloads(ca))
    later = next(e for e in ca.entries if e["seq"] > degraded["seq"] and e["kind"] == "status"
                 and e["certificate_id"] == degraded["certificate_id"])
    with pytest.raises(BadEntry, match=f"caused by evidence seq {degraded['body']['cause']['seq']} is missing") as info:
        feed(replay, [e for e in ca.entries if e is not degraded])
    assert info.value.seq == later["seq"]


def test_a_change_left_out_before_newer_answered_evidence_is_missing_at_the_end(ca: CA) -> None:
    revoked = find(ca, "revocation", reason="robustness")
    replay = PolicyReplay(payloads(ca))
    feed(replay, [e for e in ca.entries if e is not revoked])
    with pytest.raises(BadEntry, match="is missing from the log") as info:
        replay.finish()
    assert info.value.seq == revoked["body"]["cause"]["seq"]


def test_a_recertify_revocation_needs_the_successors_admission(ca: CA) -> None:
    superseded = find(ca, "revocation", reason="superseded")
    successor = find(ca, "admission", supersedes=superseded["certificate_id"])
    with pytest.raises(BadEntry, match="whose admission .* is not in the log before it") as info:
        feed(PolicyReplay(payloads(ca)), [e for e in ca.entries if e is not successor])
    assert info.value.seq == superseded["seq"]


def test_a_manual_revocation_must_start_from_the_recorded_status(ca: CA) -> None:
    manual = find(ca, "revocation", reason="manual")
    forged = {**manual, "body": {**manual["body"], "previous": "valid"}}  # it was degraded
    with pytest.raises(BadEntry, match="differs from what the policy rules produce") as info:
        feed(PolicyReplay(payloads(ca)), [forged if e is manual else e for e in ca.entries])
    assert info.value.seq == manual["seq"]


@pytest.mark.parametrize(("entry", "message"), [
    ({"seq": 1, "kind": "gossip", "certificate_id": None, "body": {}}, "unknown entry kind"),
    ({"seq": 1, "kind": "evidence", "certificate_id": "cert_x", "body": {}}, "never admitted"),
    ({"seq": 1, "kind": "status", "certificate_id": "cert_x", "body": {}}, "never admitted"),
])
def test_entries_without_a_place_in_the_history_are_bad(ca: CA, entry: dict[str, Any], message: str) -> None:
    with pytest.raises(BadEntry, match=message):
        feed(PolicyReplay(payloads(ca)), [{**entry, "recorded_at": "2026-01-01T00:00:00.000000Z"}])


def test_a_second_admission_of_the_same_certificate_is_bad(ca: CA) -> None:
    first = ca.entries[0]
    with pytest.raises(BadEntry, match="admitted a second time"):
        feed(PolicyReplay(payloads(ca)), [first, {**first, "seq": 2}])


@pytest.mark.parametrize("with_time", [False, True])
def test_the_replay_reads_evidence_exactly_as_the_worker_does(ca: CA, with_time: bool) -> None:
    for e in ca.entries:
        if e["kind"] == "evidence":
            text = canonical_body(e["body"])
            mine = observation(e["seq"], json.loads(text), e["recorded_at"], with_time=with_time)
            theirs = worker.observation(LedgerEntry(e["seq"], "evidence", e["certificate_id"], text,
                                                    e["recorded_at"], e["hash"]), with_time=with_time)
            assert mine == theirs


# ------------------------------------------------------------------------------------------------ the timer

def test_stale_evidence_changes_must_be_the_timers(ca: CA) -> None:
    admission = ca.entries[0]
    real = payloads(ca)(admission["certificate_id"], "")
    payload = {**real, "policy": {**real["policy"], "stale_after_s": Decimal(30)}}
    issued = datetime(2026, 12, 1, tzinfo=timezone.utc)
    body = {**admission["body"], "issued_at": format_recorded_at(issued)}
    policy = rules.CertificatePolicy.from_payload(payload)
    fired = issued + timedelta(seconds=31, microseconds=250)
    _, tr = rules.check_stale(policy, rules.initial_state(issued), fired)
    assert tr is not None
    timer = {"seq": 2, "kind": "status", "certificate_id": admission["certificate_id"],
             "body": json.loads(canonical_body(ledger_value(tr.body()))), "recorded_at": format_recorded_at(fired)}
    entries = [{**admission, "body": body}, timer]
    replay = PolicyReplay(lambda cid, sha: payload)
    feed(replay, entries)
    assert replay.finish().confirmed == 1
    early = {**timer, "recorded_at": format_recorded_at(issued + timedelta(seconds=10))}
    with pytest.raises(BadEntry, match="the stale-evidence timer changes nothing"):
        feed(PolicyReplay(lambda cid, sha: payload), [{**admission, "body": body}, early])
    wrong = {**timer, "body": {**timer["body"], "detail": {**timer["body"]["detail"], "idle_s": "99"}}}
    with pytest.raises(BadEntry, match="differs"):
        feed(PolicyReplay(lambda cid, sha: payload), [{**admission, "body": body}, wrong])
