"""Offline checks of certificates and signed documents (app/certs/verify.py): claims, witness, hashes, freshness."""

from __future__ import annotations

import copy
import time
from decimal import Decimal
from typing import Any

import pytest

from app.certs import (
    TYP_CERT,
    TYP_LEDGER_HEAD,
    TYP_REVOCATIONS,
    TYP_STATUS,
    KeyStore,
    derive_pta,
    jobset_sha256,
    pta_hash,
    sign,
    verify_any,
    verify_certificate,
    verify_signed_document,
)
from app.errors import VerificationFailed
from app.gate.model import JobSet

D = Decimal
NOW = 1765650000




# -- certificates ---------------------------------------------------------------------------------------

CASE_A_JOBS = [("leg-1", "0", "3.6", "6"), ("leg-2", "4", "2.0", "11"), ("leg-3", "8", "3.0", "14")]


def case_a_payload() -> dict[str, Any]:
    """The paper's case A as SPEC §5 lays out a certificate, built by hand (EDF: 0-3.6, 4-6, 8-11)."""
    jobs = JobSet.from_tuples(CASE_A_JOBS).jobs
    return {
        "iss": "veriros-ca-test",
        "sub": "amr-a",
        "jti": "cert-a",
        "iat": NOW,
        "exp": NOW + 86400,
        "format": "veriros.admission-certificate/v1",
        "mission_id": "case-a",
        "pta": {"hash": pta_hash(derive_pta(jobs, None))},
        "properties": {
            "schedulability": {
                "feasible": True,
                "min_slack": D("2.4"),
                "jobs": [
                    {
                        "id": "leg-1",
                        "release": 0,
                        "wcet": D("3.6"),
                        "deadline": 6,
                        "finish": D("3.6"),
                        "slack": D("2.4"),
                        "wcet_margin": D("2.4"),
                    },
                    {
                        "id": "leg-2",
                        "release": 4,
                        "wcet": D("2.0"),
                        "deadline": 11,
                        "finish": 6,
                        "slack": 5,
                        "wcet_margin": 5,
                    },
                    {
                        "id": "leg-3",
                        "release": 8,
                        "wcet": 3,
                        "deadline": 14,
                        "finish": 11,
                        "slack": 3,
                        "wcet_margin": 3,
                    },
                ],
                "schedule": [
                    {"job": "leg-1", "start": 0, "end": D("3.6")},
                    {"job": "leg-2", "start": 4, "end": 6},
                    {"job": "leg-3", "start": 8, "end": 11},
                ],
            },
            "timing": [
                {
                    "id": "leg_deadlines",
                    "kind": "deadlines",
                    "jobs": ["leg-1", "leg-2", "leg-3"],
                    "min_slack": D("2.4"),
                    "alpha": D("0.5"),
                }
            ],
            "probabilistic": [],
        },
        "bindings": {"config_sha256": "a1" * 32, "jobset_sha256": jobset_sha256(jobs), "event_map": {}},
        "policy": {"alpha": D("0.5"), "k": 3, "delta_rev_s": D("5.0"), "gamma": D("0.05"), "prob_test": "significant"},
        "provenance": {
            "tool": "veriros",
            "version": "0.1.0",
            "solver": "z3 4.13",
            "encoding": "witness",
            "smt_sha256": "0" * 64,
            "cert_quality": "exact",
            "wcet_method": "measured",
            "check_ms": 3.1,
        },
    }


def test_case_a_certificate_verifies(store: KeyStore) -> None:
    token = sign(case_a_payload(), typ=TYP_CERT, keystore=store)
    summary = verify_certificate(token, store.jwks(), now=NOW + 10)
    assert summary["ok"] is True and summary["kind"] == "certificate"
    assert (summary["certificate_id"], summary["sub"], summary["jobs"], summary["pieces"]) == ("cert-a", "amr-a", 3, 3)
    assert summary["min_slack"] == D("2.4") and summary["cert_quality"] == "exact"
    assert summary["kid"] == store.current()[0]
    assert verify_any(token, store.jwks(), now=NOW + 10)["certificate_id"] == "cert-a"
    with pytest.raises(VerificationFailed, match="expired"):
        verify_certificate(token, store.jwks(), now=NOW + 86400)


