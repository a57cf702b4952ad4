"""The dashboard over HTTP (ASGI, no browser): sessions, roles, CSRF, errors on the page, every page renders."""

from __future__ import annotations

import copy
import re
from collections.abc import Callable
from typing import Any

import pytest
from fastapi.testclient import TestClient

from app.ui.auth import SESSION_COOKIE, SIGNIN_COOKIE, csrf_for

Client = TestClient


def sign_in(client: Client, token: str) -> Any:
    page = client.get("/ui/signin")
    nonce = re.search(r'name="nonce" value="([^"]+)"', page.text)
    assert nonce is not None
    return client.post("/ui/signin", data={"token": token, "nonce": nonce.group(1), "next": "/ui/certificates"},
                       follow_redirects=False)


def admit(client: Client, auth: Callable[..., dict[str, str]], case: dict[str, Any]) -> str:
    r = client.post("/v1/admissions", json=case["request"], headers=auth("fleet"))
    assert r.status_code == 201, r.text
    cid: str = r.json()["certificate"]["id"]
    return cid


@pytest.fixture
def fleet(client: Client, make_token: Callable[..., str]) -> str:
    token = make_token("fleet")
    assert sign_in(client, token).status_code == 303
    return token


def test_signin_sets_a_strict_httponly_cookie_and_signout_clears_it(client: Client,
                                                                    make_token: Callable[..., str]) -> None:
    assert client.get("/ui/certificates", follow_redirects=False).headers["location"].startswith("/ui/signin")
    r = sign_in(client, make_token("auditor"))
    assert r.status_code == 303 and r.headers["location"] == "/ui/certificates"
    cookie = [v for k, v in r.headers.multi_items() if k == "set-cookie" and v.startswith(SESSION_COOKIE)][0]
    assert "HttpOnly" in cookie and "SameSite=strict" in cookie and "Path=/ui" in cookie
    assert "Secure" not in cookie  # plain HTTP here; set when served over TLS
    page = client.get("/ui/certificates")
    assert page.status_code == 200 and "Sign out" in page.text and "Check &amp; repair" not in page.text
    csrf = re.search(r'name="csrf" value="([0-9a-f]{64})"', page.text)
    assert csrf is not None
    out = client.post("/ui/signout", data={"csrf": csrf.group(1)}, follow_redirects=False)
    assert out.status_code == 303
    assert client.get("/ui/certificates", follow_redirects=False).status_code == 303


@pytest.mark.parametrize("role,status,needle", [("robot", 403, "robot token cannot sign in"),
                                                ("bogus", 401, "unknown or revoked")])
def test_signin_refuses_robot_and_unknown_tokens(client: Client, make_token: Callable[..., str], role: str,
                                                 status: int, needle: str) -> None:
    token = make_token("robot", "amr-1") if role == "robot" else "vr_tk_nope.secret"
    r = sign_in(client, token)
    assert r.status_code == status and needle in r.text
    assert SESSION_COOKIE not in r.cookies


def test_signin_without_the_form_nonce_is_refused(client: Client, make_token: Callable[..., str]) -> None:
    client.get("/ui/signin")
    r = client.post("/ui/signin", data={"token": make_token("fleet"), "nonce": "forged"}, follow_redirects=False)
    assert r.status_code == 403 and SESSION_COOKIE not in r.cookies
    assert client.cookies.get(SIGNIN_COOKIE)


def test_signin_does_not_redirect_off_site(client: Client, make_token: Callable[..., str]) -> None:
    page = client.get("/ui/signin?next=//evil.example/x")
    nonce = re.search(r'name="nonce" value="([^"]+)"', page.text).group(1)  # type: ignore[union-attr]
    r = client.post("/ui/signin", data={"token": make_token("fleet"), "nonce": nonce, "next": "//evil.example/x"},
                    follow_redirects=False)
    assert r.headers["location"] == "/ui/certificates"


def test_certificate_page_draws_the_witness(client: Client, fleet: str, auth: Callable[..., dict[str, str]],
                                            cases: dict[str, Any]) -> None:
    cid = admit(client, auth, cases["A"])
    page = client.get(f"/ui/certificates/{cid}")
    assert page.status_code == 200, page.text
    cert = client.get(f"/v1/certificates/{cid}", headers=auth("fleet")).json()
    schedule = cert["payload"]["properties"]["schedulability"]["schedule"]
    bars = re.findall(r'<rect class="piece"[^>]*data-job="([^"]+)" data-start="([^"]+)" data-end="([^"]+)"', page.text)
    assert bars == [(p["job"], str(p["start"]), str(p["end"])) for p in schedule]
    assert 'class="band tightest"' in page.text and "demand = length" in page.text
    assert "(set-logic QF_LRA)" in page.text or "set-logic" in page.text
    assert "admission" in page.text and 'href="/ui/ledger/' in page.text
    smt = client.get(f"/ui/certificates/{cid}/smt")
    assert smt.status_code == 200 and smt.text == client.get(f"/v1/certificates/{cid}/smt", headers=auth("fleet")).text


