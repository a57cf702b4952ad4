"""Fault runs on PostgreSQL with real processes (SPEC §16): two and four `veriros serve --no-worker` processes
and two `veriros worker` processes on one database, robots sending evidence while fleet clients keep admitting,
SIGKILLs of random processes at random moments; then the database itself stopped and started under load (a
private cluster: the shared server is never touched). Each run is compared with one uninterrupted SQLite run
of the same input: every 201/202 durable, one unbroken chain, the same status changes and final statuses.
"""

from __future__ import annotations

import random
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests import pg
from tests.e2e.conftest import Server
from tests.soak.cluster import Cluster, wait_healthy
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
    wait_acked,
)
from tests.soak.pg import PrivatePostgres

KILLS = env_int("VERIROS_SOAK_KILLS", 3)
MISSIONS = env_int("VERIROS_SOAK_MISSIONS", 10)
# Shorter scripts than the SQLite runs' (they still revoke, degrade and recover): three runs of up to six
# processes each must fit CI's soak budget on two shared cores.
TUPLES = env_int("VERIROS_SOAK_PG_TUPLES", 100)
BATCH = 10
ADMITTERS = 2

Fault = Callable[[Any, Acks, int], list[str]]


def by_progress(kills: int, seed: int) -> Fault:
    """SIGKILL a random process each time another 1/(kills+1) of the tuples is acknowledged."""
    def run(target: Any, acks: Acks, total: int) -> list[str]:
        killer_by_progress(target, acks, total, kills, random.Random(seed), [])
        return list(getattr(target, "kills", ["server"] * kills))
    return run


