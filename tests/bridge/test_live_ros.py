"""Live mode on real ROS 2: real rclpy / Fast DDS publisher nodes, `veriros-bridge live`, a real `veriros serve`.

Every published leg, perception trial and STL sample must become exactly one tuple in the CA's ledger. The
publishers run in this process on their own rclpy context; the bridge is a child process, stopped with
SIGINT or SIGTERM. Each test uses its own ROS domain id so parallel runs do not see each other's topics.
Durations: VERIROS_ROS_OUTAGE_S (default 20) is how long the CA is down in the outage test,
VERIROS_ROS_BURST (default 10000) how many messages the burst test publishes.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

rclpy = pytest.importorskip("rclpy", reason="rclpy cannot be imported (install the bridge's [ros] extra)")

from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402

from tests.e2e.conftest import Server  # noqa: E402

pytestmark = pytest.mark.ros

BRIDGE = str(Path(sys.executable).with_name("veriros-bridge"))
OUTAGE_S = float(os.environ.get("VERIROS_ROS_OUTAGE_S", "20"))
BURST = int(os.environ.get("VERIROS_ROS_BURST", "10000"))
CONFIG = "c" * 64
RELIABLE_ALL = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)
LATCHED = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)


def request(legs: int = 3, *, policy: dict[str, Any] | None = None, robot: str = "amr-live") -> dict[str, Any]:
    """Legs with generous deadlines, a perception property and a speed invariant over /odom."""
    jobs = [{"id": f"leg-{i + 1}", "release": 0, "wcet": 1, "deadline": 1000} for i in range(legs)]
    return {"robot_id": robot, "jobs": jobs,
            "properties": {"timing": [{"id": "leg_deadlines"},
                                      {"id": "speed_limit", "kind": "stl", "stl": "always(speed <= 1.5)",
                                       "signals": {"speed": "/odom:twist.twist.linear.x"}, "min_slack": 0.2}],
                           "probabilistic": [{"id": "perception", "bound": 0.05}]},
            "bindings": {"config_sha256": CONFIG}, **({"policy": policy} if policy else {})}


class Graph:
    """Publisher and subscriber nodes of this test on their own rclpy context, spun in a thread."""

    def __init__(self, domain: int) -> None:
        self.context = rclpy.context.Context()
        rclpy.init(context=self.context, domain_id=domain,
                   signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
        self.node = rclpy.create_node("veriros_test_robot", context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._spin = threading.Thread(target=self._spinner, daemon=True)
        self._spin.start()

    def _spinner(self) -> None:
        while self.context.ok():
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception:  # noqa: BLE001 - the context was shut down under the spinner at teardown
                return

    def publisher(self, msg_type: Any, topic: str, qos: QoSProfile = RELIABLE_ALL) -> Any:
        return self.node.create_publisher(msg_type, topic, qos)

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)
        self._spin.join(5)


def wait_for(cond: Callable[[], bool], timeout: float, what: str,
             state: Callable[[], Any] | None = None) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}"
                                 + (f"; now {state()}" if state else ""))
        time.sleep(0.05)


# Fast DDS maps a domain id to UDP ports 7400 + 250 * id (+ offsets), so ids stay below 233. Tests of one pytest
# process run one after another; parallel processes (pytest-xdist workers gw0, gw1, ..., or another checkout's
# suite) must not meet: each xdist worker draws from its own band of ids, at random within it.
_DOMAIN_BAND = 40


@pytest.fixture
def domain() -> int:
    worker = os.environ.get("PYTEST_XDIST_WORKER", "")
    band = int(worker[2:]) % 5 if worker.startswith("gw") else 0
    return 1 + band * _DOMAIN_BAND + random.Random().randrange(_DOMAIN_BAND)


@pytest.fixture
def graph(domain: int) -> Iterator[Graph]:
    g = Graph(domain)
    try:
        yield g
    finally:
        g.close()


@pytest.fixture(scope="module")
def ca(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    srv = Server(tmp_path_factory.mktemp("ca")).start()  # one CA for the module: a start costs seconds
    try:
        yield srv
    finally:
        srv.stop()


def ros_env(domain: int) -> dict[str, str]:
    return {**os.environ, "ROS_DOMAIN_ID": str(domain), "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}


def start_bridge(ca: Server, token: str, cert_id: str, tmp_path: Path, domain: int,
                 *extra: str) -> subprocess.Popen[str]:
    token_file = tmp_path / "robot.token"
    token_file.write_text(token + "\n")
    args = [BRIDGE, "live", "--server", ca.url, "--token-file", str(token_file), "--certificate", cert_id,
            "--spool", str(tmp_path / "spool"), "--config-sha256", CONFIG, "--stl-period", "0.01",
            "--status-poll", "0.2", "--status-period", "1", "--discovery-period", "0.2", *extra]
    return subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ros_env(domain))


def stop_bridge(proc: subprocess.Popen[str], sig: int = signal.SIGINT, timeout: float = 60) -> tuple[int, dict[str, Any], str]:
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=timeout)
    assert "Traceback" not in err, err
    summary: dict[str, Any] = json.loads(out.strip().splitlines()[-1]) if out.strip() else {}
    return proc.returncode, summary, err


def finish(proc: subprocess.Popen[str], timeout: float = 120) -> tuple[str, str]:
    """The bridge's output once it exits by itself; killed (and the test failed with its log) if it does not."""
    try:
        return proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        raise AssertionError(f"the bridge did not exit within {timeout} s:\n{err[-3000:]}") from None