def test_table_filters_pages_and_bad_parameters(client: Client, fleet: str, auth: Callable[..., dict[str, str]],
                                                cases: dict[str, Any]) -> None:
    ids = []
    for i in range(3):
        case = copy.deepcopy(cases["A"])
        case["request"]["robot_id"] = f"amr-{i}"
        ids.append(admit(client, auth, case))
    page = client.get("/ui/certificates?per_page=2")
    assert page.text.count('data-status-of="') == 2 and "page 1 of 2" in page.text
    assert ids[2] in page.text and ids[0] not in page.text  # newest first
    assert ids[0] in client.get("/ui/certificates?per_page=2&page=2").text
    only = client.get("/ui/certificates?robot=amr-1")
    assert ids[1] in only.text and ids[0] not in only.text
    assert "No certificate matches" in client.get("/ui/certificates?status=revoked").text
    for query, field in (("status=broken", "status"), ("page=0", "page"), ("per_page=x", "per_page"),
                         ("colour=red", "colour")):
        bad = client.get(f"/ui/certificates?{query}")
        assert bad.status_code == 422 and f'<code class="field">{field}</code>' in bad.text, query
        assert "Traceback" not in bad.text


def test_revoke_needs_the_csrf_token(client: Client, fleet: str, auth: Callable[..., dict[str, str]],
                                     cases: dict[str, Any]) -> None:
    cid = admit(client, auth, cases["A"])
    forged = client.post(f"/ui/certificates/{cid}/revoke", data={"comment": "x"}, follow_redirects=False)
    assert forged.status_code == 403 and "CSRF" in forged.text
    wrong_origin = client.post(f"/ui/certificates/{cid}/revoke", data={"csrf": csrf_for(fleet)},
                               headers={"Origin": "http://evil.example"}, follow_redirects=False)
    assert wrong_origin.status_code == 403
    assert client.get(f"/v1/certificates/{cid}/status").json()["status"] == "valid"
    unconfirmed = client.post(f"/ui/certificates/{cid}/revoke", data={"csrf": csrf_for(fleet)})
    assert unconfirmed.status_code == 422 and '<code class="field">confirm</code>' in unconfirmed.text
    ok = client.post(f"/ui/certificates/{cid}/revoke", data={"csrf": csrf_for(fleet), "comment": "by hand",
                                                             "confirm": "yes"}, follow_redirects=False)
    assert ok.status_code == 303
    st = client.get(f"/v1/certificates/{cid}/status").json()
    assert (st["status"], st["reason"]) == ("revoked", "manual")
    assert "by hand" in client.get(f"/ui/certificates/{cid}").text


def test_auditor_sees_no_buttons_and_may_not_revoke(client: Client, make_token: Callable[..., str],
                                                    auth: Callable[..., dict[str, str]], cases: dict[str, Any]) -> None:
    cid = admit(client, auth, cases["A"])
    token = make_token("auditor")
    sign_in(client, token)
    assert "Revoke" not in client.get(f"/ui/certificates/{cid}").text
    r = client.post(f"/ui/certificates/{cid}/revoke", data={"csrf": csrf_for(token), "confirm": "yes"},
                    follow_redirects=False)
    assert r.status_code == 403
    assert client.get("/ui/repair").status_code == 403


def test_recertify_button_supersedes(client: Client, fleet: str, auth: Callable[..., dict[str, str]],
                                     cases: dict[str, Any]) -> None:
    cid = admit(client, auth, cases["A"])
    r = client.post(f"/ui/certificates/{cid}/recertify", data={"csrf": csrf_for(fleet)}, follow_redirects=False)
    assert r.status_code == 303
    new_page = client.get(r.headers["location"])
    assert f"/ui/certificates/{cid}" in new_page.text and "Supersedes" in new_page.text
    assert client.get(f"/v1/certificates/{cid}/status").json()["reason"] == "superseded"


