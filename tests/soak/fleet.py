"""A scripted fleet for the soak runs: missions, deterministic evidence scripts, retrying robots, and readers
that turn the ledger into run-independent facts (so a killed run can be compared with an uninterrupted one)."""

from __future__ import annotations

import json
import random
import threading
import time
from dataclasses import dataclass, field
from decimal import Decimal
from typing import Any

import httpx

from app import jsonio
from tests.e2e.conftest import Server

PASS, FAIL = Decimal("2"), Decimal("0.5")          # case A: alpha 0.5 x min_slack 2.4 = threshold 1.2
LEGS = ("leg-1", "leg-2", "leg-3")


def robot_tokens(srv: Server, robot_ids: list[str]) -> dict[str, str]:
    """Robot tokens written straight into the server's database (what `veriros token create` does, without a
    process per token); SPEC §9: a token created while the server runs works at once."""
    from sqlmodel import Session

    from app.auth import create_token
    from app.config import Settings
    from app.db import make_engine

    engine = make_engine(Settings(data_dir=srv.data_dir, db_url=srv.env.get("VERIROS_DB_URL")).database_url)
    try:
        with Session(engine) as s:
            return {rid: create_token(s, "robot", rid)[0] for rid in robot_ids}
    finally:
        engine.dispose()


def mission(i: int, *, probabilistic: bool = False) -> dict[str, Any]:
    """Case A's job set for robot `soak-r{i}`, optionally with a perception property (SPEC §7)."""
    req: dict[str, Any] = {
        "mission_id": f"soak-{i}", "robot_id": f"soak-r{i}",
        "jobs": [{"id": "leg-1", "release": 0, "wcet": Decimal("3.6"), "deadline": 6},
                 {"id": "leg-2", "release": 4, "wcet": 2, "deadline": 11},
                 {"id": "leg-3", "release": 8, "wcet": 3, "deadline": 14}],
        "properties": {"timing": [{"id": "leg_deadlines"}]},
        "policy": {"k": 3},
    }
    if probabilistic:
        req["properties"]["probabilistic"] = [{"id": "perception", "bound": Decimal("0.05")}]
    return req


def fails(i: int, seq: int) -> bool:
    """Which leg tuples fail, per mission: never, isolated, a run of k (revoked), recurring pairs, every 4th."""
    pattern = i % 5
    if pattern == 0:
        return False
    if pattern == 1:
        return seq % 10 == 0
    if pattern == 2:
        return seq in (50, 51, 52)
    if pattern == 3:
        return seq % 15 in (0, 1)
    return seq % 4 == 0


def tuple_at(i: int, cert: dict[str, Any], seq: int) -> dict[str, Any]:
    """Tuple `seq` of robot i's script; odd missions interleave perception trials (a pure function of i, seq)."""
    pta = cert["payload"]["pta"]["hash"]
    t = Decimal(seq) / 2
    if cert["payload"]["properties"].get("probabilistic") and seq % 2 == 0:
        return {"seq": seq, "t": t, "property_id": "perception", "pta_hash": pta,
                "counters": {"failures": 1 if seq % 16 == 0 else 0, "trials": 1}}
    return {"seq": seq, "t": t, "property_id": "leg_deadlines", "job_id": LEGS[seq % 3],
            "robustness": FAIL if fails(i, seq) else PASS, "pta_hash": pta}


def script(i: int, cert: dict[str, Any], n: int, first: int = 1) -> list[dict[str, Any]]:
    """Tuples first..first+n-1 of robot i's script, in order."""
    return [tuple_at(i, cert, seq) for seq in range(first, first + n)]


