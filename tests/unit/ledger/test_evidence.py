"""Evidence bodies: posted tuples validated into the exact RFC 8785 text the ledger stores."""

from __future__ import annotations

import json
from datetime import datetime, timezone
from decimal import Decimal
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.errors import Conflict, InvalidInput
from app.ledger import evidence, facts, hashing
from app.ledger.hashing import (
    canonical_body,
    diag_value,
)
from app.policy.rules import CertificatePolicy

D = Decimal
T = "2025-12-13T12:00:00.000000Z"


# ---------------------------------------------------------------------------------------------------- evidence bodies


def _meta(kinds: dict[str, str], jobs: dict[str, frozenset[str]] | None = None) -> facts.CertMeta:
    when = datetime(2025, 1, 1, tzinfo=timezone.utc)
    payload = {"properties": {"timing": [{"id": k, "kind": v, "min_slack": D(1)} for k, v in kinds.items()
                                         if v != "probabilistic"],
                              "probabilistic": [{"id": k, "bound": D("0.05")} for k, v in kinds.items()
                                                if v == "probabilistic"]}, "policy": {}, "bindings": {}}
    return facts.CertMeta("cert_x", "r1", "sha256:" + "a" * 64, None, when, when,
                            CertificatePolicy.from_payload(payload), kinds, jobs or {})


META = _meta({"leg_deadlines": "deadlines", "speed": "stl", "perception": "probabilistic"},
             {"leg_deadlines": frozenset({"leg-1", "légs ✓"})})
decimals = st.decimals(min_value=D("-999999999999"), max_value=D("999999999999"), allow_nan=False,
                       allow_infinity=False, places=6)


@st.composite
def posted_tuples(draw: Any) -> dict[str, Any]:
    kind = draw(st.sampled_from(["leg_deadlines", "speed", "perception"]))
    tup: dict[str, Any] = {"seq": draw(st.integers(0, 2**53 - 1)), "t": abs(draw(decimals)), "property_id": kind,
                           "pta_hash": META.pta_hash}
    if kind == "perception":
        n = draw(st.integers(0, 10**6))
        tup["counters"] = {"failures": draw(st.integers(0, n)), "trials": n}
    else:
        tup["robustness"] = draw(decimals)
    if kind == "leg_deadlines":
        tup["job_id"] = draw(st.sampled_from(["leg-1", "légs ✓"]))
    if draw(st.booleans()):
        tup["config_sha256"] = draw(st.none() | st.text(min_size=1, max_size=64))
    if draw(st.booleans()):
        tup["diag"] = draw(st.dictionaries(st.text(max_size=5), st.integers() | st.text(max_size=5) | decimals,
                                           max_size=3))
    return tup


@settings(max_examples=300, deadline=None)
@given(tup=posted_tuples())
def test_prepared_body_is_the_canonical_json_of_the_exact_tuple(tup: dict[str, Any]) -> None:
    try:
        prepared = evidence.prepare_tuple(META, tup, "tuples[0]")
    except InvalidInput as exc:  # only the documented refusals: lone surrogates in strings
        assert "surrogate" in exc.message or "string" in exc.message
        return
    doc = dict(tup)
    doc["t"] = hashing.exact_text(D(tup["t"]))
    if "robustness" in doc:
        doc["robustness"] = hashing.exact_text(D(tup["robustness"]))
    if "diag" in doc:
        doc["diag"] = diag_value(doc["diag"])
    assert prepared.body_text == canonical_body(doc)
    assert prepared.robot_seq == tup["seq"]
    back = json.loads(evidence.evidence_line(prepared.body_text, 5, T))
    assert back["ledger_seq"] == 5 and back["received_at"] == T and back["seq"] == tup["seq"]


def _tuple(**kw: Any) -> dict[str, Any]:
    base: dict[str, Any] = {"seq": 1, "t": D("1.5"), "property_id": "leg_deadlines", "job_id": "leg-1",
                            "robustness": D("2.4"), "pta_hash": META.pta_hash}
    base.update(kw)
    return {k: v for k, v in base.items() if v is not ...}