def test_repair_page_names_the_bad_field_and_stores_nothing(client: Client, fleet: str) -> None:
    bad = '{"robot_id": "amr-1", "jobs": [{"id": "leg-1", "release": 0, "wcet": "x", "deadline": 4}]}'
    r = client.post("/ui/repair", data={"csrf": csrf_for(fleet), "mission": bad, "action": "check"})
    assert r.status_code == 422 and "jobs[0].wcet" in r.text and "leg-1" in r.text
    r = client.post("/ui/repair", data={"csrf": csrf_for(fleet), "mission": "{nope", "action": "admit"})
    assert r.status_code == 422 and "not valid JSON" in r.text
    r = client.post("/ui/repair", data={"csrf": csrf_for(fleet), "action": "check"},
                    files={"file": ("m.json", b'{"robot_id": "r", "jobs": [{"id": "a", "release": 2, "wcet": 1, '
                                              b'"deadline": 1}]}', "application/json")})
    assert r.status_code == 422 and "jobs[0].deadline" in r.text
    assert "No certificate matches" in client.get("/ui/certificates").text


def test_repair_shows_violations_applies_a_hint_and_admits(client: Client, fleet: str,
                                                           cases: dict[str, Any]) -> None:
    from app import jsonio
    from app.ui.queries import pretty_json

    text = pretty_json(jsonio.loads(jsonio.dumps(cases["B"]["request"])))
    r = client.post("/ui/repair", data={"csrf": csrf_for(fleet), "mission": text, "action": "check"})
    assert r.status_code == 200 and "INFEASIBLE" in r.text and 'class="band violated"' in r.text
    assert "deficit <strong>2.4 s</strong>" in r.text
    assert r.text.count("case-b") == 1  # the hints' buttons submit the one mission form, not copies of it
    r = client.post("/ui/repair", data={"csrf": csrf_for(fleet), "mission": text, "apply": "0"})
    assert r.status_code == 200 and "FEASIBLE" in r.text and "INFEASIBLE" not in r.text
    fixed = re.search(r'<textarea id="mission"[^>]*>(.*?)</textarea>', r.text, re.S).group(1)  # type: ignore[union-attr]
    import html

    r = client.post("/ui/repair", data={"csrf": csrf_for(fleet), "mission": html.unescape(fixed), "action": "admit"},
                    follow_redirects=False)
    assert r.status_code == 303 and "/ui/certificates/cert_" in r.headers["location"]
    out_of_range = client.post("/ui/repair", data={"csrf": csrf_for(fleet), "mission": text, "action": "apply",
                                                   "hint": "999"})
    assert out_of_range.status_code == 422 and "hint" in out_of_range.text


def test_log_and_entry_pages(client: Client, fleet: str, auth: Callable[..., dict[str, str]],
                             cases: dict[str, Any]) -> None:
    admit(client, auth, cases["A"])
    log = client.get("/ui/log")
    assert log.status_code == 200 and "VERIFIED" in log.text
    e = client.get("/ui/ledger/1")
    assert e.status_code == 200 and "admission" in e.text and "Previous hash" in e.text
    assert client.get("/ui/ledger/999").status_code == 404
    assert client.get("/ui/certificates/cert_nope").status_code == 404


def test_pages_reference_no_other_host(client: Client, fleet: str, auth: Callable[..., dict[str, str]],
                                       cases: dict[str, Any]) -> None:
    cid = admit(client, auth, cases["A"])
    for path in ("/ui/certificates", f"/ui/certificates/{cid}", "/ui/repair", "/ui/log", "/ui/ledger/1",
                 "/ui/static/app.css", "/ui/static/app.js"):
        r = client.get(path)
        assert r.status_code == 200, path
        assert not re.search(r"""(src|href|action)=["']?(https?:)?//""", r.text), path
        assert "url(" not in r.text or "url(http" not in r.text
    assert "default-src 'self'" in client.get("/ui/certificates").headers["content-security-policy"]
    assert client.get("/ui/static/../main.py").status_code == 404


def test_status_feed_needs_a_fleet_or_auditor_session(client: Client, make_token: Callable[..., str],
                                                      auth: Callable[..., dict[str, str]],
                                                      cases: dict[str, Any]) -> None:
    cid = admit(client, auth, cases["A"])
    assert client.get(f"/ui/api/statuses?ids={cid}").status_code == 401
    client.cookies.set(SESSION_COOKIE, make_token("robot", "amr-a"), path="/ui")  # a hand-made cookie
    assert client.get(f"/ui/api/statuses?ids={cid}").status_code == 403
    assert client.get("/ui/certificates").status_code == 403
    client.cookies.clear()
    sign_in(client, make_token("auditor"))
    feed = client.get(f"/ui/api/statuses?ids={cid},cert_unknown")
    assert feed.status_code == 200 and list(feed.json()["statuses"]) == [cid]
    assert feed.json()["statuses"][cid]["status"] == "valid"