def test_preempted_schedule_verifies(store: KeyStore) -> None:
    # b (deadline 3) preempts a (deadline 10) at 1; zero-wcet c finishes at its release with no piece.
    jobs = JobSet.from_tuples([("a", "0", "2", "10"), ("b", "1", "1", "3"), ("c", "5", "0", "5")]).jobs
    p = case_a_payload()
    s = p["properties"]["schedulability"]
    s["jobs"] = [
        {"id": "a", "release": 0, "wcet": 2, "deadline": 10, "finish": 3, "slack": 7},
        {"id": "b", "release": 1, "wcet": 1, "deadline": 3, "finish": 2, "slack": 1},
        {"id": "c", "release": 5, "wcet": 0, "deadline": 5, "finish": 5, "slack": 0},
    ]
    s["schedule"] = [
        {"job": "a", "start": 0, "end": 1},
        {"job": "b", "start": 1, "end": 2},
        {"job": "a", "start": 2, "end": 3},
    ]
    s["min_slack"] = 0
    p["properties"]["timing"] = [
        {"id": "leg_deadlines", "kind": "deadlines", "min_slack": 0},
        {"id": "ab", "kind": "deadlines", "jobs": ["a", "b"], "min_slack": 1},
        {"id": "speed", "kind": "stl", "stl": "always(speed <= 1.5)", "min_slack": D("0.2")},
    ]
    p["bindings"]["jobset_sha256"] = jobset_sha256(jobs)
    summary = verify_certificate(sign(p, typ=TYP_CERT, keystore=store), store.jwks(), now=NOW)
    assert summary["min_slack"] == 0 and summary["pieces"] == 3


def _mutated(path: list[Any], value: Any) -> dict[str, Any]:
    p = case_a_payload()
    target: Any = p
    for key in path[:-1]:
        target = target[key]
    if value is _DELETE:
        del target[path[-1]]
    else:
        target[path[-1]] = value
    return p


_DELETE = object()
_S = ["properties", "schedulability"]


@pytest.mark.parametrize(
    "path, value, message",
    [
        # the schedule is wrong
        ([*_S, "schedule", 1], {"job": "leg-2", "start": D("3.5"), "end": D("5.5")}, "outside the job's window"),
        ([*_S, "schedule", 0], {"job": "leg-1", "start": 0, "end": D("4.5")}, "pieces overlap"),
        ([*_S, "schedule", 0], {"job": "leg-1", "start": 0, "end": D("3.5")}, "short of its wcet 3.6"),
        ([*_S, "schedule", 2], {"job": "leg-3", "start": 8, "end": D("13.5")}, "more than its wcet 3"),
        ([*_S, "schedule", 2], {"job": "leg-3", "start": 12, "end": 15}, "outside the job's window"),
        ([*_S, "schedule", 2], {"job": "leg-9", "start": 8, "end": 11}, "unknown job 'leg-9'"),
        ([*_S, "schedule", 2], {"job": "leg-3", "start": 11, "end": 8}, "start 11 is not before end 8"),
        ([*_S, "schedule", 2], {"job": "leg-3", "start": "8", "end": 11}, "must be a number"),
        ([*_S, "schedule", 2], _DELETE, "gets 0 of processor time, short of its wcet 3"),
        # reported per-job results disagree with the pieces
        ([*_S, "jobs", 0, "finish"], D("3.7"), "finish 3.7 but its pieces end at 3.6"),
        ([*_S, "jobs", 1, "slack"], D("4.9"), "slack 4.9 but deadline - finish is 5"),
        ([*_S, "min_slack"], 3, "min_slack 3 but the least job slack is 2.4"),
        (["properties", "timing", 0, "min_slack"], 3, "timing property 'leg_deadlines': min_slack 3"),
        ([*_S, "feasible"], False, "feasible is not true"),
        # the job list no longer matches its binding
        ([*_S, "jobs", 2, "wcet"], D("3.01"), "jobset_sha256 mismatch"),
        (["bindings", "jobset_sha256"], "f" * 64, "jobset_sha256 mismatch"),
        (["bindings", "jobset_sha256"], "F" * 64, "64 lowercase hex"),
        # claims
        (["format"], "veriros.admission-certificate/v2", "format"),
        (["jti"], _DELETE, "jti is missing"),
        (["iss"], "", "iss is missing"),
        (["exp"], _DELETE, "exp is missing"),
        (["iat"], NOW + 10**6, "iat .* is after exp"),
        (["pta", "hash"], "md5:abc", "pta.hash"),
    ],
)
def test_wrong_certificates_fail(store: KeyStore, path: list[Any], value: Any, message: str) -> None:
    token = sign(_mutated(path, value), typ=TYP_CERT, keystore=store)
    with pytest.raises(VerificationFailed, match=message):
        verify_certificate(token, store.jwks(), now=NOW + 10)


