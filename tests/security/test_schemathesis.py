"""Property-based fuzzing from the service's own /openapi.json (schemathesis), in-process through the ASGI app.

Per operation a bounded number of examples (VERIROS_FUZZ_EXAMPLES, default 25), valid and invalid ones.
Checks: no 5xx, responses conform to the documented schema (status codes, content types, bodies), and every
error is `{"error": {"code", "message"}}`. Calls authenticate as admin (robots post evidence), and half the
certificate ids are real ones, so the fuzzer gets past 401/404 into the handlers.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from schemathesis import Case, GenerationMode
from schemathesis.checks import CheckContext
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from app.config import Settings
from app.main import create_app
from tests.conftest import CASES
from tests.security.support import admit, leg_tuple, post_json

EXAMPLES = int(os.environ.get("VERIROS_FUZZ_EXAMPLES", "25"))
ROBOT = CASES["A"]["request"]["robot_id"]


def no_server_error(ctx: CheckContext, response: Any, case: Case) -> bool | None:
    """SPEC §3: the only 5xx the API may answer are 500 on a gate disagreement and 503; neither may happen here."""
    if response.status_code >= 500:
        raise AssertionError(f"server error {response.status_code}: {response.text[:500]}")
    return None


def error_shape(ctx: CheckContext, response: Any, case: Case) -> bool | None:
    """Every 4xx/5xx body is {"error": {"code": str, "message": str}}."""
    if response.status_code >= 400:
        try:
            err = json.loads(response.content).get("error")
        except (ValueError, AttributeError):
            err = None
        assert isinstance(err, dict) and isinstance(err.get("code"), str) and isinstance(err.get("message"), str), \
            f"error body not in the SPEC shape: {response.content[:300]!r}"
    return None


CHECKS = [no_server_error, error_shape, status_code_conformance, content_type_conformance,
          response_schema_conformance]


class Fixture:
    def __init__(self, client: TestClient, headers: dict[str, str], robot: dict[str, str], cert_id: str) -> None:
        self.api = TestClient(client.app, base_url="http://127.0.0.1", raise_server_exceptions=False)
        self.headers = headers
        self.robot = robot
        self.cert_id = cert_id


@pytest.fixture
def fuzz(client: TestClient, auth: Callable[..., dict[str, str]]) -> Fixture:
    admin = auth("admin")
    cert = admit(client, admin, CASES["A"]["request"])
    robot = auth("robot", ROBOT)
    assert post_json(client, f"/v1/certificates/{cert['id']}/evidence", {"tuples": [leg_tuple(cert, 1)]},
                     robot).status_code == 202
    return Fixture(client, admin, robot, cert["id"])


def _operations() -> dict[str, Any]:
    """The operations of the app's own OpenAPI document (FastAPI builds it without starting the app)."""
    raw = create_app(Settings(data_dir=Path("unused-never-started"))).openapi()
    loaded = schemathesis.openapi.from_dict(raw)
    return {op.label: op for op in (r.ok() for r in loaded.get_all_operations())}


OPERATIONS = _operations()

# Known findings, reported to the lead; strict, so each turns red the moment it is fixed and the mark can go.
KNOWN: dict[str, str] = {}


def _params() -> list[Any]:
    return [pytest.param(label, marks=pytest.mark.xfail(strict=True, reason=KNOWN[label])) if label in KNOWN
            else label for label in sorted(OPERATIONS)]


@pytest.mark.parametrize("label", _params())
def test_the_api_holds_its_own_schema(label: str, fuzz: Fixture) -> None:
    op = OPERATIONS[label]
    cases = st.one_of(op.as_strategy(generation_mode=GenerationMode.POSITIVE),
                      op.as_strategy(generation_mode=GenerationMode.NEGATIVE))

    @given(case=cases, real_id=st.booleans())
    @settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None,
              suppress_health_check=list(HealthCheck))
    def run(case: Case, real_id: bool) -> None:
        if real_id and case.path_parameters and "cert_id" in case.path_parameters:
            case.path_parameters["cert_id"] = fuzz.cert_id
        evidence_post = case.method.upper() == "POST" and case.path.endswith("/evidence")
        kwargs = case.as_transport_kwargs(base_url="http://127.0.0.1",
                                          headers=fuzz.robot if evidence_post else fuzz.headers)
        for unused in ("timeout", "allow_redirects", "verify", "cookies"):  # the API takes no cookies
            kwargs.pop(unused, None)
        if isinstance(kwargs.get("data"), (bytes, str)):  # requests-style raw body → httpx's `content`
            kwargs["content"] = kwargs.pop("data")
        response = fuzz.api.request(**kwargs)
        case.validate_response(response, checks=CHECKS)

    run()