def admit(ca: Server, req: dict[str, Any]) -> tuple[str, str]:
    with ca.client(ca.token("fleet")) as c:
        r = c.post("/v1/admissions", json=req)
    assert r.status_code == 201, r.text
    return r.json()["certificate"]["id"], ca.token("robot", req["robot_id"])


def ledger_tuples(ca: Server, cert_id: str) -> list[dict[str, Any]]:
    with ca.client(ca.token("auditor")) as c:
        r = c.get(f"/v1/certificates/{cert_id}/evidence")
    assert r.status_code == 200, r.text
    return [json.loads(line) for line in r.text.splitlines() if line]


def by_property(tuples: list[dict[str, Any]]) -> dict[str, int]:
    out: dict[str, int] = {}
    for t in tuples:
        out[t["property_id"]] = out.get(t["property_id"], 0) + 1
    return out


def publish(pub: Any, msg: Any) -> None:
    """Publish as fast as DDS takes it: a keep-all writer whose reader lags refuses for a moment (backpressure)."""
    from rclpy._rclpy_pybind11 import RCLError

    while True:
        try:
            pub.publish(msg)
            return
        except RCLError:
            time.sleep(0.001)


def wait_subscribed(pub: Any, timeout: float = 30) -> None:
    wait_for(lambda: pub.get_subscription_count() > 0, timeout, f"the bridge to subscribe {pub.topic_name}")


def test_latched_start_late_topic_and_sigint(ca: Server, graph: Graph, domain: int, tmp_path: Path) -> None:
    from nav_msgs.msg import Odometry
    from std_msgs.msg import Bool, Empty, String

    cert_id, token = admit(ca, request(3))
    start = graph.publisher(Empty, "/veriros/mission_start", LATCHED)
    start.publish(Empty())  # published once, before the bridge exists: only transient-local delivers it
    legs = graph.publisher(String, "/veriros/leg_done")
    proc = start_bridge(ca, token, cert_id, tmp_path, domain)
    try:
        wait_subscribed(legs)
        for i in range(3):
            legs.publish(String(data=f"leg-{i + 1}"))
        # topics that appear only after the bridge started
        ok = graph.publisher(Bool, "/perception/ok")
        odom = graph.publisher(Odometry, "/odom")
        wait_subscribed(ok)
        wait_subscribed(odom)
        for i in range(50):
            ok.publish(Bool(data=i % 25 != 24))
            m = Odometry()
            m.twist.twist.linear.x = 0.5 + i / 100
            odom.publish(m)
        want = {"leg_deadlines": 3, "perception": 50, "speed_limit": 50}
        wait_for(lambda: by_property(ledger_tuples(ca, cert_id)) == want, 120, "every tuple",
                 lambda: by_property(ledger_tuples(ca, cert_id)))
    finally:
        code, summary, err = stop_bridge(proc, signal.SIGINT)
    assert code == 0, err
    assert summary["left_in_spool"] == 0 and summary["status"] == "valid" and summary["status_verified"] is True
    assert summary["before_mission_start"] == 0
    got = ledger_tuples(ca, cert_id)
    assert [t["seq"] for t in got] == list(range(1, 104))  # exactly once, in order
    assert sorted(t["job_id"] for t in got if t["property_id"] == "leg_deadlines") == ["leg-1", "leg-2", "leg-3"]
    assert sum(t["counters"]["failures"] for t in got if t["property_id"] == "perception") == 2


