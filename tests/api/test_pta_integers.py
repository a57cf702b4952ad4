"""A request's own PTA holding integers past 2**53 (nanosecond time stamps, as recordings carry them)."""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

from fastapi.testclient import TestClient

from app.certs.canonical import pta_hash


def admit(client: TestClient, auth: Callable[..., dict[str, str]], cases: dict[str, Any], pta_text: str) -> Any:
    req = {**cases["A"]["request"]}
    text = '{"robot_id": "amr-a", "jobs": ' + json.dumps(req["jobs"]) + ', "pta": ' + pta_text + "}"
    return client.post("/v1/admissions", content=text, headers={**auth("fleet"), "Content-Type": "application/json"})


def test_an_integer_time_stamp_past_2_53_is_hashed_as_rfc_8785_reads_it(
        client: TestClient, auth: Callable[..., dict[str, str]], cases: dict[str, Any]) -> None:
    r = admit(client, auth, cases, '{"format": "x", "recorded_at_ns": 1700000000000000000}')
    assert r.status_code == 201, r.text
    same = admit(client, auth, cases, '{"format": "x", "recorded_at_ns": 1700000000000000000.0}')
    assert same.status_code == 201, same.text
    assert r.json()["certificate"]["payload"]["pta"]["hash"] == same.json()["certificate"]["payload"]["pta"]["hash"]
    assert pta_hash({"format": "x", "recorded_at_ns": 1700000000000000000}) == \
        r.json()["certificate"]["payload"]["pta"]["hash"]


def test_an_integer_a_double_cannot_hold_is_refused_naming_the_pta(
        client: TestClient, auth: Callable[..., dict[str, str]], cases: dict[str, Any]) -> None:
    r = admit(client, auth, cases, '{"format": "x", "recorded_at_ns": 9007199254740993}')
    assert r.status_code == 422 and "pta" in r.text and "IEEE doubles" in r.text, r.text
