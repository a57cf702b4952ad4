"""SIGKILL during admissions and during ingestion, restart on the same data directory: every 201/202 is durable,
the chain verifies, and the worker's statuses and status changes equal those of an uninterrupted run."""

from __future__ import annotations

import random
import threading
import time
from pathlib import Path
from typing import Any

from tests.e2e.conftest import Server
from tests.soak.conftest import env_int
from tests.soak.fleet import (
    Acks,
    admit_scripted,
    admit_until,
    check_evidence,
    entries,
    final_statuses,
    killer_by_progress,
    ledger_ok,
    robot_tokens,
    send_script,
    transitions_by_mission,
)

KILLS = env_int("VERIROS_SOAK_KILLS", 3)
MISSIONS = env_int("VERIROS_SOAK_MISSIONS", 10)
TUPLES = env_int("VERIROS_SOAK_TUPLES", 300)
BATCH = 10


def killer(srv: Server, stop: threading.Event, kills: int, rng: random.Random, log: list[float]) -> None:
    """SIGKILL the server at random moments while clients run; restart it on the same data directory."""
    for _ in range(kills):
        if stop.wait(rng.uniform(0.8, 2.0)):
            return
        srv.kill()
        log.append(time.monotonic())
        time.sleep(rng.uniform(0.0, 0.3))     # clients hit a dead port meanwhile
        srv.start()


def cli_ledger_verify(srv: Server) -> None:
    out = srv.cli("ledger", "verify", "--data-dir", str(srv.data_dir))
    assert out.returncode == 0 and '"ok": true' in out.stdout, out.stdout + out.stderr


def test_sigkill_during_admissions_loses_no_201_and_duplicates_nothing(tmp_path: Path, soak_report: Any) -> None:
    srv = Server(tmp_path / "ca").start()
    try:
        fleet, auditor = srv.token("fleet"), srv.token("auditor")
        acks = Acks()
        stop = threading.Event()
        deadline = time.monotonic() + 120

        kill_times: list[float] = []
        workers = [threading.Thread(target=admit_until, args=(srv, fleet, w, acks, stop, deadline)) for w in range(4)]
        for t in workers:
            t.start()
        killer(srv, threading.Event(), KILLS, random.Random(5), kill_times)
        time.sleep(0.5)
        stop.set()
        for t in workers:
            t.join(60)
        assert not acks.errors, acks.errors[:5]
        assert len(kill_times) == KILLS and acks.retries > 0, "no request met a dead server; nothing was tested"

        srv.kill()  # one more crash, with nothing in flight, then a clean start
        srv.start()
        with srv.client(fleet) as c:
            for cid, jws in acks.jws.items():
                r = c.get(f"/v1/certificates/{cid}")
                assert r.status_code == 200, f"201 for {cid} but it is gone after SIGKILL"
                assert r.json()["jws"] == jws
            listed = []
            cursor = None
            while True:
                page = c.get("/v1/certificates", params={"limit": 500, **({"cursor": cursor} if cursor else {})}).json()
                listed += [x["id"] for x in page["certificates"]]
                cursor = page.get("next_cursor")
                if not cursor:
                    break
        # Idempotency-Key retries across crashes: one certificate per key, none extra.
        assert len(set(acks.certs.values())) == len(acks.certs)
        assert sorted(listed) == sorted(acks.jws), "a certificate exists that no 201 (or retry of it) answered for"
        admitted = [e["certificate_id"] for e in entries(srv, auditor) if e["kind"] == "admission"]
        assert sorted(admitted) == sorted(acks.jws), "certificates and admission entries must commit together"
        assert ledger_ok(srv, auditor)["ok"] is True
        soak_report["sigkill_admissions"] = {"kills": KILLS + 1, "certificates": len(acks.jws),
                                             "client_retries": acks.retries}
    finally:
        srv.stop()
    cli_ledger_verify(srv)


def run_fleet(srv: Server, kills: int,
              seed: int) -> tuple[dict[str, Any], dict[str, Any], Acks, str, dict[str, str]]:
    """Admit MISSIONS missions, then let one robot per mission send its script in batches (retrying like the
    bridge) while `kills` SIGKILLs hit the server. Returns statuses and transitions by mission."""
    fleet, auditor = srv.token("fleet"), srv.token("auditor")
    certs = admit_scripted(srv, fleet, MISSIONS)
    by_robot = robot_tokens(srv, [f"soak-r{i}" for i in certs])
    robots = {i: by_robot[f"soak-r{i}"] for i in certs}
    acks = Acks()
    deadline = time.monotonic() + 300

    threads = [threading.Thread(target=send_script, args=(srv, robots[i], i, certs[i], TUPLES, BATCH, acks, deadline))
               for i in certs]
    for t in threads:
        t.start()
    kill_times: list[float] = []
    killer_by_progress(srv, acks, len(certs) * TUPLES, kills, random.Random(seed), kill_times)
    for t in threads:
        t.join(300)
    assert not acks.errors, acks.errors[:5]
    assert len(kill_times) == kills
    mission_of = {c["id"]: f"soak-{i}" for i, c in certs.items()}
    final = final_statuses(srv, auditor, mission_of)
    check_evidence(srv, auditor, acks, mission_of)
    return final, transitions_by_mission(srv, auditor, mission_of), acks, auditor, mission_of


def test_sigkill_during_ingestion_keeps_every_202_and_the_statuses_of_an_uninterrupted_run(
        tmp_path: Path, soak_report: Any) -> None:
    reference = Server(tmp_path / "reference").start()
    try:
        want_final, want_transitions, _, _, _ = run_fleet(reference, 0, seed=1)
    finally:
        reference.stop()
    assert {s for s, _, _ in want_final.values()} >= {"valid", "revoked"}, want_final  # the script exercises both
    assert any(len(ts) >= 2 for ts in want_transitions.values())

    srv = Server(tmp_path / "ca").start()
    try:
        got_final, got_transitions, acks, auditor, mission_of = run_fleet(srv, KILLS, seed=7)
        assert acks.retries > 0, "no request met a dead server; nothing was tested"
        assert got_final == want_final
        assert got_transitions == want_transitions, "status changes differ from the uninterrupted run"
        srv.kill()  # once more, idle: a restart must not re-apply anything
        srv.start()
        assert final_statuses(srv, auditor, mission_of) == want_final
        assert transitions_by_mission(srv, auditor, mission_of) == want_transitions
        v = ledger_ok(srv, auditor)
        assert v["ok"] is True, v
        soak_report["sigkill_ingestion"] = {
            "kills": KILLS + 1, "missions": MISSIONS, "tuples": MISSIONS * TUPLES, "client_retries": acks.retries,
            "status_changes": sum(len(t) for t in got_transitions.values()), "ledger_entries": v["entries"],
            "final": {s: sum(1 for f in got_final.values() if f[0] == s) for s in {f[0] for f in got_final.values()}},
        }
    finally:
        srv.stop()
    cli_ledger_verify(srv)
