"""The dashboard in a real headless Chromium against a real `veriros serve` (SPEC §15).

Every test records the page's console errors, uncaught exceptions and every request it made; a test ends by
checking there were no errors and that nothing was requested from another host. Screenshots of every page go
to tests/ui/screenshots/ (not committed).
"""

from __future__ import annotations

import copy
import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from decimal import Decimal
from pathlib import Path
from typing import Any

import pytest

from app.localserver import LocalServer
from app.ui import charts
from tests.ui.support import token_for

CASES: dict[str, Any] = json.loads((Path(__file__).resolve().parents[2] / "app" / "paper_cases.json")
                                   .read_text())["cases"]


@dataclass
class Watched:
    page: Any
    origin: str
    console_errors: list[str] = field(default_factory=list)
    requests: list[str] = field(default_factory=list)

    def assert_clean(self) -> None:
        assert self.console_errors == []
        foreign = [u for u in self.requests if not (u.startswith(self.origin + "/") or u.startswith("data:"))]
        assert foreign == []


@pytest.fixture
def tab(browser: Any, ui_server: LocalServer) -> Iterator[Watched]:
    context = browser.new_context(viewport={"width": 1280, "height": 900})
    page = context.new_page()
    w = Watched(page, ui_server.url)
    page.on("console", lambda m: w.console_errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: w.console_errors.append(str(e)))
    page.on("request", lambda r: w.requests.append(r.url))
    try:
        yield w
    finally:
        context.close()


def sign_in(w: Watched, token: str) -> None:
    w.page.goto(w.origin + "/ui/")
    w.page.get_by_label("API token").fill(token)
    w.page.get_by_role("button", name="Sign in").click()
    w.page.wait_for_url("**/ui/certificates")


def admit(srv: LocalServer, fleet: str, case: str = "A", robot: str | None = None) -> dict[str, Any]:
    req = copy.deepcopy(CASES[case]["request"])
    if robot:
        req["robot_id"] = robot
    with srv.client(fleet) as c:
        r = c.post("/v1/admissions", json=req)
        assert r.status_code == 201, r.text
        cert: dict[str, Any] = r.json()["certificate"]
        return cert


@pytest.fixture(scope="module")
def fleet_token(ui_server: LocalServer) -> str:
    return token_for(ui_server, "fleet")


def test_sign_in_and_sign_out(tab: Watched, ui_server: LocalServer, fleet_token: str, screenshots: Path) -> None:
    tab.page.goto(tab.origin + "/ui/certificates")
    assert "/ui/signin" in tab.page.url
    tab.page.screenshot(path=str(screenshots / "signin.png"), full_page=True)
    sign_in(tab, fleet_token)
    cookies = {c["name"]: c for c in tab.page.context.cookies()}
    assert cookies["veriros_session"]["httpOnly"] and cookies["veriros_session"]["sameSite"] == "Strict"
    assert tab.page.evaluate("document.cookie").find("veriros_session") < 0  # not readable by script
    tab.page.get_by_role("button", name="Sign out").click()
    tab.page.wait_for_url("**/ui/signin")
    tab.page.goto(tab.origin + "/ui/certificates")
    assert "/ui/signin" in tab.page.url
    tab.assert_clean()


def test_robot_token_cannot_sign_in(browser: Any, ui_server: LocalServer) -> None:
    context = browser.new_context()
    page = context.new_page()
    try:
        page.goto(ui_server.url + "/ui/signin")
        page.get_by_label("API token").fill(token_for(ui_server, "robot", "amr-x"))
        page.get_by_role("button", name="Sign in").click()
        page.wait_for_selector("#token-error")
        assert "robot token cannot sign in" in page.inner_text("#token-error")
        assert "veriros_session" not in {c["name"] for c in context.cookies()}
    finally:
        context.close()