def test_wilson_interval_of_a_probabilistic_property(client: Client, fleet: str, make_token: Callable[..., str],
                                                     auth: Callable[..., dict[str, str]],
                                                     cases: dict[str, Any]) -> None:
    from decimal import Decimal

    from app.policy.rules import wilson_interval

    case = cases["C"]
    cid = admit(client, auth, case)
    cert = client.get(f"/v1/certificates/{cid}", headers=auth("fleet")).json()
    payload = cert["payload"]
    prob = payload["properties"]["probabilistic"][0]
    robot = {"Authorization": f"Bearer {make_token('robot', payload['sub'])}"}
    tuples = [{"seq": i, "t": i, "property_id": prob["id"], "counters": {"failures": 1 if i % 4 == 0 else 0,
                                                                         "trials": 1},
               "pta_hash": payload["pta"]["hash"], "config_sha256": payload["bindings"]["config_sha256"]}
              for i in range(1, 41)]
    r = client.post(f"/v1/certificates/{cid}/evidence", json={"tuples": tuples}, headers=robot)
    assert r.status_code == 202, r.text
    page = client.get(f"/ui/certificates/{cid}")
    lo, hi = wilson_interval(10, 40, Decimal(str(prob["gamma"])))
    final = re.search(r'class="final (\w+)"[^>]*data-lower="([^"]+)" data-upper="([^"]+)" data-trials="40" '
                      r'data-failures="10"', page.text)
    assert final is not None, page.text[-3000:]
    assert (Decimal(final.group(2)), Decimal(final.group(3))) == (lo.normalize(), hi.normalize())
    assert final.group(1) == ("over" if lo > Decimal(str(prob["bound"])) else "open")
    assert "10 failures in 40 trials" in page.text


def test_unknown_dashboard_paths_are_html_404(client: Client) -> None:
    r = client.get("/ui/nowhere/<script>")
    assert r.status_code == 404 and r.headers["content-type"].startswith("text/html")
    assert "<script>" not in r.text and "&lt;script&gt;" in r.text


def test_the_cookie_is_secure_over_https(settings: Any) -> None:
    from sqlmodel import Session

    from app.auth import create_token
    from app.main import create_app

    with TestClient(create_app(settings), base_url="https://127.0.0.1") as c:
        with Session(c.app.state.engine) as s:  # type: ignore[attr-defined]
            token, _ = create_token(s, "fleet")
        r = sign_in(c, token)
        cookie = [v for k, v in r.headers.multi_items() if k == "set-cookie" and v.startswith(SESSION_COOKIE)][0]
        assert "Secure" in cookie and "HttpOnly" in cookie


def test_log_page_with_a_transparency_log(client: Client, fleet: str, auth: Callable[..., dict[str, str]],
                                          cases: dict[str, Any], monkeypatch: pytest.MonkeyPatch) -> None:
    import base64
    from datetime import datetime, timezone

    from app.ui import queries
    from app.ui.notes import parse_checkpoint

    cid = admit(client, auth, cases["A"])
    cosig = base64.b64encode(b"\x0a\x0b\x0c\x0d" + (1_800_000_000).to_bytes(8, "big") + b"c" * 64).decode()
    sig = base64.b64encode(b"\x01\x02\x03\x04" + b"s" * 64).decode()
    note = f"veriros-ca/x\n1\nroot=\n\n\u2014 veriros-ca/x {sig}\n\u2014 witness-one {cosig}\n"
    view = queries.TransparencyView(parse_checkpoint(note), note, "2026-12-16T00:00:00Z", 2.0, 2, None,
                                    [{"name": "witness-one", "url": "http://127.0.0.1:9", "size": 1,
                                      "cosignature_age_s": 3.25, "refusals": 1, "errors": 0,
                                      "last_problem": "409 size"}], "veriros-ca/x+01020304+AQ==")
    monkeypatch.setattr(client.app.state, "tlog", object(), raising=False)  # type: ignore[attr-defined]
    monkeypatch.setattr(queries, "transparency_view", lambda conn, tlog, now: view)
    monkeypatch.setattr(queries, "published_size", lambda conn, tlog: 1)
    page = client.get("/ui/log").text
    assert "tree size <strong>1</strong> of 2 entries" in page and "witness-one" in page and "409 size" in page
    assert "cosignature/v1" in page and "2027-01-15T08:00:00Z" in page  # the cosignature's own timestamp
    entry = client.get("/ui/ledger/1").text
    assert 'href="/v1/log/proof/inclusion?index=0&amp;size=1"' in entry
    assert "inclusion proof" in client.get(f"/ui/certificates/{cid}").text
    assert datetime.fromtimestamp(1_800_000_000, timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ") == "2027-01-15T08:00:00Z"