@dataclass
class Acks:
    """What the service acknowledged, shared by the client threads."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    tuples: dict[str, set[int]] = field(default_factory=dict)
    certs: dict[str, str] = field(default_factory=dict)            # idempotency key -> certificate id
    jws: dict[str, str] = field(default_factory=dict)              # certificate id -> jws
    errors: list[str] = field(default_factory=list)
    retries: int = 0
    latencies: dict[str, list[float]] = field(default_factory=dict)

    def note(self, kind: str, seconds: float) -> None:
        with self.lock:
            self.latencies.setdefault(kind, []).append(seconds)


def post_until_acked(srv: Server, token: str, path: str, body: Any, ok: int, acks: Acks, deadline: float,
                     headers: dict[str, str] | None = None) -> httpx.Response | None:
    """POST like the robot bridge: retry the same body on transport errors and 503 until acknowledged."""
    data = jsonio.dumps(body).encode()
    h = {"Authorization": f"Bearer {token}", "Content-Type": "application/json", **(headers or {})}
    while time.monotonic() < deadline:
        try:
            r = httpx.post(srv.url + path, content=data, headers=h, timeout=30, trust_env=False)
        except httpx.TransportError:
            with acks.lock:
                acks.retries += 1
            time.sleep(0.05)
            continue
        if r.status_code == 503:
            with acks.lock:
                acks.retries += 1
            time.sleep(0.05)
            continue
        if r.status_code != ok:
            with acks.lock:
                acks.errors.append(f"{path}: {r.status_code} {r.text[:200]}")
        return r
    with acks.lock:
        acks.errors.append(f"{path}: never acknowledged before the deadline")
    return None


def admit_scripted(srv: Any, fleet: str, missions: int) -> dict[int, dict[str, Any]]:
    """Admit missions 0..missions-1 (odd ones with a perception property); their certificates by mission."""
    from tests.security.support import post_json

    certs: dict[int, dict[str, Any]] = {}
    with srv.client(fleet) as c:
        for i in range(missions):
            r = post_json(c, "/v1/admissions", mission(i, probabilistic=i % 2 == 1))
            assert r.status_code == 201, r.text
            certs[i] = r.json()["certificate"]
    return certs


def send_script(srv: Any, token: str, i: int, cert: dict[str, Any], n: int, batch: int, acks: Acks,
                deadline: float) -> None:
    """Robot i sends tuples 1..n of its script in batches, each retried until acknowledged (into `acks.tuples`)."""
    cid = cert["id"]
    tuples = script(i, cert, n)
    for k in range(0, len(tuples), batch):
        part = tuples[k:k + batch]
        r = post_until_acked(srv, token, f"/v1/certificates/{cid}/evidence", {"tuples": part}, 202, acks, deadline)
        if r is not None and r.status_code == 202:
            with acks.lock:
                acks.tuples.setdefault(cid, set()).update(t["seq"] for t in part)


def admit_until(srv: Any, fleet: str, w: int, acks: Acks, stop: threading.Event, deadline: float) -> None:
    """A fleet client admitting new missions one after the other until `stop`, each with its own
    Idempotency-Key and retried like the bridge; the 201s go into `acks.certs` and `acks.jws`."""
    n = 0
    while not stop.is_set():
        key = f"w{w}-{n}"
        r = post_until_acked(srv, fleet, "/v1/admissions", mission(1000 + w * 10000 + n), 201, acks, deadline,
                             headers={"Idempotency-Key": key})
        if r is not None and r.status_code == 201:
            cert = r.json()["certificate"]
            with acks.lock:
                acks.certs[key] = cert["id"]
                acks.jws[cert["id"]] = cert["jws"]
        n += 1


def check_evidence(srv: Any, auditor: str, acks: Acks, mission_of: dict[str, str]) -> None:
    """Every acknowledged tuple stored, none twice, in the robot's order."""
    for cid, seqs in acks.tuples.items():
        stored = evidence_seqs(srv, auditor, cid)
        assert len(stored) == len(set(stored)), f"{mission_of[cid]}: a tuple stored twice"
        assert seqs <= set(stored), f"{mission_of[cid]}: acknowledged tuples lost: {sorted(seqs - set(stored))[:10]}"
        assert stored == sorted(stored), f"{mission_of[cid]}: evidence out of the robot's order"


def entries(srv: Server, auditor: str) -> list[dict[str, Any]]:
    """Every ledger entry (JSON lines from the auditor endpoint), bodies parsed."""
    with srv.client(auditor) as c:
        r = c.get("/v1/ledger/entries", params={"from": 1, "limit": 100000})
    assert r.status_code == 200, r.text
    out = []
    for line in r.text.splitlines():
        e = json.loads(line)
        if isinstance(e.get("body"), str):
            e["body"] = json.loads(e["body"])
        out.append(e)
    return out