def test_gantt_has_one_bar_per_piece_at_the_right_place(tab: Watched, ui_server: LocalServer, fleet_token: str,
                                                        screenshots: Path) -> None:
    cert = admit(ui_server, fleet_token)
    sign_in(tab, fleet_token)
    tab.page.goto(f"{tab.origin}/ui/certificates/{cert['id']}")
    sched = cert["payload"]["properties"]["schedulability"]
    svg = tab.page.locator("svg.gantt")
    t_min, t_max = Decimal(svg.get_attribute("data-t-min")), Decimal(svg.get_attribute("data-t-max"))
    assert t_min == min(Decimal(str(j["release"])) for j in sched["jobs"])
    assert t_max == max(Decimal(str(j["deadline"])) for j in sched["jobs"])
    px = charts.PLOT_WIDTH / float(t_max - t_min)  # the documented scale: x = PLOT_LEFT + (t - t_min) * px
    bars = tab.page.locator("svg.gantt rect.piece")
    assert bars.count() == len(sched["schedule"])
    for i, piece in enumerate(sched["schedule"]):
        bar = bars.nth(i)
        start, end = Decimal(str(piece["start"])), Decimal(str(piece["end"]))
        assert bar.get_attribute("data-job") == piece["job"]
        assert Decimal(bar.get_attribute("data-start")) == start and Decimal(bar.get_attribute("data-end")) == end
        assert abs(float(bar.get_attribute("x")) - (charts.PLOT_LEFT + float(start - t_min) * px)) < 0.01
        assert abs(float(bar.get_attribute("width")) - float(end - start) * px) < 0.01
        box = bar.bounding_box()
        assert box is not None and box["width"] > 0  # really drawn, not just present in the DOM
    assert tab.page.locator("svg.gantt path.release").count() == len(sched["jobs"])
    assert tab.page.locator("svg.gantt line.deadline").count() == len(sched["jobs"])
    assert tab.page.locator("svg.gantt rect.band.tightest").count() == 1
    tab.page.screenshot(path=str(screenshots / "certificate.png"), full_page=True)
    tab.assert_clean()


def test_evidence_turns_the_badge_warn_without_a_reload(tab: Watched, ui_server: LocalServer, fleet_token: str,
                                                        screenshots: Path) -> None:
    cert = admit(ui_server, fleet_token, robot="amr-live")
    robot = token_for(ui_server, "robot", "amr-live")
    sign_in(tab, fleet_token)
    tab.page.goto(f"{tab.origin}/ui/certificates")
    badge = tab.page.locator(f'[data-status-of="{cert["id"]}"]')
    assert badge.inner_text() == "VALID"
    tab.page.evaluate("window.__not_reloaded = true")
    payload = cert["payload"]
    base = {"property_id": "leg_deadlines", "pta_hash": payload["pta"]["hash"],
            "config_sha256": payload["bindings"]["config_sha256"]}
    with ui_server.client(robot) as c:
        r = c.post(f"/v1/certificates/{cert['id']}/evidence", json={"tuples": [
            {**base, "seq": 1, "t": 3.5, "job_id": "leg-1", "robustness": 2.5},
            {**base, "seq": 2, "t": 6.5, "job_id": "leg-2", "robustness": 4.5}]})
        assert r.status_code == 202, r.text
        r = c.post(f"/v1/certificates/{cert['id']}/evidence", json={"tuples": [
            {**base, "seq": 3, "t": 13.5, "job_id": "leg-3", "robustness": 0.5}]})
        assert r.status_code == 202, r.text
    tab.page.wait_for_function(f"""() => document.querySelector('[data-status-of="{cert["id"]}"]')
                                   .textContent.trim() === 'WARN'""", timeout=15000)
    assert tab.page.evaluate("window.__not_reloaded") is True
    assert "degraded" in badge.get_attribute("class")
    tab.page.screenshot(path=str(screenshots / "certificates.png"), full_page=True)
    tab.page.goto(f"{tab.origin}/ui/certificates/{cert['id']}")
    assert tab.page.locator("svg.robustness circle.obs").count() == 3
    assert tab.page.locator("svg.robustness circle.obs.fail").count() == 1
    assert "robustness" in tab.page.locator("table.history").inner_text()
    tab.page.screenshot(path=str(screenshots / "certificate-degraded.png"), full_page=True)
    tab.assert_clean()


def test_revoke_button_and_a_forged_post(tab: Watched, ui_server: LocalServer, fleet_token: str) -> None:
    cert = admit(ui_server, fleet_token)
    sign_in(tab, fleet_token)
    tab.page.goto(f"{tab.origin}/ui/certificates/{cert['id']}")
    forged = tab.page.context.request.post(f"{tab.origin}/ui/certificates/{cert['id']}/revoke",
                                           form={"comment": "no token", "confirm": "yes"}, max_redirects=0)
    assert forged.status == 403  # the session cookie was sent, the CSRF token was not
    with ui_server.client() as c:
        assert c.get(f"/v1/certificates/{cert['id']}/status").json()["status"] == "valid"
    tab.page.get_by_label("Comment (recorded in the ledger)").fill("mission cancelled")
    tab.page.get_by_label("Revocation is final").check()
    tab.page.get_by_role("button", name="Revoke").click()
    tab.page.wait_for_url("**done=revoked")
    assert tab.page.locator(f'h1 [data-status-of="{cert["id"]}"]').inner_text() == "REVOKED"
    assert "mission cancelled" in tab.page.locator("table.history").inner_text()
    with ui_server.client() as c:
        st = c.get(f"/v1/certificates/{cert['id']}/status").json()
    assert (st["status"], st["reason"]) == ("revoked", "manual")
    tab.assert_clean()


