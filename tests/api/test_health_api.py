"""/readyz named checks, /metrics scraped, unknown query parameters, offline /docs, the access log."""

from __future__ import annotations

import json
import logging
import re
from collections.abc import Iterator
from typing import Any

import pytest
from fastapi.testclient import TestClient
from prometheus_client.parser import text_string_to_metric_families

from app import jsonio
from app.config import Settings
from app.main import create_app


def samples(client: TestClient) -> dict[str, list[Any]]:
    r = client.get("/metrics")
    assert r.status_code == 200
    out: dict[str, list[Any]] = {}
    for fam in text_string_to_metric_families(r.text):
        for s in fam.samples:
            out.setdefault(s.name, []).append(s)
    return out


def value(ss: dict[str, list[Any]], name: str, **labels: str) -> float:
    return sum(s.value for s in ss.get(name, []) if all(s.labels.get(k) == v for k, v in labels.items()))


MISSION = {"robot_id": "amr-1", "jobs": [{"id": "leg-1", "release": 0, "wcet": 1, "deadline": 10}]}
INFEASIBLE = {"robot_id": "amr-1", "jobs": [{"id": "a", "release": 0, "wcet": 5, "deadline": 4}]}


@pytest.mark.both_databases
def test_readyz_passes_with_a_worker_and_names_every_check(client: TestClient) -> None:
    worker = client.app.state.worker  # type: ignore[attr-defined]
    worker.drain()
    r = client.get("/readyz")
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["status"] == "ready" and body["failing"] == []
    assert set(body["checks"]) >= {"database_writable", "signing_key_loaded", "worker_lease"}
    assert body["checks"]["worker_lease"]["lag_entries"] == 0
    assert client.get("/healthz").status_code == 200


@pytest.fixture
def no_worker_client(settings: Settings) -> Iterator[TestClient]:
    with TestClient(create_app(settings, run_worker=False), base_url="http://127.0.0.1") as c:
        yield c


@pytest.mark.both_databases
def test_readyz_is_503_naming_the_worker_when_no_one_holds_the_lease(no_worker_client: TestClient) -> None:
    r = no_worker_client.get("/readyz")
    assert r.status_code == 503
    body = r.json()
    assert body["failing"] == ["worker_lease"] and "lease" in body["checks"]["worker_lease"]["error"]
    assert body["checks"]["database_writable"]["ok"] and body["checks"]["signing_key_loaded"]["ok"]


def test_readyz_names_a_missing_signing_key(client: TestClient, settings: Settings) -> None:
    (settings.data_dir / "keys" / "CURRENT").unlink()
    r = client.get("/readyz")
    assert r.status_code == 503 and "signing_key_loaded" in r.json()["failing"]


@pytest.mark.both_databases
def test_metrics_count_domain_events_by_route_template(client: TestClient, auth: Any) -> None:
    fleet, robot = auth("fleet"), auth("robot", "amr-1")
    r = client.post("/v1/admissions", content=jsonio.dumps(MISSION), headers={**fleet, "Content-Type": "application/json"})
    assert r.status_code == 201
    cert = jsonio.loads(r.content)["certificate"]
    assert client.post("/v1/admissions", content=jsonio.dumps(INFEASIBLE),
                       headers={**fleet, "Content-Type": "application/json"}).status_code == 200
    tup = {"seq": 1, "t": 1, "property_id": "leg_deadlines", "job_id": "leg-1", "robustness": 2,
           "pta_hash": cert["payload"]["pta"]["hash"], "config_sha256": None, "diag": {}}
    path = f"/v1/certificates/{cert['id']}/evidence"
    for _ in range(2):  # the second batch is all duplicates
        assert client.post(path, json={"tuples": [tup]}, headers=robot).status_code == 202
    assert client.post(path, json={"tuples": [{**tup, "robustness": 3}]}, headers=robot).status_code == 409
    assert client.post(f"/v1/certificates/{cert['id']}/revoke", headers=fleet).status_code == 200
    client.app.state.worker.drain()  # type: ignore[attr-defined]
    client.get("/docs")
    client.get(f"/v1/certificates/{cert['id']}", headers=fleet)

    ss = samples(client)
    assert value(ss, "veriros_admissions_total", decision="admitted") == 1
    assert value(ss, "veriros_admissions_total", decision="rejected") == 1
    assert value(ss, "veriros_evidence_tuples_total", result="accepted") == 1
    assert value(ss, "veriros_evidence_tuples_total", result="duplicate") == 1
    assert value(ss, "veriros_evidence_conflicts_total") == 1
    assert value(ss, "veriros_status_changes_total", status="revoked", reason="manual") == 1
    assert value(ss, "veriros_certificates", status="revoked") == 1
    assert value(ss, "veriros_worker_lag_entries") == 0 and value(ss, "veriros_worker_lease_held") == 1
    assert value(ss, "veriros_ledger_head_seq") >= 3
    routes = {s.labels["route"] for s in ss["veriros_http_requests_total"]}
    assert {"/docs", "/v1/certificates/{cert_id}", "/v1/certificates/{cert_id}/evidence"} <= routes
    assert not any(cert["id"] in r for r in routes)
    assert "process_cpu_seconds_total" in ss and "python_info" in ss and "python_gc_objects_collected_total" in ss


