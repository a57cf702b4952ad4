"""`veriros demo`: the paper's Table 1 (SPEC §11) end to end through a real `veriros serve` on a temporary directory."""

from __future__ import annotations

import json
import shutil
import tempfile
import time
from collections.abc import Callable, Iterator
from decimal import Decimal
from pathlib import Path
from typing import Any

import httpx

from app import jsonio
from app.localserver import LocalServer

CASES = Path(__file__).resolve().parent / "paper_cases.json"


def _json(resp: httpx.Response) -> dict[str, Any]:
    body = jsonio.loads(resp.content)
    return body if isinstance(body, dict) else {}


def _wait_evaluated(fleet: httpx.Client, cert_id: str, seq: int, timeout: float = 5.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    body: dict[str, Any] = {}
    while time.monotonic() < deadline:
        body = _json(fleet.get(f"/v1/certificates/{cert_id}/status"))
        if isinstance(body.get("evaluated_through"), int) and body["evaluated_through"] >= seq:
            return body
        time.sleep(0.05)
    raise RuntimeError(f"the policy did not evaluate ledger seq {seq} within {timeout} s")


def _post_evidence(robot: httpx.Client, cert: dict[str, Any], tuples: list[dict[str, Any]]) -> Iterator[int]:
    """Post tuples one request each (seq 1, 2, ...); yield the ledger head seq after each."""
    pay = cert["payload"]
    for i, t in enumerate(tuples, start=1):
        tup = {"seq": i, "t": i, "pta_hash": pay["pta"]["hash"], "config_sha256": pay["bindings"]["config_sha256"],
               "diag": {}, **t}
        r = robot.post(f"/v1/certificates/{cert['id']}/evidence", content=jsonio.dumps({"tuples": [tup]}),
                       headers={"Content-Type": "application/json"})
        if r.status_code != 202:
            raise RuntimeError(f"evidence tuple {i} refused: HTTP {r.status_code} {r.text[:200]}")
        yield _json(r)["ledger_head"]["seq"]


def case_a(svc: LocalServer, fleet: httpx.Client, case: dict[str, Any]) -> tuple[str, str, bool]:
    r = fleet.post("/v1/admissions", content=json.dumps(case["request"]), headers={"Content-Type": "application/json"})
    body = _json(r)
    if r.status_code != 201:
        return "ERROR", f"HTTP {r.status_code}", False
    cert = body["certificate"]
    ms = cert["payload"]["properties"]["schedulability"]["min_slack"]
    robot = svc.client(svc.token("robot", case["request"]["robot_id"]))
    ev = case["evidence"]
    heads = list(_post_evidence(robot, cert, [{"property_id": ev["property_id"], **t} for t in ev["tuples"]]))
    st = _wait_evaluated(fleet, cert["id"], heads[-1])
    ok = Decimal(str(ms)) == Decimal("2.4") and st["status"] == "valid"
    return "PASS", f"certificate {cert['id']} issued, min_slack = {ms} s, {st['status']} after " \
                   f"{len(heads)} evidence tuples", ok


def case_b(fleet: httpx.Client, case: dict[str, Any]) -> tuple[str, str, bool]:
    r = fleet.post("/v1/admissions", content=json.dumps(case["request"]), headers={"Content-Type": "application/json"})
    body = _json(r)
    if r.status_code != 200 or body.get("decision") != "rejected":
        return "ERROR", f"HTTP {r.status_code}", False
    core = body["unsat_core"]
    hint = next((h for h in body["repair_hints"] if h["kind"] == "extend_deadline" and h["verified"]), None)
    paper = next((h for h in body["repair_hints"] if h.get("heuristic") == "paper"), None)
    text = (f"core {','.join(core['jobs'])}: window demand {core['demand']} s in {core['length']} s; "
            f"deficit {core['deficit']} s")
    if hint:
        text += (f"; extend_deadline {hint['job_id']} +{hint['delta']} s re-checked feasible "
                 f"(min_slack {hint['resulting_min_slack']})")
    if paper:
        text += f"; paper heuristic: {paper['job_id']} +{paper['delta']} s"
    ok = Decimal(str(core["deficit"])) == Decimal("2.4") and hint is not None
    return "UNSAT", text, ok


def case_c(svc: LocalServer, fleet: httpx.Client, case: dict[str, Any]) -> tuple[str, str, bool]:
    r = fleet.post("/v1/admissions", content=json.dumps(case["request"]), headers={"Content-Type": "application/json"})
    if r.status_code != 201:
        return "ERROR", f"HTTP {r.status_code}", False
    cert = _json(r)["certificate"]
    robot = svc.client(svc.token("robot", case["request"]["robot_id"]))
    ev = case["evidence"]
    tuples = [{"property_id": ev["property_id"], "counters": ev["counters_per_tuple"]}] * ev["tuples"]
    revoked_at = degraded_at = None
    for i, seq in enumerate(_post_evidence(robot, cert, tuples), start=1):
        st = _wait_evaluated(fleet, cert["id"], seq)
        if st["status"] == "degraded" and degraded_at is None:
            degraded_at = i
        if st["status"] == "revoked" and revoked_at is None:
            revoked_at = i
    final = _json(fleet.get(f"/v1/certificates/{cert['id']}/status"))
    c = ev["counters_per_tuple"]
    rate = Decimal(c["failures"]) / Decimal(c["trials"])
    bound = case["request"]["properties"]["probabilistic"][0]["bound"]
    k = case["request"]["policy"]["k"]
    text = (f"observed p_fail = {rate} (bound {bound}): degraded at tuple {degraded_at}, "
            f"{final['status']} ({final.get('reason')}) at tuple {revoked_at} after k = {k} failing observations")
    return "REVOKE", text, final["status"] == "revoked"


def run_demo(keep: bool = False, data_dir: Path | None = None) -> int:
    cases = json.loads(CASES.read_text())["cases"]
    if data_dir is not None:
        keep = True
        data_dir.mkdir(parents=True, exist_ok=True)
    tmp = data_dir or Path(tempfile.mkdtemp(prefix="veriros-demo-"))
    rows: list[tuple[str, int, str, str, bool]] = []
    try:
        svc = LocalServer(tmp).start()
    except RuntimeError as exc:
        print(f"veriros demo: {exc}")
        if not keep:
            shutil.rmtree(tmp, ignore_errors=True)
        return 1
    try:
        fleet = svc.client(svc.token("fleet"))
        runs: list[tuple[str, Callable[[], tuple[str, str, bool]]]] = [
            ("A", lambda: case_a(svc, fleet, cases["A"])), ("B", lambda: case_b(fleet, cases["B"])),
            ("C", lambda: case_c(svc, fleet, cases["C"]))]
        for name, fn in runs:
            try:
                outcome, metric, ok = fn()
            except (RuntimeError, httpx.HTTPError, KeyError) as exc:
                outcome, metric, ok = "ERROR", str(exc), False
            rows.append((name, len(cases[name]["request"]["jobs"]), outcome, metric, ok))
    finally:
        svc.stop()
        if keep:
            print(f"data directory kept: {tmp}")
        else:
            shutil.rmtree(tmp, ignore_errors=True)
    print("Table 1 (VeriROS paper, reproduced through the HTTP API)")
    print(f"{'case':<5} {'waypoints':<10} {'outcome':<8} key metric")
    for name, n, outcome, metric, ok in rows:
        print(f"{name:<5} {n:<10} {outcome:<8} {metric}{'' if ok else '   <-- NOT AS EXPECTED'}")
    return 0 if all(r[4] for r in rows) else 1
