"""Hostile input: oversized, deep, huge, non-finite, non-UTF-8 and mistyped bodies get a 4xx and change nothing.

Every request here goes through a TestClient that does not re-raise server exceptions, so a crash shows up
as the 500 a real client would see. After each test the database must hold exactly what it held before.
"""

from __future__ import annotations

import socket
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from app import jsonio
from app.config import Settings
from tests.conftest import CASES
from tests.e2e.conftest import Server
from tests.security.support import admit, error_shape_ok, leg_tuple, post_json, snapshot

LIMIT = 256 * 1024
JOBS_OK = '[{"id":"a","release":0,"wcet":1,"deadline":3}]'


@pytest.fixture
def settings(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Settings:
    """The shared `settings`, with the body limit set the way an operator sets it: VERIROS_MAX_BODY_BYTES."""
    monkeypatch.setenv("VERIROS_MAX_BODY_BYTES", str(LIMIT))
    return Settings(data_dir=tmp_path / "data")


@dataclass
class World:
    api: TestClient                 # does not re-raise: a server crash is a 500 here
    fleet: dict[str, str]
    robot: dict[str, str]
    cert: dict[str, Any]
    data_dir: Path
    before: dict[str, Any]

    def paths(self) -> dict[str, str]:
        cid = self.cert["id"]
        return {"admissions": "/v1/admissions", "repairs": "/v1/repairs",
                "evidence": f"/v1/certificates/{cid}/evidence", "revoke": f"/v1/certificates/{cid}/revoke",
                "recertify": f"/v1/certificates/{cid}/recertify"}

    def headers_for(self, name: str) -> dict[str, str]:
        return self.robot if name == "evidence" else self.fleet

    def post(self, name: str, body: bytes | str, content_type: str | None = "application/json",
             **headers: str) -> Any:
        h = {**self.headers_for(name), **headers}
        if content_type is not None:
            h["Content-Type"] = content_type
        return self.api.post(self.paths()[name], content=body.encode() if isinstance(body, str) else body,
                             headers=h)

    def unchanged(self) -> None:
        assert snapshot(self.data_dir) == self.before


@pytest.fixture
def world(client: TestClient, auth: Callable[..., dict[str, str]], settings: Settings) -> Iterator[World]:
    fleet = auth("fleet")
    cert = admit(client, fleet, CASES["A"]["request"])
    r = post_json(client, f"/v1/certificates/{cert['id']}/evidence", {"tuples": [leg_tuple(cert, 1)]},
                  auth("robot", CASES["A"]["request"]["robot_id"]))
    assert r.status_code == 202, r.text
    robot = auth("robot", CASES["A"]["request"]["robot_id"])
    # the worker settles the status row before the snapshot
    assert client.app.state.worker.wait_for(r.json()["ledger_head"]["seq"])  # type: ignore[attr-defined]
    api = TestClient(client.app, base_url="http://127.0.0.1", raise_server_exceptions=False)
    yield World(api, fleet, robot, cert, settings.data_dir, snapshot(settings.data_dir))


def refused(r: Any, *codes: int) -> None:
    """A 4xx (one of `codes` if given) in the SPEC's error shape."""
    assert 400 <= r.status_code < 500, (r.status_code, r.text[:500])
    if codes:
        assert r.status_code in codes, (r.status_code, r.text[:500])
    assert error_shape_ok(r), r.text[:500]
    assert "Traceback" not in r.text


ENDPOINTS = ["admissions", "repairs", "evidence", "revoke", "recertify"]

# ---------------------------------------------------------------------------------------------------- size


def test_the_limit_is_configurable_and_defaults_to_8_mib(settings: Settings, monkeypatch: pytest.MonkeyPatch,
                                                         client: TestClient) -> None:
    assert settings.max_body_bytes == LIMIT
    assert client.app.state.settings.max_body_bytes == LIMIT  # type: ignore[attr-defined]
    monkeypatch.delenv("VERIROS_MAX_BODY_BYTES")
    assert Settings().max_body_bytes == 8 * 1024 * 1024


@pytest.mark.parametrize("name", ENDPOINTS)
def test_a_declared_oversized_body_is_413_before_anything_parses_it(world: World, name: str,
                                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    parsed: list[int] = []
    real_loads = jsonio.loads

    def spy(data: Any) -> Any:
        parsed.append(len(data))
        return real_loads(data)

    monkeypatch.setattr(jsonio, "loads", spy)
    r = world.post(name, b"x" * (LIMIT + 1))          # not even JSON: a parser would have said 422
    refused(r, 413)
    assert r.json()["error"]["code"] == "payload_too_large"
    assert parsed == []
    world.unchanged()


@pytest.mark.parametrize("name", ["admissions", "evidence"])
def test_a_streamed_oversized_body_without_length_is_413(world: World, name: str) -> None:
    def chunks() -> Iterator[bytes]:
        yield b'{"robot_id": "r", "jobs": ' + JOBS_OK.encode() + b', "mission_id": "'
        for _ in range(LIMIT // 4096 + 2):
            yield b"y" * 4096
        yield b'"}'

    r = world.api.post(world.paths()[name], content=chunks(),
                       headers={**world.headers_for(name), "Content-Type": "application/json"})
    refused(r, 413)
    world.unchanged()


def test_a_body_exactly_at_the_limit_is_parsed(world: World) -> None:
    body = ('{"robot_id": "r", "jobs": ' + JOBS_OK + "}").encode()
    body = body[:-1] + b" " * (LIMIT - len(body)) + b"}"
    assert len(body) == LIMIT
    r = world.post("admissions", body)
    assert r.status_code == 201, r.text[:300]


def test_a_real_server_refuses_a_huge_declared_length_without_reading_it(tmp_path: Path) -> None:
    """Against `veriros serve`: Content-Length of 1 GiB, no body sent → 413 at once, connection not held open."""
    srv = Server(tmp_path / "ca", env={"VERIROS_MAX_BODY_BYTES": str(LIMIT)}).start()
    try:
        fleet = srv.token("fleet")
        with socket.create_connection(("127.0.0.1", srv.port), timeout=10) as s:
            s.sendall(b"POST /v1/admissions HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
                      b"Authorization: Bearer " + fleet.encode() + b"\r\nContent-Length: 1073741824\r\n\r\n")
            # No body byte is sent: nothing unread on the server side, so closing cannot reset the connection.
            started = time.monotonic()
            head = b""
            while b"payload_too_large" not in head and time.monotonic() - started < 10:
                try:
                    chunk = s.recv(65536)  # the status line and the JSON body may come in separate segments
                except ConnectionResetError:
                    break
                if not chunk:
                    break
                head += chunk
            assert time.monotonic() - started < 10, "the server waited for a body it was going to refuse"
        assert head.startswith(b"HTTP/1.1 413"), head[:300]
        assert b'"payload_too_large"' in head
        with srv.client(fleet) as c:
            r = c.post("/v1/admissions", content=b" " * (LIMIT + 1), headers={"Content-Type": "application/json"})
            assert r.status_code == 413 and error_shape_ok(r)
            assert c.get("/v1/certificates").json()["certificates"] == []
        assert "Traceback" not in srv.log_path.read_text()
    finally:
        srv.stop()


# ---------------------------------------------------------------------------------------------------- nesting


def nested_object(depth: int) -> str:
    return '{"a":' * depth + "1" + "}" * depth


def nested_array(depth: int) -> str:
    return "[" * depth + "]" * depth


@pytest.mark.parametrize("name", ENDPOINTS)
def test_a_deeply_nested_body_is_4xx(world: World, name: str) -> None:
    for depth in (1000, 20000):
        refused(world.post(name, nested_array(depth)), 422)
        refused(world.post(name, nested_object(depth)), 422)
    world.unchanged()


@pytest.mark.parametrize("value", [nested_object(65), nested_object(900), "{\"a\":" + nested_array(900) + "}"])
def test_a_deep_pta_is_422_naming_it(world: World, value: str) -> None:
    r = world.post("admissions", '{"robot_id":"r","jobs":' + JOBS_OK + ',"pta":' + value + "}")
    refused(r, 422)
    assert r.json()["error"].get("field") == "pta" or "nested too deeply" in r.json()["error"]["message"]
    world.unchanged()


@pytest.mark.parametrize("depth", [500, 900])
def test_a_deep_diag_is_4xx(world: World, depth: int) -> None:
    t = jsonio.dumps(leg_tuple(world.cert, 50))[:-1] + ',"diag":{"x":' + nested_array(depth) + "}}"
    refused(world.post("evidence", '{"tuples":[' + t + "]}"))
    world.unchanged()


# ---------------------------------------------------------------------------------------------------- numbers


def admission_with(field: str, text: str) -> str:
    job = {"id": "a", "release": "0", "wcet": "1", "deadline": "3"}
    job[field] = text
    return ('{"robot_id":"r","jobs":[{"id":"a","release":%(release)s,"wcet":%(wcet)s,"deadline":%(deadline)s}]}'
            % job)


HUGE = ["1e999999", "-1e999999", "1" + "0" * 12, "9" * 4000, "1" + "0" * 400 + ".5", "1234567890.123456789",
        "0.1234567890123456789", "1e12", "999999999999.9999999"]


@pytest.mark.parametrize("field", ["release", "wcet", "deadline"])
def test_huge_or_too_precise_numbers_are_422_naming_the_field(world: World, field: str) -> None:
    for text in HUGE:
        r = world.post("admissions", admission_with(field, text))
        refused(r, 422)
        assert r.json()["error"]["field"] == f"jobs[0].{field}", (text, r.text)
    world.unchanged()


def test_an_integer_of_5000_digits_is_422_naming_the_field(world: World) -> None:
    r = world.post("admissions", admission_with("wcet", "9" * 5000))
    refused(r, 422)
    assert r.json()["error"]["field"] == "jobs[0].wcet", r.text[:300]


@pytest.mark.parametrize("field", ["release", "wcet", "deadline"])
def test_non_finite_and_non_json_numbers_are_4xx(world: World, field: str) -> None:
    for text in ("NaN", "Infinity", "-Infinity", "nan", "inf", "1e", "0x10", "01", "+1", ".5", "1.", "--1", "1_000"):
        refused(world.post("admissions", admission_with(field, text)), 422)
        refused(world.post("repairs", admission_with(field, text).replace('"robot_id":"r",', "")), 422)
    world.unchanged()


def test_bad_numbers_in_evidence_are_422(world: World) -> None:
    for field, text in [("t", "NaN"), ("t", "Infinity"), ("robustness", "-Infinity"), ("robustness", "1e999999"),
                        ("t", "9" * 5000), ("seq", "1e3"), ("seq", "18446744073709551616"), ("seq", "-1"),
                        ("seq", "1.5"), ("robustness", "1.0000000000000000001"), ("t", "-0.5")]:
        tup = leg_tuple(world.cert, 77)
        tup[field] = jsonio.RawJSON(text)
        refused(world.post("evidence", '{"tuples":[' + jsonio.dumps(tup) + "]}"), 422)
    world.unchanged()


def test_bad_query_values_are_422(world: World, auth: Callable[..., dict[str, str]]) -> None:
    auditor = auth("auditor")
    for query in ("/v1/certificates?limit=abc", "/v1/certificates?limit=-1", "/v1/certificates?limit=1e3",
                  "/v1/certificates?limit=100000000000000000000", "/v1/certificates?cursor=%ff",
                  "/v1/certificates?status=bogus", "/v1/certificates?robot_id=" + "x" * 200,
                  "/v1/ledger/entries?from=0", "/v1/ledger/entries?limit=1e3", "/v1/ledger/entries?from=NaN",
                  "/v1/revocations?since=-1", "/v1/revocations?limit=0", "/v1/revocations?since=Infinity"):
        refused(world.api.get(query, headers=auditor), 422)


def test_cursors_beyond_sqlite_integers_are_4xx(world: World, auth: Callable[..., dict[str, str]]) -> None:
    auditor = auth("auditor")
    for query in ("/v1/revocations?since=99999999999999999999999", "/v1/ledger/entries?from=99999999999999999999999",
                  "/v1/revocations?limit=99999999999999999999999"):
        refused(world.api.get(query, headers=auditor))


def test_a_feasible_mission_with_a_long_derived_min_slack_is_admitted(world: World) -> None:
    r = world.post("admissions", '{"robot_id":"r","jobs":[{"id":"a","release":0,"wcet":1e-20,"deadline":1},'
                                 '{"id":"b","release":0,"wcet":1,"deadline":3}]}')
    assert r.status_code == 201, r.text[:300]


@pytest.mark.parametrize("name", ["admissions", "repairs", "recertify"])
def test_a_tiny_exponent_is_not_a_server_error(world: World, name: str) -> None:
    jobs = '[{"id":"a","release":0,"wcet":1e-5000,"deadline":3},{"id":"b","release":0,"wcet":5,"deadline":1}]'
    body = {"admissions": '{"robot_id":"r","jobs":' + jobs + "}", "repairs": '{"jobs":' + jobs + "}",
            "recertify": '{"jobs":' + jobs + "}"}[name]
    r = world.post(name, body)
    assert r.status_code < 500, r.text[:300]
    world.unchanged()


def test_an_extreme_gamma_is_not_a_server_error(world: World) -> None:
    r = world.post("admissions", '{"robot_id":"r","jobs":' + JOBS_OK +
                   ',"properties":{"probabilistic":[{"id":"p","bound":0.5,"gamma":1e-600}]}}')
    assert r.status_code < 500, r.text[:300]
    world.unchanged()


# ---------------------------------------------------------------------------------------------------- text


@pytest.mark.parametrize("name", ENDPOINTS)
def test_non_utf8_bodies_are_422(world: World, name: str) -> None:
    for body in (b"\xff\xfe{}", b'{"robot_id":"\xc0\xaf","jobs":[]}', b'{"robot_id":"caf\xe9"}',
                 '{"robot_id":"r"}'.encode("utf-16"), b"\xed\xa0\x80", b"\x00" * 16):
        refused(world.post(name, body), 422)
    world.unchanged()


@pytest.mark.parametrize("body", ['{"robot_id":"\\ud800","jobs":' + JOBS_OK + "}",
                                  '{"robot_id":"r","jobs":[{"id":"\\udfff","release":0,"wcet":1,"deadline":3}]}',
                                  '{"robot_id":"r","mission_id":"x\\ud800","jobs":' + JOBS_OK + "}"])
def test_lone_surrogates_in_named_fields_are_422(world: World, body: str) -> None:
    refused(world.post("admissions", body), 422)
    world.unchanged()


@pytest.mark.parametrize("extra", [',"pta":{"\\ud800":1}', ',"bindings":{"event_map":{"\\ud800":"x"}}'])
def test_lone_surrogates_in_pta_and_event_map_are_4xx(world: World, extra: str) -> None:
    refused(world.post("admissions", '{"robot_id":"r","jobs":' + JOBS_OK + extra + "}"))
    world.unchanged()


def test_a_lone_surrogate_in_a_diag_key_is_4xx(world: World) -> None:
    t = jsonio.dumps(leg_tuple(world.cert, 60))[:-1] + ',"diag":{"\\ud800":1}}'
    refused(world.post("evidence", '{"tuples":[' + t + "]}"))
    world.unchanged()


def test_a_lone_surrogate_in_a_revoke_comment_is_4xx(world: World) -> None:
    refused(world.post("revoke", '{"comment":"\\ud800"}'))
    world.unchanged()


def test_a_lone_surrogate_in_evidence_strings_is_4xx(world: World) -> None:
    for field in ("config_sha256", "job_id", "property_id", "pta_hash"):
        tup = leg_tuple(world.cert, 61)
        tup[field] = jsonio.RawJSON('"\\ud800"')
        refused(world.post("evidence", '{"tuples":[' + jsonio.dumps(tup) + "]}"))
    world.unchanged()


# ---------------------------------------------------------------------------------------------------- types


@pytest.mark.parametrize("name", ENDPOINTS)
def test_wrong_content_types_are_415(world: World, name: str) -> None:
    body = {"admissions": '{"robot_id":"r","jobs":' + JOBS_OK + "}", "repairs": '{"jobs":' + JOBS_OK + "}",
            "evidence": '{"tuples":[' + jsonio.dumps(leg_tuple(world.cert, 90)) + "]}",
            "revoke": "{}", "recertify": "{}"}[name]
    for ctype in (None, "text/plain", "application/x-www-form-urlencoded", "multipart/form-data; boundary=x",
                  "application/xml", "application/jsonx", "text/json", "*/*"):
        r = world.post(name, body, content_type=ctype)
        refused(r, 415)
        assert r.json()["error"]["code"] == "unsupported_media_type"
    world.unchanged()


def test_json_with_a_charset_parameter_is_accepted(world: World) -> None:
    r = world.post("admissions", '{"robot_id":"r","jobs":' + JOBS_OK + "}", content_type="application/json; "
                   "charset=utf-8")
    assert r.status_code == 201, r.text


SHAPES: dict[str, list[str]] = {
    "admissions": ["null", "[]", '"x"', "1", "", '{"robot_id":"r","jobs":' + JOBS_OK + ",}", "{'robot_id':'r'}",
                   '{"robot_id":"r","jobs":' + JOBS_OK + "} trailing", '{"robot_id":1,"jobs":[]}',
                   '{"robot_id":"r","jobs":[{"id":"a","release":true,"wcet":1,"deadline":3}]}',
                   '{"robot_id":"r","jobs":[{"id":"a","release":"0","wcet":1,"deadline":3}]}',
                   '{"robot_id":"r","jobs":' + JOBS_OK + ',"unknown":1}'],
    "repairs": ["[]", "{}", '{"jobs":{}}'],
    "evidence": ["[]", "{}", '{"tuples":{}}', '{"tuples":[1]}', '{"tuples":[null]}', '{"tuples":[]}'],
    "revoke": ["[]", '{"comment":1}', '{"x":1}'],
    "recertify": ["[]", '{"jobs":[]}', '{"jobs":null,"x":1}'],
}


@pytest.mark.parametrize("name", ENDPOINTS)
def test_wrongly_shaped_json_is_422(world: World, name: str) -> None:
    for body in SHAPES[name]:
        refused(world.post(name, body), 422)
    world.unchanged()


def test_duplicate_keys_are_refused(world: World) -> None:
    r = world.post("admissions", '{"robot_id":"amr-a","jobs":' + JOBS_OK + ',"robot_id":"amr-evil"}')
    refused(r, 422)
    world.unchanged()


def test_unknown_methods_and_paths_are_4xx_in_the_error_shape(world: World) -> None:
    for method, path, status in [
        ("PUT", "/v1/admissions", 405), ("DELETE", "/v1/certificates/{id}", 405), ("PATCH", "/v1/ledger/head", 405),
        ("GET", "/v1/admissions", 405), ("GET", "/v1/nothing-here", 404), ("GET", "/v1/certificates/{id}/nope", 404),
        ("GET", "/v1/certificates/..%2f..%2fetc%2fpasswd", 404), ("GET", "/v1/certificates/%00", 404),
        ("GET", "/v1/certificates/%ff%fe", 404), ("GET", "/v1/certificates/" + "x" * 8000, 404),
        ("GET", "/v1/certificates/" + "x" * 8000 + "/status", 404), ("GET", "/v1/certificates/%ED%A0%80/status", 404),
    ]:
        r = world.api.request(method, path.replace("{id}", world.cert["id"]), headers=world.fleet)
        refused(r, status)
    world.unchanged()


@pytest.mark.parametrize("key", ["x" * 256, "x" * 100000])
def test_bad_idempotency_keys_are_422(world: World, key: str) -> None:
    r = world.post("admissions", '{"robot_id":"r","jobs":' + JOBS_OK + "}", **{"Idempotency-Key": key})
    refused(r, 422)
    world.unchanged()


def test_many_jobs_over_the_configured_maximum_are_422(world: World, client: TestClient) -> None:
    client.app.state.settings.max_jobs = 50  # type: ignore[attr-defined]
    jobs = ",".join(f'{{"id":"j{i}","release":0,"wcet":0.01,"deadline":100}}' for i in range(51))
    refused(world.post("admissions", '{"robot_id":"r","jobs":[' + jobs + "]}"), 422)
    world.unchanged()