def test_unknown_query_parameters_are_422(client: TestClient, auth: Any) -> None:
    fleet = auth("fleet")
    r = client.get("/v1/certificates?robot=amr-07", headers=fleet)
    assert r.status_code == 422 and r.json()["error"]["field"] == "robot"
    assert "robot_id" in r.json()["error"]["message"]
    assert client.get("/v1/certificates?robot_id=amr-07", headers=fleet).status_code == 200
    assert client.get("/v1/revocations?sinse=3").status_code == 422
    assert client.get("/v1/ledger/entries?from=1&limit=5", headers=auth("auditor")).status_code == 200


def test_docs_load_no_external_host(client: TestClient) -> None:
    page = client.get("/docs")
    assert page.status_code == 200
    urls = re.findall(r"""(?:src|href|url)\s*[=:]\s*['"]([^'"]+)['"]""", page.text)
    assert urls and all(u.startswith("/") for u in urls), urls
    assert "//" not in re.sub(r"https?://127\.0\.0\.1", "", " ".join(urls))
    for u in urls:
        if u != "/openapi.json":
            assert client.get(u).status_code == 200, u
    js = client.get("/docs/assets/swagger-ui-bundle.js")
    assert js.status_code == 200 and len(js.content) > 100_000


def test_access_log_has_one_json_line_per_request_without_secrets(client: TestClient, auth: Any,
                                                                  caplog: pytest.LogCaptureFixture) -> None:
    fleet = auth("fleet")
    secret = fleet["Authorization"].split(".")[1]
    with caplog.at_level(logging.INFO, logger="veriros.access"):
        r = client.post("/v1/admissions", content=jsonio.dumps(MISSION),
                        headers={**fleet, "Content-Type": "application/json"})
        cid = jsonio.loads(r.content)["certificate"]["id"]
        client.get(f"/v1/certificates/{cid}/status?x=1")
        client.get("/v1/certificates", headers={"Authorization": "Bearer vr_tk_nope.wrong"})
    lines = [json.loads(rec.getMessage()) for rec in caplog.records if rec.name == "veriros.access"]
    assert [(ln["method"], ln["route"], ln["status"]) for ln in lines] == [
        ("POST", "/v1/admissions", 201), ("GET", "/v1/certificates/{cert_id}/status", 422),
        ("GET", "/v1/certificates", 401)]
    assert lines[0]["token_id"] == fleet["Authorization"].split(".")[0].removeprefix("Bearer vr_")
    assert lines[0]["role"] == "fleet" and lines[1]["certificate_id"] == cid and lines[2]["token_id"] is None
    assert set(lines[0]) == {"time", "method", "route", "status", "duration_ms", "token_id", "role", "certificate_id"}
    text = caplog.text
    assert secret not in text and "amr-1" not in text and "leg-1" not in text