def test_certificate_checks_need_the_cert_typ(store: KeyStore) -> None:
    token = sign(case_a_payload(), typ=TYP_STATUS, keystore=store)
    with pytest.raises(VerificationFailed, match="wrong typ"):
        verify_certificate(token, store.jwks(), now=NOW)


def test_exact_boundaries_in_the_schedule(store: KeyStore) -> None:
    # 0.1 + 0.2 fills a window of length 0.3 exactly: pieces touch, nothing overlaps, slack 0.
    jobs = JobSet.from_tuples([("x", "0", "0.1", "0.3"), ("y", "0", "0.2", "0.3")]).jobs
    p = case_a_payload()
    s = p["properties"]["schedulability"]
    s["jobs"] = [
        {"id": "x", "release": 0, "wcet": D("0.1"), "deadline": D("0.3"), "finish": D("0.1"), "slack": D("0.2")},
        {"id": "y", "release": 0, "wcet": D("0.2"), "deadline": D("0.3"), "finish": D("0.3"), "slack": 0},
    ]
    s["schedule"] = [{"job": "x", "start": 0, "end": D("0.1")}, {"job": "y", "start": D("0.1"), "end": D("0.3")}]
    s["min_slack"] = 0
    p["properties"]["timing"] = [{"id": "leg_deadlines", "kind": "deadlines", "min_slack": 0}]
    p["bindings"]["jobset_sha256"] = jobset_sha256(jobs)
    assert verify_certificate(sign(p, typ=TYP_CERT, keystore=store), store.jwks(), now=NOW)["min_slack"] == 0
    bad = copy.deepcopy(p)
    bad["properties"]["schedulability"]["schedule"][1]["start"] = D("0.09999999999999999999")
    bad["properties"]["schedulability"]["schedule"][1]["end"] = D("0.29999999999999999999")
    with pytest.raises(VerificationFailed, match="pieces overlap"):
        verify_certificate(sign(bad, typ=TYP_CERT, keystore=store), store.jwks(), now=NOW)


def test_absurdly_fine_schedule_values_fail_instead_of_rounding(store: KeyStore) -> None:
    p = case_a_payload()
    p["properties"]["schedulability"]["schedule"][0]["end"] = D("3.5" + "9" * 999)  # 3.6 - 1e-1000
    with pytest.raises(VerificationFailed, match="could not be done exactly"):
        verify_certificate(sign(p, typ=TYP_CERT, keystore=store), store.jwks(), now=NOW)