@pytest.mark.parametrize("tup,field", [
    (_tuple(seq=-1), "seq"), (_tuple(seq=True), "seq"), (_tuple(seq=D("1.5")), "seq"), (_tuple(seq=...), "seq"),
    (_tuple(t="1.5"), "t"), (_tuple(t=D(-1)), "t"), (_tuple(t=D("1E12")), "t"), (_tuple(t=...), "t"),
    (_tuple(t=D("1.0000000000000000001")), "t"), (_tuple(robustness=...), "robustness"),
    (_tuple(robustness=None), "robustness"), (_tuple(job_id=...), "job_id"), (_tuple(job_id="leg-9"), "job_id"),
    (_tuple(property_id="nope"), "property_id"), (_tuple(property_id=...), "property_id"),
    (_tuple(counters={"failures": 0, "trials": 1}), "counters"), (_tuple(extra=1), "extra"),
    (_tuple(diag=[1]), "diag"), (_tuple(config_sha256=5), "config_sha256"), (_tuple(pta_hash=None), "pta_hash"),
    (_tuple(property_id="perception", robustness=..., job_id=..., counters={"failures": 2, "trials": 1}), "counters"),
    (_tuple(property_id="perception", robustness=..., job_id=..., counters={"failures": 0}), "counters"),
    (_tuple(property_id="perception", job_id=..., counters={"failures": 0, "trials": 1}), "robustness"),
])
def test_malformed_tuples_are_422_naming_the_field(tup: dict[str, Any], field: str) -> None:
    with pytest.raises(InvalidInput) as info:
        evidence.prepare_tuple(META, tup, "tuples[0]")
    assert info.value.field is not None and info.value.field.startswith(f"tuples[0].{field}")


def test_foreign_pta_hash_is_a_conflict() -> None:
    with pytest.raises(Conflict, match="PTA"):
        evidence.prepare_tuple(META, _tuple(pta_hash="sha256:" + "b" * 64), "tuples[0]")


def test_request_shape() -> None:
    with pytest.raises(InvalidInput, match="1 to 1000"):
        evidence.prepare_evidence(META, {"tuples": []})
    with pytest.raises(InvalidInput, match="1 to 1000"):
        evidence.prepare_evidence(META, {"tuples": [_tuple(seq=i) for i in range(1001)]})
    with pytest.raises(InvalidInput, match="unknown"):
        evidence.prepare_evidence(META, {"tuples": [_tuple()], "more": 1})
    with pytest.raises(InvalidInput, match="object"):
        evidence.prepare_evidence(META, [_tuple()])
    assert len(evidence.prepare_evidence(META, {"tuples": [_tuple(seq=i) for i in range(1000)]})) == 1000


def test_numbers_are_checked_by_the_request_rules_so_1e_500_is_refused_not_rounded() -> None:
    # evidence once had its own number parser without SPEC §1's 40-place bound (see tests/unit/policy/test_worker)
    with pytest.raises(InvalidInput) as info:
        evidence.prepare_tuple(META, {"seq": 1, "t": D("1e-500"), "property_id": "speed", "robustness": D(0),
                                      "pta_hash": META.pta_hash}, "tuples[0]")
    assert info.value.field == "tuples[0].t" and "40 decimal places" in info.value.message
    with pytest.raises(InvalidInput, match="significant digits") as info:
        evidence.prepare_tuple(META, {"seq": 1, "t": D(1), "property_id": "speed",
                                      "robustness": D("1.234567890123456789"), "pta_hash": META.pta_hash},
                               "tuples[0]")
    assert info.value.field == "tuples[0].robustness"
    ok = evidence.prepare_tuple(META, {"seq": 1, "t": D("1e-40"), "property_id": "speed", "robustness": D("-0"),
                                       "pta_hash": META.pta_hash}, "tuples[0]")
    assert '"t":"0.' + "0" * 39 + '1"' in ok.body_text and '"robustness":"0"' in ok.body_text