def mixed_run(target: Any, fault: Fault | None) -> dict[str, Any]:
    """Admit MISSIONS scripted missions; then one robot per mission sends its script in batches while ADMITTERS
    fleet clients keep admitting (Idempotency-Key, retried like the bridge) and `fault` strikes. Checks what
    must hold whatever happened and returns what an uninterrupted run must equal."""
    fleet, auditor = target.token("fleet"), target.token("auditor")
    certs = admit_scripted(target, fleet, MISSIONS)
    by_robot = robot_tokens(target, [f"soak-r{i}" for i in certs])
    acks = Acks()
    deadline = time.monotonic() + 300
    stop = threading.Event()

    robots = [threading.Thread(target=send_script, args=(target, by_robot[f"soak-r{i}"], i, certs[i], TUPLES, BATCH,
                                                         acks, deadline)) for i in certs]
    admitters = [threading.Thread(target=admit_until, args=(target, fleet, w, acks, stop, deadline))
                 for w in range(ADMITTERS)]
    for t in robots + admitters:
        t.start()
    struck = fault(target, acks, MISSIONS * TUPLES) if fault else []
    for t in robots:
        t.join(300)
    stop.set()
    for t in admitters:
        t.join(120)
    assert not acks.errors, acks.errors[:5]

    mission_of = {c["id"]: f"soak-{i}" for i, c in certs.items()}
    final = final_statuses(target, auditor, mission_of)
    check_evidence(target, auditor, acks, mission_of)
    assert len(set(acks.certs.values())) == len(acks.certs), "two keys answered with one certificate"
    with target.client(fleet) as c:
        for cid, jws in acks.jws.items():
            r = c.get(f"/v1/certificates/{cid}")
            assert r.status_code == 200 and r.json()["jws"] == jws, f"201 for {cid}, but it is gone or changed"
    admitted = [e["certificate_id"] for e in entries(target, auditor) if e["kind"] == "admission"]
    assert sorted(admitted) == sorted([*acks.jws, *mission_of]), \
        "admission entries must be exactly the acknowledged certificates (one per Idempotency-Key)"
    v = ledger_ok(target, auditor)
    assert v["ok"] is True, v
    return {"final": final, "transitions": transitions_by_mission(target, auditor, mission_of), "acks": acks,
            "auditor": auditor, "mission_of": mission_of, "struck": struck, "entries": v["entries"],
            "admitted_concurrently": len(acks.jws)}


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The uninterrupted run: one plain `veriros serve` (worker child) on SQLite."""
    srv = Server(tmp_path_factory.mktemp("reference") / "ca").start()
    try:
        out = mixed_run(srv, None)
    finally:
        srv.stop()
    assert {s for s, _, _ in out["final"].values()} >= {"valid", "revoked"}, out["final"]  # the script does both
    assert any(len(ts) >= 2 for ts in out["transitions"].values())
    return out


def same_as_reference(got: dict[str, Any], want: dict[str, Any]) -> None:
    assert got["final"] == want["final"]
    assert got["transitions"] == want["transitions"], "status changes differ from the uninterrupted run"


def cli_verify(cluster: Cluster) -> None:
    out = cluster.cli("ledger", "verify", "--data-dir", str(cluster.data_dir))
    assert out.returncode == 0 and '"ok": true' in out.stdout, out.stdout + out.stderr


@pytest.fixture
def pg_url() -> Iterator[str]:
    with pg.test_database() as url:
        yield url


@pytest.mark.parametrize("apis", [2, 4])
def test_sigkill_of_api_and_worker_processes_on_postgresql(apis: int, pg_url: str, tmp_path: Path,
                                                           reference: dict[str, Any], soak_report: Any) -> None:
    cluster = Cluster(tmp_path / "ca", pg_url, apis=apis, workers=2, seed=apis).start()
    try:
        got = mixed_run(cluster, by_progress(KILLS, seed=apis))
        assert len(got["struck"]) == KILLS and got["acks"].retries > 0, "no request met a dead process"
        same_as_reference(got, reference)
        cluster.kill()  # once more, idle: a restart must not re-apply anything
        cluster.start()
        assert final_statuses(cluster, got["auditor"], got["mission_of"]) == reference["final"]
        assert transitions_by_mission(cluster, got["auditor"], got["mission_of"]) == reference["transitions"]
        soak_report[f"pg_sigkill_{apis}_apis"] = {
            "apis": apis, "workers": 2, "kills": got["struck"] + cluster.kills[-1:], "missions": MISSIONS,
            "tuples": MISSIONS * TUPLES, "admitted_concurrently": got["admitted_concurrently"],
            "client_retries": got["acks"].retries, "ledger_entries": got["entries"],
            "status_changes": sum(len(t) for t in got["transitions"].values())}
    finally:
        cluster.stop()
    cli_verify(cluster)


def database_restarts(pg: PrivatePostgres, restarts: int, seed: int, probe: dict[str, Any]) -> Fault:
    """Stop the database (a crash: `pg_ctl -m immediate`) at progress points, probe the API while it is down,
    start it again."""
    rng = random.Random(seed)

    def run(target: Any, acks: Acks, total: int) -> list[str]:
        for n in range(1, restarts + 1):
            goal = total * n / (restarts + 1) + rng.uniform(0, total / (4 * (restarts + 1)))
            wait_acked(acks, goal, f"before database restart {n}")
            pg.stop("immediate")
            try:
                for s in target.apis:  # every API process is up and says so, with the database down
                    r = httpx.post(s.url + "/v1/admissions", content=b"{}", timeout=30, trust_env=False,
                                   headers={"Authorization": f"Bearer {probe['fleet']}",
                                            "Content-Type": "application/json"})
                    probe["down"].append(r.status_code)
                    probe["ready_down"].append(httpx.get(s.url + "/readyz", timeout=30, trust_env=False).status_code)
                time.sleep(rng.uniform(0.5, 1.5))
            finally:
                pg.start()
        return ["database"] * restarts
    return run


def test_database_restarted_under_load_answers_503_then_recovers(tmp_path: Path, reference: dict[str, Any],
                                                                soak_report: Any) -> None:
    restarts = max(1, KILLS - 1)
    pg = PrivatePostgres().init()
    try:
        url = pg.database("veriros_restart")
        cluster = Cluster(tmp_path / "ca", url, apis=2, workers=2, seed=3).start()
        try:
            probe: dict[str, Any] = {"fleet": cluster.token("fleet"), "down": [], "ready_down": []}
            got = mixed_run(cluster, database_restarts(pg, restarts, seed=11, probe=probe))
            assert probe["down"] and set(probe["down"]) == {503}, f"with the database down: {probe['down']}"
            assert set(probe["ready_down"]) == {503}, f"/readyz with the database down: {probe['ready_down']}"
            assert cluster.all_alive(), "a process died when the database went away"
            same_as_reference(got, reference)
            wait_healthy(cluster)
            soak_report["pg_database_restart"] = {
                "restarts": restarts, "apis": 2, "workers": 2, "missions": MISSIONS, "tuples": MISSIONS * TUPLES,
                "admitted_concurrently": got["admitted_concurrently"], "client_retries": got["acks"].retries,
                "answers_while_down": sorted(set(probe["down"])), "ledger_entries": got["entries"]}
        finally:
            cluster.stop()
        cli_verify(cluster)
    finally:
        pg.destroy()
