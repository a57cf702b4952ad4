"""The bridge end to end (SPEC §10: >= 1 000 messages/s of mixed topics on one core, spooling on).

A real `veriros serve` runs on CPU 1; the bridge runs in this process, pinned to CPU 0 (its producer and
sender threads share that one core). The recording (.mcap) mixes, per second: 550 /odom (nav_msgs/Odometry,
an `stl` speed property), 400 /perception/ok (std_msgs/Bool, a probabilistic property), 50 /scan
(sensor_msgs/LaserScan, not mapped: skipped unread) and the legs' /veriros/leg_done. The spool is on, with
`synchronous=FULL` (every commit fsynced). Three runs, each on a fresh certificate and spool:

* baseline: reading and deserializing the same messages with rosbags alone (the floor any replay pays);
* unpaced: the bridge as fast as it goes, from the first message to the last 202;
* paced: the recording replayed at its recorded rate (1 000 messages/s); delay from the moment a message is
  handled to the 202 that acknowledges its tuple (p50 / p99 / max), and the bridge's CPU use of its core.

Live (`--live`, SPEC §17: live, real DDS, mixed topics, spool on, >= 1 000 messages/s, 0 lost): a real
`veriros serve`, `veriros-bridge live` as its own process, and a publisher node in this process (rclpy,
Fast DDS on loopback, its own ROS domain) publishing as fast as DDS takes them, with keep-all reliable
publishers (backpressure: a refused publish is retried): 11 /odom : 8 /perception/ok : 1 /cmd_vel
(geometry_msgs/Twist, not mapped), after a latched mission start and the legs. Reported: messages/s from
the first publish to the last tuple in the ledger, the bridge's message -> 202 delays (p50/p99, from the
moment its producer handled the message), and every published mapped message counted in the ledger. The
baseline in the same run: the same publisher to a plain counting rclpy subscriber process (DDS alone).

Usage: python -m bench bench_bridge   (or python bench/bench_bridge.py [--quick] [--live])
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from veriros_bridge import runner
from veriros_bridge.adapters import BagSource, source_id
from veriros_bridge.client import CAClient
from veriros_bridge.engine import CertificateView, EvidenceEngine
from veriros_bridge.spool import Spool
from veriros_bridge.synth import BagWriter

from tests.e2e.conftest import Server

QUICK = "--quick" in sys.argv
SECONDS = 8 if QUICK else 30
S = 1_000_000_000
T0 = 1_700_000_000 * S
CONFIG = "b" * 64


def pin(pid: int, cpu: int) -> bool:
    """Pin every thread of `pid` to one CPU (taskset -a), or this process's future threads (pid 0)."""
    if os.cpu_count() is None or (os.cpu_count() or 1) < 2:
        return False
    if pid == 0:
        os.sched_setaffinity(0, {cpu})
        return True
    if shutil.which("taskset"):
        return subprocess.run(["taskset", "-a", "-cp", str(cpu), str(pid)], capture_output=True,
                              check=False).returncode == 0
    os.sched_setaffinity(pid, {cpu})
    return True


