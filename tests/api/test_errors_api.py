"""Every domain error has an HTTP answer; anything unmapped or internal is a 500 with an error id only."""

from __future__ import annotations

import importlib
import json
import pkgutil
from typing import Any

import pytest
from fastapi.testclient import TestClient

import app
from app.api.errors import STATUS, domain_error_response
from app.certs import jws
from app.certs.keys import KeyStoreError
from app.errors import InternalError, VerirosError


def _all_subclasses(cls: type) -> set[type]:
    out: set[type] = set()
    for sub in cls.__subclasses__():
        out |= {sub} | _all_subclasses(sub)
    return out


def _import_every_app_module() -> None:
    for info in pkgutil.walk_packages(app.__path__, "app."):
        importlib.import_module(info.name)


def test_every_veriros_error_subclass_has_an_http_status() -> None:
    _import_every_app_module()
    # the server's own errors: other code in the process (the robot bridge, a test's local class) may subclass
    # VerirosError too, but never reaches this error table
    subclasses = {c for c in _all_subclasses(VerirosError) if c.__module__.split(".")[0] == "app"}
    assert KeyStoreError in subclasses and len(subclasses) >= 10     # the walk found them all, not none
    unmapped = sorted(c.__qualname__ for c in subclasses if not any(k in STATUS for k in c.__mro__))
    assert unmapped == []


def _body(resp: Any) -> dict[str, Any]:
    body: dict[str, Any] = json.loads(bytes(resp.body))
    return body


def test_an_unmapped_error_is_a_500_with_an_error_id_and_no_message() -> None:
    class Unheard(VerirosError):
        code = "unheard"

    resp = domain_error_response(Unheard("/srv/veriros/secret/path went wrong"))
    err = _body(resp)["error"]
    assert resp.status_code == 500 and err["code"] == "internal_error" and len(err["error_id"]) == 32
    assert "/srv" not in json.dumps(err)


def test_internal_errors_keep_their_own_message_and_id() -> None:
    resp = domain_error_response(InternalError("Z3 and the direct algorithm disagree", error_id="e" * 32))
    err = _body(resp)["error"]
    assert (resp.status_code, err["error_id"]) == (500, "e" * 32) and "disagree" in err["message"]


def test_a_key_store_failure_during_admission_names_no_server_path(client: TestClient, auth: Any, cases: Any,
                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    def broken(*_a: Any, **_k: Any) -> str:
        raise KeyStoreError("cannot read /var/lib/veriros/keys/abc.pem: permission denied")

    monkeypatch.setattr(jws, "sign_encoded", broken)
    r = client.post("/v1/admissions", content=json.dumps(cases["A"]["request"]),
                    headers={**auth("fleet"), "Content-Type": "application/json"})
    assert r.status_code == 503 and r.headers["retry-after"]  # keys unavailable: storage unavailable
    err = r.json()["error"]
    assert err["code"] == "key_store_error" and "/var/lib" not in r.text
    assert client.get("/v1/certificates", headers=auth("fleet")).json()["certificates"] == []  # nothing stored