def test_large_certificate_verifies_quickly(store: KeyStore) -> None:
    n = 20000
    rows = [(f"leg-{i}", str(D(i) * 2), "1.000000001", str(D(i) * 2 + 3)) for i in range(n)]
    jobs = JobSet.from_tuples(rows).jobs
    p = case_a_payload()
    s = p["properties"]["schedulability"]
    s["jobs"] = [
        {
            "id": j.id,
            "release": j.release,
            "wcet": j.wcet,
            "deadline": j.deadline,
            "finish": j.release + j.wcet,
            "slack": j.deadline - j.release - j.wcet,
        }
        for j in jobs
    ]
    s["schedule"] = [{"job": j.id, "start": j.release, "end": j.release + j.wcet} for j in jobs]
    s["min_slack"] = D("1.999999999")
    p["properties"]["timing"] = [{"id": "leg_deadlines", "kind": "deadlines", "min_slack": D("1.999999999")}]
    p["bindings"]["jobset_sha256"] = jobset_sha256(jobs)
    t0 = time.perf_counter()
    token = sign(p, typ=TYP_CERT, keystore=store)
    summary = verify_certificate(token, store.jwks(), now=NOW)
    assert summary["jobs"] == n and time.perf_counter() - t0 < 20


# -- status, revocation list, ledger head ---------------------------------------------------------------


def test_signed_documents_verify_and_next_update_is_enforced(store: KeyStore) -> None:
    status = {
        "certificate_id": "cert-a",
        "status": "valid",
        "reason": None,
        "property_id": None,
        "since": "2025-12-13T18:20:00Z",
        "evaluated_through": 7,
        "produced_at": "2025-12-13T18:20:00Z",
        "next_update": "2025-12-13T18:21:00Z",
    }
    token = sign(status, typ=TYP_STATUS, keystore=store)
    got = verify_signed_document(token, store.jwks(), now=NOW + 59)
    assert (got["kind"], got["status"], got["certificate_id"]) == ("status", "valid", "cert-a")
    assert verify_any(token, store.jwks(), now=NOW + 59)["kind"] == "status"
    with pytest.raises(VerificationFailed, match="status is stale: next_update 2025-12-13T18:21:00Z has passed"):
        verify_signed_document(token, store.jwks(), now=NOW + 60)

    revocations = {
        "revocations": [
            {"certificate_id": "c", "reason": "manual", "revoked_at": "2025-12-13T18:00:00Z", "ledger_seq": 3}
        ],
        "next_since": 3,
        "produced_at": NOW,
        "next_update": NOW + 60,
    }
    token = sign(revocations, typ=TYP_REVOCATIONS, keystore=store)
    assert verify_signed_document(token, store.jwks(), now=NOW)["revocations"] == 1
    with pytest.raises(VerificationFailed, match="revocations is stale"):
        verify_any(token, store.jwks(), now=NOW + 61)
    missing = sign({"revocations": []}, typ=TYP_REVOCATIONS, keystore=store)
    with pytest.raises(VerificationFailed, match="next_update is missing"):
        verify_signed_document(missing, store.jwks(), now=NOW)

    head = sign({"seq": 12, "hash": "ab" * 32}, typ=TYP_LEDGER_HEAD, keystore=store)
    got = verify_any(head, store.jwks(), now=NOW)
    assert (got["kind"], got["seq"], got["hash"]) == ("ledger_head", 12, "ab" * 32)
    with pytest.raises(VerificationFailed, match="ledger head: hash"):
        verify_signed_document(sign({"seq": 1, "hash": "x"}, typ=TYP_LEDGER_HEAD, keystore=store), store.jwks())


def test_signed_document_rejects_certificates_and_naive_times(store: KeyStore) -> None:
    cert = sign(case_a_payload(), typ=TYP_CERT, keystore=store)
    with pytest.raises(VerificationFailed, match="is a certificate"):
        verify_signed_document(cert, store.jwks(), now=NOW)
    naive = sign(
        {"certificate_id": "c", "status": "valid", "next_update": "2025-12-13T18:21:00"}, typ=TYP_STATUS, keystore=store
    )
    with pytest.raises(VerificationFailed, match="no time zone"):
        verify_signed_document(naive, store.jwks(), now=NOW)
