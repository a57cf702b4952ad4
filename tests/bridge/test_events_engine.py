"""Event maps, field paths and the evidence engine (messages -> tuples), without a server."""

from __future__ import annotations

import json
from decimal import Decimal
from types import SimpleNamespace as NS
from typing import Any

import pytest
from veriros_bridge.engine import CertificateView, EvidenceEngine, _decimal_text
from veriros_bridge.errors import BridgeError
from veriros_bridge.events import DEFAULT_EVENT_MAP, compile_path, parse_ref, resolve_event_map

from tests.conftest import CASES

S = 1_000_000_000
PTA = "sha256:" + "ab" * 32


def payload(timing: list[dict[str, Any]] | None = None, probabilistic: list[dict[str, Any]] | None = None,
            event_map: dict[str, str] | None = None, config: str | None = "a1" * 32) -> dict[str, Any]:
    jobs = [{"id": j["id"], "release": Decimal(str(j["release"])), "wcet": Decimal(str(j["wcet"])),
             "deadline": Decimal(str(j["deadline"]))} for j in CASES["A"]["request"]["jobs"]]
    return {"jti": "cert_x", "sub": "amr-a", "pta": {"hash": PTA},
            "properties": {"schedulability": {"jobs": jobs},
                           "timing": timing if timing is not None else [
                               {"id": "leg_deadlines", "kind": "deadlines", "jobs": [j["id"] for j in jobs]}],
                           "probabilistic": probabilistic or []},
            "bindings": {"config_sha256": config, "event_map": event_map or {}}}


def tuples(engine: EvidenceEngine, messages: list[tuple[str, float, Any]], first_seq: int = 1) -> list[dict[str, Any]]:
    out = []
    for topic, t, msg in messages:
        out += engine.on_message(topic, round(t * S), msg)
    return [json.loads(ev.to_json(first_seq + i), parse_float=Decimal) for i, ev in enumerate(out)]


def test_field_paths_read_attributes_and_indexes() -> None:
    msg = NS(twist=NS(twist=NS(linear=NS(x=0.7))), poses=[NS(pose=NS(position=NS(x=1.0))), NS(pose=NS(position=NS(x=2.5)))])
    assert compile_path("twist.twist.linear.x")(msg) == 0.7
    assert compile_path("poses[1].pose.position.x")(msg) == 2.5
    ref = parse_ref("/odom:twist.twist.angular.z", "signals['w']")
    with pytest.raises(BridgeError, match="no field 'twist.twist.angular.z'"):
        ref.get(msg)
    with pytest.raises(BridgeError, match="must be 'topic:field.path'"):
        parse_ref("/odom", "signals['v']")
    with pytest.raises(BridgeError, match="not a field name"):
        compile_path("twist..x")
    with pytest.raises(BridgeError, match="not a ROS topic name"):
        parse_ref("odom topic:x", "signals['v']")


def test_the_certificates_event_map_overrides_the_default_per_label() -> None:
    default = {(b.label, b.ref.topic) for b in resolve_event_map({}, ("p",))}
    assert default == {("mission_start", "/veriros/mission_start"), ("leg_done", "/veriros/leg_done"),
                       ("trial", "/perception/ok")}
    assert set(DEFAULT_EVENT_MAP) == {t for _, t in default}
    moved = resolve_event_map({"/nav/leg_complete:name": "leg_done", "/perception/ok": "ignore",
                               "/camera/ok": "trial:p"}, ("p", "q"))
    got = {(b.label, b.ref.topic, b.ref.path, b.property_id) for b in moved}
    assert got == {("mission_start", "/veriros/mission_start", "data", None),
                   ("leg_done", "/nav/leg_complete", "name", None), ("trial", "/camera/ok", "data", "p")}
    with pytest.raises(BridgeError, match="unknown label 'legdone'"):
        resolve_event_map({"/x": "legdone"}, ())
    with pytest.raises(BridgeError, match="names no probabilistic property"):
        resolve_event_map({"/x": "trial:nope"}, ("p",))


def test_deadlines_tuples_carry_the_job_and_exact_time_robustness() -> None:
    eng = EvidenceEngine(CertificateView.from_payload(payload()), config_sha256="a1" * 32)
    got = tuples(eng, [("/veriros/mission_start", 100.0, NS()), ("/veriros/leg_done", 103.5, NS(data="leg-1")),
                       ("/veriros/leg_done", 106.5, NS(data="leg-2")), ("/veriros/leg_done", 106.6, NS(data="leg-2")),
                       ("/veriros/leg_done", 107.0, NS(data="leg-9")), ("/veriros/leg_done", 111.2, NS(data="leg-3"))])
    # Case A of the paper: robustness d_i - t is 2.5, 4.5, 2.8 (exact decimals, not floats).
    assert [(t["job_id"], t["t"], t["robustness"]) for t in got] == [
        ("leg-1", Decimal("3.5"), Decimal("2.5")), ("leg-2", Decimal("6.5"), Decimal("4.5")),
        ("leg-3", Decimal("11.2"), Decimal("2.8"))]
    assert [t["seq"] for t in got] == [1, 2, 3]
    assert all(t["pta_hash"] == PTA and t["config_sha256"] == "a1" * 32 and t["property_id"] == "leg_deadlines"
               for t in got)
    assert eng.stats.duplicate_legs == 1 and eng.stats.unknown_legs == 1


