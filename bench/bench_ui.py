"""Dashboard page loads (SPEC §15, issue 12): server time of the certificates page over 10 000 certificates and of
the certificate page of a 1 000-job mission, against the JSON API for the same data in the same run.

In-process (the ASGI app through Starlette's TestClient, so the figure is the server's work without a network
hop), on a real SQLite file with migrations applied. One 1 000-job mission and one small mission are admitted
through the gate; the other certificates of the 10 000 are the small one's signed row stored under new ids
(the table reads id, robot, mission, status and min_slack; signing 10 000 missions would only lengthen set-up).
The big certificate gets 1 000 evidence tuples so its robustness chart is drawn.

Usage: python -m bench bench_ui
"""

from __future__ import annotations

import statistics
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from fastapi.testclient import TestClient
from sqlmodel import Session

from app import jsonio
from app.auth import create_token
from app.config import Settings
from app.main import create_app
from app.models import Certificate
from bench.jobsets import feasible_jobs

N_CERTS = 10_000
RUNS = 15


def timed(client: TestClient, path: str, runs: int = RUNS) -> tuple[float, float]:
    """(median, p90) milliseconds of GET path; each answer must be 200."""
    for _ in range(2):
        assert client.get(path).status_code == 200
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        r = client.get(path)
        times.append((time.perf_counter() - t0) * 1000)
        assert r.status_code == 200, r.text[:300]
    times.sort()
    return statistics.median(times), times[int(len(times) * 0.9) - 1]


def clone_certificates(app: Any, template_id: str, n: int) -> None:
    """n copies of one admitted certificate under new ids, each with its admission entry and status row."""
    from app.ledger.transitions import record_admission

    with Session(app.state.engine) as s:
        row = s.get(Certificate, template_id)
        assert row is not None
        payload = jsonio.loads(row.payload_json)
        fields = row.model_dump()
        for i in range(n):
            copy = Certificate(**{**fields, "id": f"cert_bench{i:06d}", "robot_id": f"amr-{i % 50}",
                                  "mission_id": f"route-{i % 200}"})
            s.add(copy)
            s.flush()
            record_admission(s.connection(), copy, payload, datetime.now(timezone.utc))
            if i % 1000 == 999:
                s.commit()
        s.commit()


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        app = create_app(Settings(data_dir=Path(tmp) / "ca"), run_worker=True)
        with TestClient(app, base_url="http://127.0.0.1") as c:
            with Session(app.state.engine) as s:
                fleet, _ = create_token(s, "fleet")
                robot, _ = create_token(s, "robot", "bench-big")
            api = {"Authorization": f"Bearer {fleet}"}
            small = c.post("/v1/admissions", headers=api, json={"robot_id": "amr-0", "jobs": [
                {"id": "leg-1", "release": 0, "wcet": 1.5, "deadline": 4}]}).json()["certificate"]
            big_body = jsonio.dumps({"robot_id": "bench-big", "mission_id": "big", "jobs": feasible_jobs(1000)})
            big = c.post("/v1/admissions", headers={**api, "Content-Type": "application/json"},
                         content=big_body).json()["certificate"]
            t0 = time.perf_counter()
            clone_certificates(app, small["id"], N_CERTS - 2)
            setup_s = time.perf_counter() - t0
            payload = big["payload"]
            jobs = payload["properties"]["schedulability"]["jobs"]
            tuples = [{"seq": i, "t": j["finish"], "property_id": "leg_deadlines", "job_id": j["id"],
                       "robustness": j["slack"], "pta_hash": payload["pta"]["hash"]} for i, j in enumerate(jobs)]
            r = c.post(f"/v1/certificates/{big['id']}/evidence", headers={"Authorization": f"Bearer {robot}",
                                                                         "Content-Type": "application/json"},
                       content=jsonio.dumps({"tuples": tuples}))
            assert r.status_code == 202, r.text[:300]
            page = c.get("/ui/signin")
            nonce = page.text.split('name="nonce" value="', 1)[1].split('"', 1)[0]
            assert c.post("/ui/signin", data={"token": fleet, "nonce": nonce}, follow_redirects=False).status_code == 303
            print(f"set-up: {N_CERTS} certificates ({setup_s:.1f} s to store the copies), 1 000-job certificate "
                  f"{big['id']} with {len(tuples)} evidence tuples, {len(payload['properties']['schedulability']['schedule'])} "
                  "schedule pieces")
            rows = [
                ("certificates page, 10 000 certificates (50 a page)", "/ui/certificates", None),
                ("  baseline: GET /v1/certificates?limit=50", "/v1/certificates?limit=50", api),
                ("certificates page filtered by status=valid", "/ui/certificates?status=valid", None),
                ("certificates page, last page", f"/ui/certificates?page={N_CERTS // 50}", None),
                ("certificate page, 1 000-job mission", f"/ui/certificates/{big['id']}", None),
                ("  baseline: GET /v1/certificates/{id} (same certificate)", f"/v1/certificates/{big['id']}", api),
            ]
            results: dict[str, tuple[float, float]] = {}
            for label, path, headers in rows:
                if headers:
                    c.headers.update(headers)
                else:
                    c.headers.pop("Authorization", None)
                results[label] = med, p90 = timed(c, path)
                print(f"{label}: median {med:.1f} ms, p90 {p90:.1f} ms")
            c.headers.pop("Authorization", None)
            ui_list, api_list = results[rows[0][0]][0], results[rows[1][0]][0]
            ui_cert, api_cert = results[rows[4][0]][0], results[rows[5][0]][0]
            print(f"ratio certificates page / API list: {ui_list / api_list:.2f}x (target: page <= 300 ms)")
            print(f"ratio certificate page / API certificate: {ui_cert / api_cert:.2f}x (target: page <= 300 ms)")


if __name__ == "__main__":
    main()