def test_burst_as_fast_as_the_publisher_can_then_sigterm(ca: Server, graph: Graph, domain: int,
                                                          tmp_path: Path) -> None:
    from std_msgs.msg import Bool, Empty

    cert_id, token = admit(ca, request(1))
    start = graph.publisher(Empty, "/veriros/mission_start", LATCHED)
    start.publish(Empty())
    ok = graph.publisher(Bool, "/perception/ok")
    proc = start_bridge(ca, token, cert_id, tmp_path, domain, "--drain-timeout", "60")
    try:
        wait_subscribed(ok)
        for _ in range(max(1, BURST // 5)):
            publish(ok, Bool(data=True))
        # SIGTERM while the bridge is still sending: it must stop reading, drain the spool and exit 0
        wait_for(lambda: len(ledger_tuples(ca, cert_id)) > 0, 60, "the first tuples")
    finally:
        code, summary, err = stop_bridge(proc, signal.SIGTERM, timeout=120)
    got = ledger_tuples(ca, cert_id)
    received = summary.get("received")
    assert code == 0, err
    assert summary["left_in_spool"] == 0
    # nothing the bridge received was lost; what it had not received yet when told to stop is still in DDS
    assert len(got) == summary["produced"] == received - 1 == summary["messages"] - 1  # - the mission start
    assert [t["seq"] for t in got] == list(range(1, len(got) + 1))


def test_burst_every_message_reaches_the_ledger(ca: Server, graph: Graph, domain: int, tmp_path: Path) -> None:
    from std_msgs.msg import Bool, Empty

    cert_id, token = admit(ca, request(1))
    graph.publisher(Empty, "/veriros/mission_start", LATCHED).publish(Empty())
    ok = graph.publisher(Bool, "/perception/ok")
    proc = start_bridge(ca, token, cert_id, tmp_path, domain)
    try:
        wait_subscribed(ok)
        t0 = time.monotonic()
        for i in range(BURST):
            publish(ok, Bool(data=i % 50 != 49))
        published_s = time.monotonic() - t0
        wait_for(lambda: len(ledger_tuples(ca, cert_id)) >= BURST, 120, f"{BURST} tuples")
    finally:
        code, summary, err = stop_bridge(proc, signal.SIGINT)
    assert code == 0, err
    got = ledger_tuples(ca, cert_id)
    assert len(got) == BURST and summary["received"] == BURST + 1, (published_s, summary)
    assert sum(t["counters"]["failures"] for t in got) == BURST // 50


def test_ca_down_in_the_middle_spools_then_drains(ca: Server, graph: Graph, domain: int, tmp_path: Path) -> None:
    from std_msgs.msg import Bool, Empty

    cert_id, token = admit(ca, request(1))
    graph.publisher(Empty, "/veriros/mission_start", LATCHED).publish(Empty())
    ok = graph.publisher(Bool, "/perception/ok")
    proc = start_bridge(ca, token, cert_id, tmp_path, domain)
    sent = 0
    try:
        wait_subscribed(ok)
        for _ in range(100):
            publish(ok, Bool(data=True))
            sent += 1
        wait_for(lambda: len(ledger_tuples(ca, cert_id)) == 100, 120, "the first 100 tuples",
                 lambda: len(ledger_tuples(ca, cert_id)))
        ca.stop()
        outage_end = time.monotonic() + OUTAGE_S
        while time.monotonic() < outage_end:  # the robot goes on while the CA is down
            publish(ok, Bool(data=True))
            sent += 1
            time.sleep(0.01)
        pending = json.loads(subprocess.run(
            [BRIDGE, "pending", "--certificate", cert_id, "--spool", str(tmp_path / "spool")],
            capture_output=True, text=True, timeout=60, check=True).stdout)["pending"]
        assert pending > 0  # spooled to disk, not held in memory
        ca.start()
        wait_for(lambda: len(ledger_tuples(ca, cert_id)) == sent, 90, f"{sent} tuples after the outage")
    finally:
        code, summary, err = stop_bridge(proc, signal.SIGINT)
    assert code == 0, err
    got = ledger_tuples(ca, cert_id)
    assert [t["seq"] for t in got] == list(range(1, sent + 1)) and summary["left_in_spool"] == 0


def test_wrongly_named_message_type_is_a_clear_error(ca: Server, domain: int, tmp_path: Path) -> None:
    cert_id, token = admit(ca, request(1))
    proc = start_bridge(ca, token, cert_id, tmp_path, domain, "--message-type", "/veriros/leg_done=std_msgs/msg/Strng")
    out, err = finish(proc)
    assert proc.returncode == 1 and "Traceback" not in err
    assert "message type 'std_msgs/msg/Strng' does not exist: std_msgs.msg has no Strng" in err


def test_leg_done_of_a_type_without_a_string_is_a_clear_error(ca: Server, graph: Graph, domain: int,
                                                               tmp_path: Path) -> None:
    from std_msgs.msg import Empty, Int32

    cert_id, token = admit(ca, request(1))
    graph.publisher(Empty, "/veriros/mission_start", LATCHED).publish(Empty())
    legs = graph.publisher(Int32, "/veriros/leg_done")
    proc = start_bridge(ca, token, cert_id, tmp_path, domain)
    wait_subscribed(legs)
    deadline = time.monotonic() + 120
    while proc.poll() is None and time.monotonic() < deadline:  # until the bridge has its mission start
        legs.publish(Int32(data=1))
        time.sleep(0.2)
    out, err = finish(proc)
    assert proc.returncode == 1 and "Traceback" not in err
    assert "leg_done on /veriros/leg_done: field 'data' is not a string job id" in err


def test_status_topic_goes_ok_warn_error_as_evidence_degrades_then_revokes(ca: Server, graph: Graph, domain: int,
                                                                          tmp_path: Path) -> None:
    from diagnostic_msgs.msg import DiagnosticArray
    from std_msgs.msg import Empty, String

    # leg-2 and leg-3 must finish within 0.02 s of the mission start: published later, each one fails
    req = {"robot_id": "amr-status", "jobs": [{"id": "leg-1", "release": 0, "wcet": 1, "deadline": 1000},
                                              {"id": "leg-2", "release": 0, "wcet": 0.005, "deadline": 0.02},
                                              {"id": "leg-3", "release": 0, "wcet": 0.005, "deadline": 0.03}],
           "policy": {"k": 2}}
    cert_id, token = admit(ca, req)
    seen: list[tuple[int, str, dict[str, str]]] = []
    graph.node.create_subscription(
        DiagnosticArray, "/veriros/status",
        lambda m: seen.append((m.status[0].level[0], m.status[0].name, {kv.key: kv.value for kv in m.status[0].values})),
        LATCHED)
    graph.publisher(Empty, "/veriros/mission_start", LATCHED).publish(Empty())
    legs = graph.publisher(String, "/veriros/leg_done")
    proc = start_bridge(ca, token, cert_id, tmp_path, domain)
    try:
        wait_subscribed(legs)
        wait_for(lambda: bool(seen), 30, "a first status")
        legs.publish(String(data="leg-1"))
        time.sleep(0.1)
        legs.publish(String(data="leg-2"))
        wait_for(lambda: seen[-1][0] == 1, 30, "WARN (degraded)")
        legs.publish(String(data="leg-3"))
        wait_for(lambda: seen[-1][0] == 2, 30, "ERROR (revoked)")
    finally:
        code, summary, err = stop_bridge(proc, signal.SIGINT)
    levels = [lv for lv, _, _ in seen]
    first_of = [lv for i, lv in enumerate(levels) if i == 0 or levels[i - 1] != lv]
    assert first_of == [0, 1, 2], seen
    assert all(name == f"veriros: {cert_id}" for _, name, _ in seen)
    final = seen[-1][2]
    assert final["status"] == "revoked" and final["reason"] == "robustness" and final["property_id"] == "leg_deadlines"
    assert final["certificate_id"] == cert_id and int(final["evaluated_through"]) >= 3
    assert code == 5 and summary["status"] == "revoked", err  # all delivered, but the certificate is revoked


def test_status_unverified_when_the_ca_is_gone(graph: Graph, domain: int, tmp_path: Path) -> None:
    from diagnostic_msgs.msg import DiagnosticArray

    ca = Server(tmp_path / "ca", env={"VERIROS_STATUS_TTL_S": "2"}).start()  # statuses fresh for 2 s only
    try:
        cert_id, token = admit(ca, request(1))
        seen: list[tuple[int, str, dict[str, str]]] = []
        graph.node.create_subscription(
            DiagnosticArray, "/veriros/status",
            lambda m: seen.append((m.status[0].level[0], m.status[0].message,
                                   {kv.key: kv.value for kv in m.status[0].values})), LATCHED)
        proc = start_bridge(ca, token, cert_id, tmp_path, domain, "--drain-timeout", "1")
        try:
            wait_for(lambda: bool(seen) and seen[-1][0] == 0, 30, "OK")
            ca.kill()  # silence is not health: once the last verified status expires, ERROR
            wait_for(lambda: seen[-1][0] == 2, 30, "ERROR status_unverified")
        finally:
            code, summary, err = stop_bridge(proc, signal.SIGINT)
    finally:
        ca.stop()
    level, message, values = seen[-1]
    assert message == "status_unverified" and values["reason"] == "status_unverified"
    assert values["certificate_id"] == cert_id
    assert summary["status_verified"] is False and code == 0, err
