"""End to end: real rosbag2 files (.db3 and .mcap) replayed by `veriros-bridge` against a real `veriros serve`.

A mission whose legs finish in time stays `valid`; 8 % perception failures against a 5 % bound end
`revoked`; legs that overrun degrade and then revoke. A bridge started with the CA down, or killed mid-run,
delivers every tuple exactly once when the CA is back.
"""

from __future__ import annotations

import json
import re
import sqlite3
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from veriros_bridge.synth import BagWriter

from tests.conftest import CASES
from tests.e2e.conftest import Server, server  # noqa: F401 - the fixture

BRIDGE = str(Path(sys.executable).with_name("veriros-bridge"))
S = 1_000_000_000
T0 = 1_700_000_000 * S  # recordings carry wall-clock time stamps; mission time starts at mission_start


def bridge(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run([BRIDGE, *args], capture_output=True, text=True, timeout=timeout, check=False)


def admit(srv: Server, fleet: str, request: dict[str, Any]) -> dict[str, Any]:
    with srv.client(fleet) as c:
        r = c.post("/v1/admissions", json=request)
    assert r.status_code == 201, r.text
    cert: dict[str, Any] = r.json()["certificate"]
    return cert


def evidence(srv: Server, fleet: str, cert_id: str) -> list[dict[str, Any]]:
    with srv.client(fleet) as c:
        r = c.get(f"/v1/certificates/{cert_id}/evidence")
    assert r.status_code == 200, r.text
    return [json.loads(line) for line in r.text.splitlines() if line]


def settled_status(srv: Server, cert_id: str, through: int, timeout: float = 20) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    with srv.client() as c:
        while True:
            st: dict[str, Any] = c.get(f"/v1/certificates/{cert_id}/status").json()
            if st["evaluated_through"] >= through or time.monotonic() > deadline:
                return st
            time.sleep(0.05)


def transitions(srv: Server, cert_id: str) -> list[str]:
    auditor = srv.token("auditor")
    with srv.client(auditor) as c:
        lines = c.get("/v1/ledger/entries", params={"from": 1, "limit": 100000}).text.splitlines()
    out = []
    for line in lines:
        e = json.loads(line)
        if e.get("certificate_id") == cert_id and isinstance(e.get("body"), dict) and "status" in e["body"] \
                and "previous" in e["body"]:
            out.append(e["body"]["status"])
    return out


def replay_args(bag: Path, srv: Server, token: str, cert_id: str, spool: Path, *extra: str) -> list[str]:
    return ["replay", str(bag), "--server", srv.url, "--token", token, "--certificate", cert_id,
            "--spool", str(spool), *extra]


def summary(out: subprocess.CompletedProcess[str]) -> dict[str, Any]:
    assert out.stdout.strip(), out.stderr
    doc: dict[str, Any] = json.loads(out.stdout.strip().splitlines()[-1])
    return doc


SPEED = {"id": "speed_limit", "kind": "stl", "stl": "always(speed <= 1.5)",
         "signals": {"speed": "/odom:twist.twist.linear.x"}, "min_slack": 0.2}


def mission_a_bag(path: Path, storage: str, leg_times: tuple[float, ...] = (3.5, 6.5, 11.2),
                  speeds: int = 120) -> None:
    """Case A recorded: mission start, /odom at 10 Hz (never above 1.2 m/s), the three legs completing."""
    with BagWriter(path, storage=storage) as w:
        w.write("/odom", "nav_msgs/msg/Odometry", T0 - S // 2, {"twist.twist.linear.x": 9.9})  # before the start
        w.write("/veriros/mission_start", "std_msgs/msg/Empty", T0)
        events = [(T0 + i * S // 10, "/odom", "nav_msgs/msg/Odometry",
                   {"twist.twist.linear.x": 0.8 + 0.4 * ((i % 7) / 6)}) for i in range(speeds)]
        events += [(T0 + int(t * S), "/veriros/leg_done", "std_msgs/msg/String", {"data": f"leg-{k + 1}"})
                   for k, t in enumerate(leg_times)]
        events += [(T0 + 5 * S, "/tf", "std_msgs/msg/String", {"data": "unrelated"})]
        for ts, topic, typ, fields in sorted(events, key=lambda e: e[0]):
            w.write(topic, typ, ts, fields)


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_legs_in_time_stay_valid(server: Server, tmp_path: Path, storage: str) -> None:  # noqa: F811
    fleet, robot = server.token("fleet"), server.token("robot", "amr-a")
    req = {**CASES["A"]["request"], "properties": {"timing": [{"id": "leg_deadlines"}, SPEED]}}
    cert = admit(server, fleet, req)
    bag = tmp_path / f"case_a_{storage}"
    mission_a_bag(bag, storage)
    out = bridge(*replay_args(bag, server, robot, cert["id"], tmp_path / "spool", "--stl-period", "0.1",
                              "--config-sha256", req["bindings"]["config_sha256"], "--give-up-after", "30"))
    assert out.returncode == 0, out.stderr
    s = summary(out)
    assert s["produced"] == s["acknowledged"] == 123 and s["left_in_spool"] == 0 and s["duplicates"] == 0
    assert s["stl"]["speed_limit"]["engine"] == "streaming"

    got = evidence(server, fleet, cert["id"])
    legs = [(e["job_id"], e["t"], e["robustness"]) for e in got if e["property_id"] == "leg_deadlines"]
    assert legs == [("leg-1", 3.5, 2.5), ("leg-2", 6.5, 4.5), ("leg-3", 11.2, 2.8)]  # d_i - t, as the paper
    speeds = [e for e in got if e["property_id"] == "speed_limit"]
    assert len(speeds) == 120 and min(e["robustness"] for e in speeds) == pytest.approx(0.3)
    assert [e["seq"] for e in got] == list(range(1, 124))
    assert all(e["pta_hash"] == cert["payload"]["pta"]["hash"] for e in got)
    st = settled_status(server, cert["id"], s["ledger_head"]["seq"])
    assert st["status"] == "valid" and st["reason"] is None


def perception_bag(path: Path, storage: str, trials: int, failures_per_25: int) -> None:
    with BagWriter(path, storage=storage) as w:
        w.write("/veriros/mission_start", "std_msgs/msg/Empty", T0)
        for i in range(trials):
            failed = (i % 25) in {12 * k for k in range(failures_per_25)}
            w.write("/perception/ok", "std_msgs/msg/Bool", T0 + (i + 1) * S // 20, {"data": not failed})
            if i % 100 == 0:
                w.write("/odom", "nav_msgs/msg/Odometry", T0 + (i + 1) * S // 20 + 1)


def test_eight_percent_perception_failures_against_a_five_percent_bound_revoke(
        server: Server, tmp_path: Path, storage: str = "mcap") -> None:  # noqa: F811
    fleet, robot = server.token("fleet"), server.token("robot", "amr-c")
    req = CASES["C"]["request"]
    cert = admit(server, fleet, req)
    bag = tmp_path / f"perception_{storage}"
    perception_bag(bag, storage, trials=1000, failures_per_25=2)  # 2 in every 25 = 8 %
    out = bridge(*replay_args(bag, server, robot, cert["id"], tmp_path / "spool",
                              "--config-sha256", req["bindings"]["config_sha256"]))
    assert out.returncode == 5, out.stderr  # everything delivered, and the certificate is revoked
    s = summary(out)
    assert s["acknowledged"] == 1000 and s["ok"] is False
    assert (s["status"], s["reason"], s["status_verified"]) == ("revoked", "probabilistic", True)
    got = evidence(server, fleet, cert["id"])
    fails = sum(e["counters"]["failures"] for e in got)
    assert len(got) == 1000 and fails == 80 and all(e["counters"]["trials"] == 1 for e in got)
    st = settled_status(server, cert["id"], s["ledger_head"]["seq"])
    assert st["status"] == "revoked" and st["reason"] == "probabilistic" and st["property_id"] == "perception_fail"
    assert transitions(server, cert["id"])[-1] == "revoked"


def test_legs_that_overrun_degrade_and_then_revoke(server: Server, tmp_path: Path) -> None:  # noqa: F811
    fleet, robot = server.token("fleet"), server.token("robot", "amr-a")
    req = CASES["A"]["request"]
    cert = admit(server, fleet, req)
    bag = tmp_path / "overrun.mcap"
    # Each leg completes 0.5 s before its deadline: robustness 0.5 < alpha * min_slack = 1.2 -> fail; k = 3.
    writer_dir = tmp_path / "overrun"
    mission_a_bag(writer_dir, "mcap", leg_times=(5.5, 10.5, 13.5), speeds=5)
    mcap = next(writer_dir.glob("*.mcap"))
    mcap.rename(bag)  # a bare .mcap file (no metadata.yaml) replays too
    out = bridge(*replay_args(bag, server, robot, cert["id"], tmp_path / "spool",
                              "--config-sha256", req["bindings"]["config_sha256"]))
    assert out.returncode == 5, out.stderr
    s = summary(out)
    assert s["status"] == "revoked" and s["reason"] == "robustness" and "is revoked (robustness)" in out.stderr
    st = settled_status(server, cert["id"], s["ledger_head"]["seq"])
    assert st["status"] == "revoked" and st["reason"] == "robustness"
    assert transitions(server, cert["id"]) == ["degraded", "revoked"]
    legs = [e["robustness"] for e in evidence(server, fleet, cert["id"]) if e["property_id"] == "leg_deadlines"]
    assert legs == [0.5, 0.5, 0.5]


def spooled(spool: Path, cert_id: str) -> int:
    db = spool / f"{cert_id}.sqlite"
    if not db.exists():
        return -1
    with sqlite3.connect(f"file:{db}?mode=ro", uri=True) as conn:
        try:
            return int(conn.execute("SELECT count(*) FROM outbox").fetchone()[0])
        except sqlite3.OperationalError:
            return -1


def wait_for(predicate: Any, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, what
        time.sleep(0.05)


def test_bridges_started_while_the_ca_is_down_deliver_everything_exactly_once(
        server: Server, tmp_path: Path) -> None:  # noqa: F811
    fleet, robot = server.token("fleet"), server.token("robot", "amr-c")
    req = CASES["C"]["request"]
    cached, fresh = admit(server, fleet, req), admit(server, fleet, req)
    spool = tmp_path / "spool"
    # The robot fetched (and verified) one certificate while it had connectivity; the other it never saw.
    f = bridge("fetch", "--server", server.url, "--token", robot, "--certificate", cached["id"], "--spool", str(spool))
    assert f.returncode == 0, f.stderr
    bag = tmp_path / "trials"
    perception_bag(bag, "sqlite3", trials=600, failures_per_25=0)
    server.stop()
    args = ("--config-sha256", req["bindings"]["config_sha256"])
    procs = [subprocess.Popen([BRIDGE, *replay_args(bag, server, robot, c["id"], spool, *args)], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for c in (cached, fresh)]
    try:
        # With the CA down, the bridge holding a verified certificate spools the whole recording...
        wait_for(lambda: spooled(spool, cached["id"]) == 600, 60, "the cached bridge did not spool its tuples")
        time.sleep(1.0)
        assert all(p.poll() is None for p in procs), "a bridge gave up while the CA was down"
        assert spooled(spool, fresh["id"]) <= 0  # ...the other waits for its certificate
        server.start()
        outs = [p.communicate(timeout=120) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    for p, (stdout, stderr) in zip(procs, outs, strict=True):
        assert p.returncode == 0, stderr
        assert json.loads(stdout.strip().splitlines()[-1])["left_in_spool"] == 0
    for c in (cached, fresh):
        got = evidence(server, fleet, c["id"])
        assert sorted(e["seq"] for e in got) == list(range(1, 601)), "a tuple is missing or counted twice"
    assert "retrying" in outs[0][1]


def test_a_bridge_killed_mid_run_resumes_and_nothing_is_lost_or_counted_twice(
        server: Server, tmp_path: Path) -> None:  # noqa: F811
    fleet, robot = server.token("fleet"), server.token("robot", "amr-c")
    req = CASES["C"]["request"]
    cert = admit(server, fleet, req)
    bag = tmp_path / "trials.mcap"
    perception_bag(tmp_path / "trials", "mcap", trials=400, failures_per_25=0)  # 20 s of trials at 20 Hz
    next((tmp_path / "trials").glob("*.mcap")).rename(bag)
    spool = tmp_path / "spool"
    args = replay_args(bag, server, robot, cert["id"], spool, "--config-sha256", req["bindings"]["config_sha256"])
    p = subprocess.Popen([BRIDGE, *args, "--rate", "10"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wait_for(lambda: len(evidence(server, fleet, cert["id"])) >= 50, 60, "no evidence arrived")
    p.kill()  # SIGKILL: no cleanup at all
    p.wait(timeout=30)
    before = len(evidence(server, fleet, cert["id"]))
    assert 50 <= before < 400
    out = bridge(*args)
    assert out.returncode == 0, out.stderr
    s = summary(out)
    assert s["skipped_already_spooled"] >= before
    got = evidence(server, fleet, cert["id"])
    assert sorted(e["seq"] for e in got) == list(range(1, 401))
    assert len({e["seq"] for e in got}) == len(got) == 400


def test_a_4xx_stops_the_bridge_with_the_tuples_kept(server: Server, tmp_path: Path) -> None:  # noqa: F811
    fleet = server.token("fleet")
    cert = admit(server, fleet, CASES["C"]["request"])
    other_robot = server.token("robot", "someone-else")
    bag = tmp_path / "trials"
    perception_bag(bag, "sqlite3", trials=10, failures_per_25=0)
    out = bridge(*replay_args(bag, server, other_robot, cert["id"], tmp_path / "spool"))
    assert out.returncode == 3 and "HTTP 403" in out.stderr  # it may not even read another robot's certificate
    robot = server.token("robot", "amr-c")
    f = tmp_path / "cert.jws"
    f.write_text(cert["jws"])
    jwks = tmp_path / "jwks.json"
    with server.client() as c:
        jwks.write_text(c.get("/.well-known/jwks.json").text)
    # Offline start from files, then the CA refuses the evidence (another robot's token): exit 3, tuples kept.
    out = bridge(*replay_args(bag, server, other_robot, cert["id"], tmp_path / "spool2", "--certificate-file",
                              str(f), "--jwks", str(jwks)))
    # How many it spooled before the refusal came back depends on timing; what it read is kept, never lost.
    assert out.returncode == 3 and "403" in out.stderr and re.search(r"\b([1-9]|10) tuples left in ", out.stderr)
    out = bridge(*replay_args(bag, server, robot, cert["id"], tmp_path / "spool2", "--certificate-file", str(f),
                              "--jwks", str(jwks)))
    assert out.returncode == 0 and summary(out)["acknowledged"] == 10
    assert len(evidence(server, fleet, cert["id"])) == 10