def test_messages_before_mission_start_are_not_evidence() -> None:
    eng = EvidenceEngine(CertificateView.from_payload(payload(probabilistic=[{"id": "perception_fail"}])),
                         config_sha256=None)
    got = tuples(eng, [("/perception/ok", 1.0, NS(data=False)), ("/veriros/mission_start", 2.0, NS()),
                       ("/perception/ok", 2.25, NS(data=False)), ("/perception/ok", 3.0, NS(data=True))])
    assert [(t["t"], t["counters"]) for t in got] == [(Decimal("0.25"), {"failures": 1, "trials": 1}),
                                                      (Decimal(1), {"failures": 0, "trials": 1})]
    assert "config_sha256" not in got[0] and eng.stats.before_start == 1
    # Without a mission_start in the source, mission time starts at the recording's first message.
    eng = EvidenceEngine(CertificateView.from_payload(payload(probabilistic=[{"id": "perception_fail"}])),
                         config_sha256=None, await_mission_start=False, origin_ns=S // 2)
    got = tuples(eng, [("/perception/ok", 1.0, NS(data=True))])
    assert got[0]["t"] == Decimal("0.5")


def test_a_trial_counts_for_every_probabilistic_property_unless_it_names_one() -> None:
    p = payload(probabilistic=[{"id": "a"}, {"id": "b"}], event_map={"/cam/ok": "trial:b"})
    eng = EvidenceEngine(CertificateView.from_payload(p), config_sha256=None)
    got = tuples(eng, [("/veriros/mission_start", 0, NS()), ("/perception/ok", 1, NS(data=False)),
                       ("/cam/ok", 2, NS(data=False))])
    assert [t["property_id"] for t in got] == ["b"]  # the certificate moved `trial` off /perception/ok
    p = payload(probabilistic=[{"id": "a"}, {"id": "b"}])
    got = tuples(EvidenceEngine(CertificateView.from_payload(p), config_sha256=None),
                 [("/veriros/mission_start", 0, NS()), ("/perception/ok", 1, NS(data=False))])
    assert [t["property_id"] for t in got] == ["a", "b"]


def odom(v: float) -> NS:
    return NS(twist=NS(twist=NS(linear=NS(x=v))))


def test_stl_tuples_are_delayed_by_the_horizon_and_stamped_with_their_sample() -> None:
    stl = {"id": "speed", "kind": "stl", "stl": "always[0:0.2](v <= 1.5)", "signals": {"v": "/odom:twist.twist.linear.x"}}
    eng = EvidenceEngine(CertificateView.from_payload(payload(timing=[stl])), config_sha256=None,
                         stl_period="0.1")
    speeds = [1.0, 1.2, 1.6, 1.0, 0.9, 1.4]
    msgs: list[tuple[str, float, Any]] = [("/veriros/mission_start", 10.0, NS())]
    msgs += [("/odom", 10.0 + 0.1 * i, odom(v)) for i, v in enumerate(speeds)]
    got = tuples(eng, msgs)
    assert [str(t["t"]) for t in got] == ["0", "0.1", "0.2", "0.3"]   # the last two samples await look-ahead
    expected = [min(1.5 - v for v in speeds[i:i + 3]) for i in range(4)]
    assert [float(t["robustness"]) for t in got] == expected
    stats = eng.finish().stl["speed"]
    assert stats["engine"] == "streaming" and stats["delay_samples"] == 2 and stats["pending"] == 2
    assert stats["sampling_violations"] == 0


def test_stl_samples_need_every_signal_and_skip_non_finite_values() -> None:
    stl = {"id": "gap", "kind": "stl", "stl": "d - v >= 0",
           "signals": {"v": "/odom:twist.twist.linear.x", "d": "/range:data"}}
    eng = EvidenceEngine(CertificateView.from_payload(payload(timing=[stl])), config_sha256=None)
    got = tuples(eng, [("/veriros/mission_start", 0, NS()), ("/odom", 1, odom(1.0)), ("/range", 2, NS(data=3.0)),
                       ("/odom", 3, odom(float("nan"))), ("/odom", 4, odom(2.0))])
    assert [(t["t"], t["robustness"]) for t in got] == [(Decimal(2), Decimal("2.0")), (Decimal(4), Decimal("1.0"))]
    assert eng.finish().stl["gap"]["skipped_nonfinite"] == 1


def test_robustness_text_respects_the_servers_number_limits() -> None:
    assert _decimal_text(Decimal("2.5")) == "2.5"
    assert _decimal_text(Decimal("123456789.0123456789012")) == "123456789.012345678"  # 18 digits, rounded down
    assert _decimal_text(Decimal("-0.1234567890123456789")) == "-0.123456789012345679"
    assert _decimal_text(Decimal("5e15")) == "999999999999"


def test_certificates_the_bridge_cannot_use_are_named() -> None:
    bad = payload(timing=[{"id": "x", "kind": "weird"}])
    with pytest.raises(BridgeError, match="unknown kind 'weird'"):
        CertificateView.from_payload(bad)
    with pytest.raises(BridgeError, match="missing or malformed"):
        CertificateView.from_payload({"jti": "c"})