def test_repair_page_apply_a_hint_and_admit(tab: Watched, ui_server: LocalServer, fleet_token: str,
                                            screenshots: Path) -> None:
    sign_in(tab, fleet_token)
    tab.page.goto(f"{tab.origin}/ui/repair")
    tab.page.get_by_label("Mission (JSON)").fill(json.dumps(CASES["B"]["request"], indent=2))
    tab.page.get_by_role("button", name="Check").click()
    tab.page.wait_for_selector("table.hints")
    assert tab.page.locator("svg.gantt rect.band.violated").count() >= 1
    tab.page.screenshot(path=str(screenshots / "repair.png"), full_page=True)
    tab.page.get_by_role("button", name="Apply hint 1", exact=True).click()
    tab.page.wait_for_selector("text=Applied hint 1")
    tab.page.get_by_role("button", name="Admit").click()
    tab.page.wait_for_url("**done=admitted")
    assert tab.page.locator("svg.gantt rect.piece").count() >= 1
    tab.assert_clean()


def test_bad_mission_names_the_field_on_the_page(tab: Watched, ui_server: LocalServer, fleet_token: str) -> None:
    sign_in(tab, fleet_token)
    tab.page.goto(f"{tab.origin}/ui/repair")
    tab.page.get_by_label("Mission (JSON)").fill('{"robot_id": "r", "jobs": [{"id": "a", "release": -1, '
                                                 '"wcet": 1, "deadline": 3}]}')
    tab.page.get_by_role("button", name="Check").click()
    error = tab.page.locator("#mission-error")
    error.wait_for()
    assert "jobs[0].release" in error.inner_text()
    assert tab.page.get_by_label("Mission (JSON)").get_attribute("aria-invalid") == "true"


def test_log_and_entry_pages(tab: Watched, ui_server: LocalServer, fleet_token: str, screenshots: Path) -> None:
    admit(ui_server, fleet_token)
    sign_in(tab, fleet_token)
    tab.page.goto(f"{tab.origin}/ui/log")
    assert "VERIFIED" in tab.page.inner_text("main")
    tab.page.screenshot(path=str(screenshots / "log.png"), full_page=True)
    tab.page.goto(f"{tab.origin}/ui/ledger/1")
    assert "admission" in tab.page.inner_text("h1")
    tab.page.screenshot(path=str(screenshots / "entry.png"), full_page=True)
    tab.assert_clean()


def test_keyboard_reaches_the_main_controls(tab: Watched, ui_server: LocalServer, fleet_token: str) -> None:
    tab.page.goto(f"{tab.origin}/ui/signin")
    tab.page.keyboard.press("Tab")
    assert tab.page.evaluate("document.activeElement.textContent") == "Skip to content"
    tab.page.get_by_label("API token").focus()
    tab.page.keyboard.type(fleet_token)
    tab.page.keyboard.press("Enter")
    tab.page.wait_for_url("**/ui/certificates")
    labels = tab.page.evaluate("""() => [...document.querySelectorAll('input:not([type=hidden]), select, textarea')]
        .filter(e => !(e.labels && e.labels.length) && !e.getAttribute('aria-label')).map(e => e.name)""")
    assert labels == []
    tab.assert_clean()


def test_wilson_chart_of_a_probabilistic_property(tab: Watched, ui_server: LocalServer, fleet_token: str,
                                                  screenshots: Path) -> None:
    cert = admit(ui_server, fleet_token, case="C", robot="amr-prob")
    robot = token_for(ui_server, "robot", "amr-prob")
    payload = cert["payload"]
    tuples = [{"seq": i, "t": i, "property_id": "perception_fail", "counters": {"failures": 4, "trials": 50},
               "pta_hash": payload["pta"]["hash"], "config_sha256": payload["bindings"]["config_sha256"]}
              for i in range(1, 5)]
    with ui_server.client(robot) as c:
        assert c.post(f"/v1/certificates/{cert['id']}/evidence", json={"tuples": tuples}).status_code == 202
    sign_in(tab, fleet_token)
    tab.page.goto(f"{tab.origin}/ui/certificates/{cert['id']}")
    final = tab.page.locator("svg.wilson line.final")
    assert final.get_attribute("data-trials") == "200" and final.get_attribute("data-failures") == "16"
    assert Decimal(final.get_attribute("data-lower")) < Decimal("0.05") < Decimal(final.get_attribute("data-upper"))
    tab.page.screenshot(path=str(screenshots / "certificate-probabilistic.png"), full_page=True)
    tab.assert_clean()