def transitions_by_mission(srv: Server, auditor: str, mission_of: dict[str, str]) -> dict[str, list[tuple[Any, ...]]]:
    """Per mission, its status changes as (status, reason, property_id, previous, cause), where an evidence
    cause is named by the robot's own seq: facts that do not depend on how requests interleaved."""
    es = entries(srv, auditor)
    robot_seq = {e["seq"]: e["body"].get("seq") for e in es if e["kind"] == "evidence"}
    out: dict[str, list[tuple[Any, ...]]] = {m: [] for m in mission_of.values()}
    for e in es:
        if e["kind"] not in ("status", "revocation") or e["certificate_id"] not in mission_of:
            continue
        b = e["body"]
        cause = b.get("cause") or {}
        kind = cause.get("kind")
        named = ("evidence", robot_seq.get(cause.get("seq"))) if kind == "evidence" else (kind,)
        out[mission_of[e["certificate_id"]]].append((b.get("status"), b.get("reason"), b.get("property_id"),
                                                     b.get("previous"), named))
    return out


def wait_caught_up(srv: Server, auditor: str, cert_ids: list[str], timeout: float = 60) -> dict[str, Any]:
    """Wait until every certificate's status has been evaluated through the ledger head; return the statuses."""
    with srv.client(auditor) as c:
        head = c.get("/v1/ledger/head").json()["seq"]
        deadline = time.monotonic() + timeout
        while True:
            sts = {cid: c.get(f"/v1/certificates/{cid}/status").json() for cid in cert_ids}
            if all(s["evaluated_through"] >= head for s in sts.values()):
                return sts
            assert time.monotonic() < deadline, f"worker did not catch up to {head}: " \
                                                f"{min(s['evaluated_through'] for s in sts.values())}"
            time.sleep(0.1)


# A fault run whose service never comes back must fail, not spin: the robots give up long before this.
PROGRESS_DEADLINE_S = 900.0


def wait_acked(acks: Acks, goal: float, what: str, deadline_s: float = PROGRESS_DEADLINE_S) -> None:
    """Wait until `goal` tuples were acknowledged; fail (naming `what`) if that takes longer than `deadline_s`."""
    deadline = time.monotonic() + deadline_s
    while True:
        with acks.lock:
            done = sum(len(v) for v in acks.tuples.values())
        if done >= goal:
            return
        assert time.monotonic() < deadline, f"{what}: only {done} of {goal:.0f} tuples acknowledged in {deadline_s:.0f} s"
        time.sleep(0.01)


def killer_by_progress(srv: Any, acks: Acks, total: int, kills: int, rng: random.Random,
                       log: list[float]) -> None:
    """SIGKILL when the acknowledged tuples pass 1/(kills+1), 2/(kills+1), ... of `total` (plus jitter), so
    every kill lands while robots are sending, however fast the machine is."""
    for n in range(1, kills + 1):
        target = total * n / (kills + 1) + rng.uniform(0, total / (4 * (kills + 1)))
        wait_acked(acks, target, f"before kill {n}")
        srv.kill()
        log.append(time.monotonic())
        time.sleep(rng.uniform(0.0, 0.3))
        srv.start()


def final_statuses(srv: Any, auditor: str, mission_of: dict[str, str]) -> dict[str, Any]:
    statuses = wait_caught_up(srv, auditor, list(mission_of))
    return {mission_of[cid]: (s["status"], s["reason"], s["property_id"]) for cid, s in statuses.items()}


def evidence_seqs(srv: Server, auditor: str, cert_id: str) -> list[int]:
    with srv.client(auditor) as c:
        r = c.get(f"/v1/certificates/{cert_id}/evidence")
    assert r.status_code == 200, r.text
    return [json.loads(line)["seq"] for line in r.text.splitlines()]


def ledger_ok(srv: Server, auditor: str) -> dict[str, Any]:
    with srv.client(auditor) as c:
        v: dict[str, Any] = c.get("/v1/ledger/verify").json()
    return v


def percentile(values: list[float], p: float) -> float:
    if not values:
        return float("nan")
    s = sorted(values)
    return s[min(len(s) - 1, int(round(p / 100 * (len(s) - 1))))]


def summary_ms(values: list[float]) -> dict[str, float]:
    return {"n": len(values), "p50_ms": round(percentile(values, 50) * 1000, 2),
            "p99_ms": round(percentile(values, 99) * 1000, 2), "max_ms": round(max(values, default=0) * 1000, 2)}
