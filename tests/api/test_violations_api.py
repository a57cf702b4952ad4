"""Violations on the wire (SPEC §17): at most 1 000 job ids per violated window, with the total."""

from __future__ import annotations

import json
import re
from typing import Any

import pytest
from fastapi.testclient import TestClient

from app import jsonio

pytestmark = pytest.mark.both_databases


def post(client: TestClient, body: Any, headers: dict[str, str]) -> Any:
    return client.post("/v1/admissions", content=json.dumps(body),
                       headers={**headers, "Content-Type": "application/json"})


def test_a_violation_lists_at_most_1000_jobs_in_request_order(client: TestClient, auth: Any) -> None:
    # 1 500 unit jobs in [0, 1000]: one violated window holding all of them; an irreducible core of 1 001.
    jobs = [{"id": f"j{i:04d}", "release": 0, "wcet": 1, "deadline": 1000} for i in range(1500)]
    r = post(client, {"robot_id": "r1", "jobs": jobs}, auth("fleet"))
    assert r.status_code == 200, r.text[:300]
    body = jsonio.loads(r.content)
    [v] = body["violations"]
    assert v["jobs"] == [f"j{i:04d}" for i in range(1000)]
    assert v["jobs_total"] == 1500 and v["jobs_truncated"] is True
    assert (v["t1"], v["t2"], v["demand"], v["length"], v["deficit"]) == (0, 1000, 1500, 1000, 500)
    # the core and the SMT instance still name every job that matters
    core = body["unsat_core"]["jobs"]
    assert len(core) == 1001 and "jobs_truncated" not in body["unsat_core"]
    named = set(re.findall(r'^; job_\d+ "(j\d{4})"$', body["smt2"], flags=re.M))
    assert named == set(core)


def test_a_short_violation_is_complete(client: TestClient, auth: Any, cases: Any) -> None:
    r = post(client, cases["B"]["request"], auth("fleet"))
    body = jsonio.loads(r.content)
    v = body["violations"][0]
    assert v["jobs_total"] == len(v["jobs"]) == 4 and v["jobs_truncated"] is False


def test_openapi_documents_the_cap(client: TestClient) -> None:
    schemas = client.get("/openapi.json").json()["components"]["schemas"]
    violation = schemas["ViolationOut"]["properties"]
    assert {"jobs", "jobs_total", "jobs_truncated"} <= set(violation)
    rejected = schemas["RejectedResponse"]["properties"]["violations"]
    assert rejected["items"]["$ref"].endswith("/ViolationOut")
