"""A large admission through the API: Z3 confirms the witness in parts, listed in the provenance (SPEC §3, §17)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from typing import Any

import pytest
from fastapi.testclient import TestClient

from app import jsonio
from app.gate import parallel, witness


def mission(n: int) -> dict[str, Any]:
    return {"robot_id": "r1", "jobs": [{"id": f"leg-{i}", "release": 3 * (i // 2), "wcet": 1,
                                        "deadline": 3 * (i // 2) + 4} for i in range(n)]}


def post(client: TestClient, body: Any, headers: dict[str, str]) -> Any:
    return client.post("/v1/admissions", content=json.dumps(body),
                       headers={**headers, "Content-Type": "application/json"})


def test_the_certificate_lists_the_parts_and_smt_returns_what_z3_answered(client: TestClient, auth: Any) -> None:
    fleet = auth("fleet")
    r = post(client, mission(witness.SPLIT_MIN_JOBS + 500), fleet)
    assert r.status_code == 201, r.text[:300]
    prov = jsonio.loads(r.content)["certificate"]["payload"]["provenance"]
    assert prov["cert_quality"] == "exact" and prov["encoding"] == "witness"
    assert "best_effort_reason" not in prov
    parts = prov["smt_parts"]
    assert len(parts) >= 2 and all(p["answer"] == "sat" for p in parts)
    cert_id = jsonio.loads(r.content)["certificate"]["id"]
    smt = client.get(f"/v1/certificates/{cert_id}/smt", headers=fleet).content
    assert hashlib.sha256(smt).hexdigest() == prov["smt_sha256"]
    for p in parts:
        assert hashlib.sha256(smt[p["offset"]:p["offset"] + p["length"]]).hexdigest() == p["sha256"]
    assert sum(p["length"] for p in parts) == len(smt)


def test_a_small_admission_has_one_part(client: TestClient, auth: Any, cases: Any) -> None:
    r = post(client, cases["A"]["request"], auth("fleet"))
    prov = jsonio.loads(r.content)["certificate"]["payload"]["provenance"]
    [part] = prov["smt_parts"]
    assert part["sha256"] == prov["smt_sha256"] and part["offset"] == 0


def test_a_disagreement_in_one_part_is_500_and_stores_nothing(client: TestClient, auth: Any,
                                                              monkeypatch: pytest.MonkeyPatch) -> None:
    fleet = auth("fleet")
    real = witness.check_part

    def lying(spec: witness.PartSpec, timeout_ms: int) -> witness.PartResult:
        res = real(spec, timeout_ms)
        return dataclasses.replace(res, answer="unsat") if spec.index == spec.count - 1 else res

    parallel.stop()  # in-process, where the patch applies
    monkeypatch.setattr(parallel, "check_part", lying)
    r = post(client, mission(witness.SPLIT_MIN_JOBS + 500), fleet)
    assert r.status_code == 500
    err = r.json()["error"]
    assert err["code"] == "internal_error" and err.get("error_id")
    assert "Traceback" not in r.text
    assert client.get("/v1/certificates", headers=fleet).json()["certificates"] == []


def test_unknown_in_one_part_is_best_effort_with_the_reason(client: TestClient, auth: Any,
                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    real = witness.check_part

    def late(spec: witness.PartSpec, timeout_ms: int) -> witness.PartResult:
        res = real(spec, timeout_ms)
        return dataclasses.replace(res, answer="unknown") if spec.index == 0 else res

    parallel.stop()
    monkeypatch.setattr(parallel, "check_part", late)
    r = post(client, mission(witness.SPLIT_MIN_JOBS + 500), auth("fleet"))
    assert r.status_code == 201
    prov = jsonio.loads(r.content)["certificate"]["payload"]["provenance"]
    assert prov["cert_quality"] == "best_effort"
    assert prov["best_effort_reason"].startswith("Z3 did not answer part(s) 1 of")
    assert prov["smt_parts"][0]["answer"] == "unknown"