def write_bag(path: Path, seconds: int) -> dict[str, int]:
    counts: dict[str, int] = {}
    with BagWriter(path, storage="mcap") as w:
        w.write("/veriros/mission_start", "std_msgs/msg/Empty", T0)
        counts["/veriros/mission_start"] = 1
        events: list[tuple[int, str, str, dict[str, Any]]] = []
        for sec in range(seconds):
            base = T0 + sec * S
            events += [(base + i * S // 550 + 1, "/odom", "nav_msgs/msg/Odometry",
                        {"twist.twist.linear.x": 0.5 + 0.5 * ((i % 11) / 10)}) for i in range(550)]
            events += [(base + i * S // 400 + 2, "/perception/ok", "std_msgs/msg/Bool", {"data": i % 100 != 7})
                       for i in range(400)]
            events += [(base + i * S // 50 + 3, "/scan", "sensor_msgs/msg/LaserScan", {}) for i in range(50)]
        for k, frac in enumerate((0.3, 0.6, 0.9)):
            events.append((T0 + int(seconds * frac * S), "/veriros/leg_done", "std_msgs/msg/String",
                           {"data": f"leg-{k + 1}"}))
        for ts, topic, typ, fields in sorted(events, key=lambda e: e[0]):
            w.write(topic, typ, ts, fields)
            counts[topic] = counts.get(topic, 0) + 1
    return counts


def mission(seconds: int) -> dict[str, Any]:
    return {"robot_id": "amr-bench", "mission_id": "bench-bridge",
            "jobs": [{"id": f"leg-{k}", "release": 0, "wcet": 1, "deadline": seconds + 10} for k in (1, 2, 3)],
            "properties": {"timing": [{"id": "leg_deadlines"},
                                      {"id": "speed_limit", "kind": "stl", "stl": "always[0:0.1](speed <= 1.5)",
                                       "signals": {"speed": "/odom:twist.twist.linear.x"}, "min_slack": 0.2}],
                           "probabilistic": [{"id": "perception_fail", "bound": 0.05}]},
            "bindings": {"config_sha256": CONFIG}, "policy": {"k": 1000, "delta_rev_s": 100000}}


def baseline(bag: Path, topics: set[str]) -> tuple[int, float]:
    with BagSource(bag) as src:
        t0 = time.perf_counter()
        n = sum(1 for _ in src.messages(topics))
        return n, time.perf_counter() - t0


def bridge_run(srv: Server, fleet: str, robot: str, bag: Path, spool_dir: Path, rate: float) -> dict[str, Any]:
    with srv.client(fleet) as c:
        r = c.post("/v1/admissions", json=mission(SECONDS))
        assert r.status_code == 201, r.text
        cert_id = r.json()["certificate"]["id"]
    client = CAClient(srv.url, robot)
    with Spool(spool_dir, cert_id) as spool, BagSource(bag) as src:
        cert: CertificateView = runner.load_certificate(client, spool, cert_id, backoff=runner.Backoff(),
                                                        give_up_after=30)
        engine = EvidenceEngine(cert, config_sha256=CONFIG, stl_period="0.002", await_mission_start=True,
                                origin_ns=src.start_time)
        cursor = spool.source(source_id(src.identity, {"rate": rate}), src.description)
        cpu0, t0 = time.process_time(), time.perf_counter()
        res = runner.run(spool, client, engine, cursor, lambda stop: src.messages(engine.topics, rate=rate,
                                                                                  should_stop=stop),
                         batch_size=500, record_delays=True)
        wall, cpu = time.perf_counter() - t0, time.process_time() - cpu0
    client.close()
    assert res.exit_code == 0 and res.left == 0, res.summary()
    d = sorted(res.delays_ms)
    return {"messages": res.stats["messages"], "tuples": res.acknowledged, "wall_s": round(wall, 3),
            "messages_per_s": round(res.stats["messages"] / wall), "tuples_per_s": round(res.acknowledged / wall),
            "cpu_share_of_one_core": round(cpu / wall, 3),
            "delay_ms": {"p50": round(d[len(d) // 2], 1), "p99": round(d[len(d) * 99 // 100], 1),
                         "max": round(d[-1], 1)},
            "stl_engine": res.stats["stl"]["speed_limit"]["engine"]}


LIVE_MESSAGES = 4_000 if QUICK else 20_000
_COUNTER = """
import sys, time, rclpy
from rclpy.qos import QoSProfile, HistoryPolicy, ReliabilityPolicy
from std_msgs.msg import Bool
from nav_msgs.msg import Odometry
from geometry_msgs.msg import Twist
rclpy.init()
node = rclpy.create_node("veriros_bench_counter")
qos = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)
n = [0, None]
def cb(_m):
    n[0] += 1
    if n[1] is None:
        n[1] = time.time()
for t, topic in ((Odometry, "/odom"), (Bool, "/perception/ok"), (Twist, "/cmd_vel")):
    node.create_subscription(t, topic, cb, qos)
want = int(sys.argv[1])
deadline = time.monotonic() + 300
while n[0] < want and time.monotonic() < deadline:
    rclpy.spin_once(node, timeout_sec=0.1)
print(n[0], n[1], time.time(), flush=True)
"""


def _publish(pub: Any, msg: Any) -> None:
    from rclpy._rclpy_pybind11 import RCLError

    while True:
        try:
            pub.publish(msg)
            return
        except RCLError:  # a keep-all writer whose reader lags refuses for a moment: retry (backpressure)
            time.sleep(0.0005)


def _live_publish(domain: int, total: int, ready: Any, legs: bool) -> tuple[float, dict[str, int]]:
    """Publish `total` mixed messages as fast as DDS takes them; (time of the first publish, counts)."""
    import rclpy
    from geometry_msgs.msg import Twist
    from nav_msgs.msg import Odometry
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Bool, Empty, String

    ctx = rclpy.context.Context()
    rclpy.init(context=ctx, domain_id=domain)
    node = rclpy.create_node("veriros_bench_robot", context=ctx)
    qos = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)
    latched = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
    start = node.create_publisher(Empty, "/veriros/mission_start", latched)
    start.publish(Empty())
    pubs = {"/odom": node.create_publisher(Odometry, "/odom", qos),
            "/perception/ok": node.create_publisher(Bool, "/perception/ok", qos),
            "/cmd_vel": node.create_publisher(Twist, "/cmd_vel", qos)}
    leg_pub = node.create_publisher(String, "/veriros/leg_done", qos)
    try:
        deadline = time.monotonic() + 60
        while not ready(pubs, leg_pub) and time.monotonic() < deadline:
            time.sleep(0.05)
        counts = {t: 0 for t in pubs} | {"/veriros/leg_done": 0}
        odom, ok, cmd = Odometry(), Bool(data=True), Twist()
        t_first = time.time()
        for i in range(total):
            k = i % 20
            if k < 11:
                odom.twist.twist.linear.x = 0.8 + (i % 7) / 10
                _publish(pubs["/odom"], odom)
                counts["/odom"] += 1
            elif k < 19:
                _publish(pubs["/perception/ok"], ok)
                counts["/perception/ok"] += 1
            else:
                _publish(pubs["/cmd_vel"], cmd)
                counts["/cmd_vel"] += 1
            marks = (total // 4, total // 2, 3 * total // 4)
            if legs and i in marks:
                _publish(leg_pub, String(data=f"leg-{marks.index(i) + 1}"))
                counts["/veriros/leg_done"] += 1
        time.sleep(1.0)  # let DDS deliver the tail before the node goes
        return t_first, counts
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


def live_run(srv: Server, fleet: str, robot: str, work: Path) -> dict[str, Any]:
    """The bridge live over real DDS (see the module docstring); and the DDS-only baseline of the same run."""
    import random
    import signal

    # Fast DDS's transports (DEFAULT: shared memory + UDP; UDPv4: loopback UDP only), chosen per run.
    os.environ["FASTDDS_BUILTIN_TRANSPORTS"] = os.environ.get("VERIROS_BENCH_DDS_TRANSPORT", "DEFAULT")
    env = {**os.environ, "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    # baseline: the same publisher, a plain counting subscriber
    domain = random.randrange(100, 200)
    counter = subprocess.Popen([sys.executable, "-c", _COUNTER, str(LIVE_MESSAGES)], stdout=subprocess.PIPE,
                               text=True, env={**env, "ROS_DOMAIN_ID": str(domain)})
    _live_publish(domain, LIVE_MESSAGES, lambda pubs, _legs: all(p.get_subscription_count() for p in pubs.values()),
                  legs=False)
    got, first, last = counter.communicate(timeout=300)[0].split()
    base_rate = int(got) / (float(last) - float(first))

    with srv.client(fleet) as c:
        r = c.post("/v1/admissions", json=mission(3600))
        assert r.status_code == 201, r.text
        cert_id = r.json()["certificate"]["id"]
    token = work / "robot.token"
    token.write_text(robot + "\n")
    domain = random.randrange(100, 200)
    bridge = subprocess.Popen([str(Path(sys.executable).with_name("veriros-bridge")), "live", "--server", srv.url,
                               "--token-file", str(token), "--certificate", cert_id, "--spool", str(work / "live"),
                               "--config-sha256", CONFIG, "--stl-period", "0.002", "--record-delays", "-q",
                               "--drain-timeout", "120"],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              env={**env, "ROS_DOMAIN_ID": str(domain)})
    mapped = ("/odom", "/perception/ok")
    t_first, counts = _live_publish(
        domain, LIVE_MESSAGES,
        lambda pubs, legs: all(pubs[t].get_subscription_count() for t in mapped) and legs.get_subscription_count(),
        legs=True)
    # speed_limit looks 0.1 s ahead (50 samples at 2 ms): the last 50 /odom samples get no value (yet)
    expected = counts["/odom"] - 50 + counts["/perception/ok"] + counts["/veriros/leg_done"]
    with srv.client(fleet) as c:
        deadline = time.monotonic() + 300
        while True:
            n = len(c.get(f"/v1/certificates/{cert_id}/evidence").text.splitlines())
            if n >= expected or time.monotonic() > deadline:
                t_last = time.time()
                break
            time.sleep(0.05)
        tuples = [json.loads(line) for line in c.get(f"/v1/certificates/{cert_id}/evidence").text.splitlines()]
    bridge.send_signal(signal.SIGINT)
    out, err = bridge.communicate(timeout=180)
    summary = json.loads(out.strip().splitlines()[-1])
    by_prop: dict[str, int] = {}
    for t in tuples:
        by_prop[t["property_id"]] = by_prop.get(t["property_id"], 0) + 1
    # speed_limit has a 0.1 s look-ahead window: its last 50 samples (at 2 ms) get no value yet
    delay = summary["stl"]["speed_limit"]["delay_samples"]
    lost = (counts["/perception/ok"] - by_prop.get("perception_fail", 0)) + \
        (counts["/odom"] - delay - by_prop.get("speed_limit", 0)) + \
        (counts["/veriros/leg_done"] - by_prop.get("leg_deadlines", 0))
    published = sum(counts.values())
    return {"published": published, "counts": counts, "ledger": by_prop, "lost": lost,
            "exit_code": bridge.returncode, "received": summary.get("received"),
            "messages_per_s": round(published / (t_last - t_first)),
            "delay_ms": summary.get("delay_ms"), "baseline_dds_messages_per_s": round(base_rate),
            "stl_delay_samples": delay}


def main() -> None:
    if "--live" in sys.argv:
        main_live()
        return
    work = Path(tempfile.mkdtemp(prefix="veriros-bench-bridge-"))
    try:
        bag = work / "mixed"
        counts = write_bag(bag, SECONDS)
        total = sum(counts.values())
        srv = Server(work / "ca").start()
        try:
            pinned = pin(srv.proc.pid if srv.proc else 0, 1) and pin(0, 0)
            fleet, robot = srv.token("fleet"), srv.token("robot", "amr-bench")
            mapped = {"/odom", "/perception/ok", "/veriros/leg_done", "/veriros/mission_start"}
            n_base, t_base = baseline(bag, mapped)
            fast = bridge_run(srv, fleet, robot, bag, work / "spool-fast", rate=0.0)
            paced = bridge_run(srv, fleet, robot, bag, work / "spool-paced", rate=1.0)
        finally:
            srv.stop()
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print(f"recording: {SECONDS} s, {total} messages ({', '.join(f'{t} {n}' for t, n in sorted(counts.items()))}); "
          f"bridge pinned to one core: {pinned}")
    print(f"baseline  rosbags read + deserialize only: {round(n_base / t_base)} messages/s")
    print(f"unpaced   bridge (engine + spool FULL + HTTP): {fast['messages_per_s']} messages/s, "
          f"{fast['tuples_per_s']} tuples/s, wall {fast['wall_s']} s "
          f"({fast['messages_per_s'] / (n_base / t_base):.2f} of the read-only baseline)")
    print(f"paced     1 000 messages/s as recorded: kept up in {paced['wall_s']} s for {SECONDS} s of recording; "
          f"message -> 202 delay p50 {paced['delay_ms']['p50']} ms, p99 {paced['delay_ms']['p99']} ms, "
          f"max {paced['delay_ms']['max']} ms; bridge CPU {paced['cpu_share_of_one_core'] * 100:.0f}% of one core")
    met = fast["messages_per_s"] >= 1000 and paced["wall_s"] <= SECONDS + 2
    print(f"target (>= 1 000 messages/s, one core, spooling on): {'met' if met else 'NOT met'}")
    print(json.dumps({"bench": "bridge", "seconds": SECONDS, "messages": total, "pinned": pinned,
                      "baseline_messages_per_s": round(n_base / t_base), "unpaced": fast, "paced": paced,
                      "target_met": met}))


def main_live() -> None:
    work = Path(tempfile.mkdtemp(prefix="veriros-bench-bridge-live-"))
    try:
        srv = Server(work / "ca").start()
        try:
            fleet, robot = srv.token("fleet"), srv.token("robot", "amr-bench")
            live = live_run(srv, fleet, robot, work)
        finally:
            srv.stop()
    finally:
        shutil.rmtree(work, ignore_errors=True)
    d = live["delay_ms"] or {}
    print(f"live, real DDS: {live['published']} messages published ({live['counts']}), "
          f"{live['messages_per_s']} messages/s first publish -> last tuple in the ledger; "
          f"message -> 202 p50 {d.get('p50')} ms, p99 {d.get('p99')} ms; lost {live['lost']}; "
          f"bridge exit {live['exit_code']}")
    print(f"baseline (same run): DDS alone to a counting rclpy subscriber {live['baseline_dds_messages_per_s']} "
          f"messages/s; ratio {live['messages_per_s'] / live['baseline_dds_messages_per_s']:.2f}")
    met = live["messages_per_s"] >= 1000 and live["lost"] == 0
    print(f"target (>= 1 000 messages/s, 0 lost): {'met' if met else 'NOT met'}")
    print(json.dumps({"bench": "bridge-live", **live, "target_met": met}))


if __name__ == "__main__":
    main()
