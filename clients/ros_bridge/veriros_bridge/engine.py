"""The evidence engine: messages in (topic, time, message), evidence tuples out, one per evaluation (SPEC §6, §9).

* `deadlines` properties: at the completion of leg i (a `leg_done` event at mission time t) one tuple with
  `job_id` and the time robustness `d_i - t`, computed exactly (nanosecond time stamps, decimal deadlines).
  A leg completes once; repeated completions are counted and ignored.
* `stl` properties: a sample is taken at every message on any topic of the property's signals (the other
  signals hold their latest values; no sample until every signal has one). Each sample goes to the
  property's online monitor (`monitor.compile_monitor`), whose value for sample k - delay becomes one tuple
  at that sample's mission time. Values that are +/-inf (a window with no sample in it yet) are no evidence
  and are not sent; a sample with a NaN or infinite signal value is skipped.
* probabilistic properties: every `trial` event is one tuple per targeted property, counters
  `{"failures": 0 or 1, "trials": 1}` (increments, as SPEC §6 wants).

Mission time 0 is the first `mission_start` event when the source has one, else the first message of the
recording; messages before it are not evidence. The engine is deterministic: the same recording gives the
same tuples in the same order, which is what lets a restarted replay skip what it already spooled.
"""

from __future__ import annotations

import json
import math
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from decimal import ROUND_FLOOR, Decimal
from fractions import Fraction
from typing import Any, NamedTuple

from veriros_bridge import monitor as stl
from veriros_bridge.decimals import EXACT, canonical_text, scaled_text
from veriros_bridge.errors import BridgeError
from veriros_bridge.events import LEG_DONE, MISSION_START, TRIAL, Binding, FieldRef, parse_ref, resolve_event_map

MAX_ROBUSTNESS = 999_999_999_999  # SPEC §1: numbers below 10^12 in magnitude
MAX_DIGITS = 18


class Evidence(NamedTuple):
    """One tuple before it has a seq: its mission time (ns) and its JSON members after `"seq":N,`."""

    t_ns: int
    rest: str

    def to_json(self, seq: int) -> str:
        return '{"seq":' + str(seq) + "," + self.rest


@dataclass(frozen=True)
class DeadlineProperty:
    id: str
    deadlines: Mapping[str, Decimal]  # job id -> absolute deadline (s)


@dataclass(frozen=True)
class StlProperty:
    id: str
    formula: str
    signals: tuple[tuple[str, FieldRef], ...]  # (name in the formula, where its value is)


@dataclass(frozen=True)
class CertificateView:
    """What the bridge needs from a verified certificate payload (SPEC §5)."""

    cert_id: str
    robot_id: str
    pta_hash: str
    config_sha256: str | None
    event_map: Mapping[str, str]
    deadlines: tuple[DeadlineProperty, ...]
    stl: tuple[StlProperty, ...]
    probabilistic: tuple[str, ...]

    @classmethod
    def from_payload(cls, payload: Mapping[str, Any]) -> CertificateView:
        try:
            props = payload.get("properties") or {}
            jobs = {j["id"]: Decimal(str(j["deadline"])) for j in props["schedulability"]["jobs"]}
            deadlines: list[DeadlineProperty] = []
            stls: list[StlProperty] = []
            for n, t in enumerate(props.get("timing") or []):
                kind = t.get("kind", "deadlines")
                if kind == "deadlines":
                    ids = t.get("jobs") or list(jobs)
                    deadlines.append(DeadlineProperty(t["id"], {j: jobs[j] for j in ids}))
                elif kind == "stl":
                    sig = tuple((name, parse_ref(ref, f"properties.timing[{n}].signals[{name!r}]"))
                                for name, ref in (t.get("signals") or {}).items())
                    stls.append(StlProperty(t["id"], t["stl"], sig))
                else:
                    raise BridgeError(f"properties.timing[{n}]: unknown kind {kind!r}")
            probabilistic = tuple(q["id"] for q in props.get("probabilistic") or [])
            bindings = payload.get("bindings") or {}
            return cls(cert_id=payload["jti"], robot_id=payload["sub"], pta_hash=payload["pta"]["hash"],
                       config_sha256=bindings.get("config_sha256"), event_map=dict(bindings.get("event_map") or {}),
                       deadlines=tuple(deadlines), stl=tuple(stls), probabilistic=probabilistic)
        except (KeyError, TypeError, AttributeError, ArithmeticError) as exc:
            raise BridgeError(f"certificate payload is not usable: missing or malformed {exc}") from None


def mission_time_text(t_ns: int) -> str:
    """Nanoseconds since mission start as canonical decimal seconds (exact)."""
    return scaled_text(t_ns, 9)


def _decimal_text(d: Decimal) -> str:
    """Canonical text of d, rounded down (more pessimistic) to SPEC §1's 18 significant digits if needed."""
    n = d.normalize(EXACT)
    digits = len(n.as_tuple().digits)
    if digits > MAX_DIGITS:
        exp = n.adjusted() - MAX_DIGITS + 1
        n = n.quantize(Decimal(1).scaleb(exp), rounding=ROUND_FLOOR, context=EXACT)
    if abs(n) > MAX_ROBUSTNESS:
        n = Decimal(MAX_ROBUSTNESS).copy_sign(n)
    return canonical_text(n)


def _float_text(v: float) -> str:
    if v >= 1e12 or v <= -1e12:
        return str(MAX_ROBUSTNESS) if v > 0 else str(-MAX_ROBUSTNESS)
    return repr(v)


@dataclass
class _StlState:
    prop: StlProperty
    monitor: stl.OnlineMonitor
    period_ns: int
    values: list[float | None]
    missing: int
    times: deque[int]
    samples: int = 0
    skipped_nonfinite: int = 0
    vacuous: int = 0
    sampling_violations: int = 0
    last_ts: int | None = None


@dataclass
class EngineStats:
    """Counters a run reports at the end (and the docs explain)."""

    messages: int = 0
    before_start: int = 0
    tuples: int = 0
    duplicate_legs: int = 0
    unknown_legs: int = 0
    stl: dict[str, dict[str, int | str]] = field(default_factory=dict)


class EvidenceEngine:
    """Turns one message stream into evidence tuples for one certificate (see the module docstring)."""

    def __init__(self, cert: CertificateView, *, config_sha256: str | None,
                 stl_period: Fraction | Decimal | str | int | Mapping[str, Any] = 1,
                 default_period: Fraction | Decimal | str | int = 1, stl_engine: str = "auto",
                 await_mission_start: bool = True, origin_ns: int | None = None) -> None:
        self.cert = cert
        self.config_sha256 = config_sha256
        self.bindings: list[Binding] = resolve_event_map(cert.event_map, cert.probabilistic)
        self.await_mission_start = await_mission_start
        self.t0: int | None = None if await_mission_start else origin_ns
        self.stats = EngineStats()
        self._suffix = ',"pta_hash":' + json.dumps(cert.pta_hash) + (
            ',"config_sha256":' + json.dumps(config_sha256) if config_sha256 is not None else "") + "}"
        self._done: dict[str, set[str]] = {p.id: set() for p in cert.deadlines}
        self._by_topic: dict[str, list[tuple[str, Any]]] = {}
        for b in self.bindings:
            self._by_topic.setdefault(b.ref.topic, []).append(("event", b))
        self._stl: list[_StlState] = []
        for prop in cert.stl:
            period = stl_period.get(prop.id, default_period) if isinstance(stl_period, Mapping) else stl_period
            names = [name for name, _ in prop.signals]
            mon = stl.compile_monitor(prop.formula, names, period, engine=stl_engine)
            st = _StlState(prop, mon, stl.period_ns_of(period), [None] * len(names), len(names),
                           deque(maxlen=mon.delay + 1))
            self._stl.append(st)
            self.stats.stl[prop.id] = {"engine": mon.engine, "delay_samples": mon.delay}
            per_topic: dict[str, list[tuple[int, FieldRef]]] = {}
            for i, (_, ref) in enumerate(prop.signals):
                per_topic.setdefault(ref.topic, []).append((i, ref))
            for topic, refs in per_topic.items():
                self._by_topic.setdefault(topic, []).append(("stl", (st, refs)))
        self._prob_json = {pid: json.dumps(pid) for pid in cert.probabilistic}
        self._pid_json = {p.id: json.dumps(p.id) for p in cert.deadlines} | {p.id: json.dumps(p.id) for p in cert.stl}

    @property
    def topics(self) -> set[str]:
        """The topics this certificate needs (everything else in a recording is skipped unread)."""
        return set(self._by_topic)

    @property
    def mission_start_topics(self) -> set[str]:
        return {b.ref.topic for b in self.bindings if b.label == MISSION_START}

    def _tuple(self, t_ns: int, pid_json: str, middle: str) -> Evidence:
        self.stats.tuples += 1
        return Evidence(t_ns, '"t":' + mission_time_text(t_ns) + ',"property_id":' + pid_json + middle + self._suffix)

    def on_message(self, topic: str, ts_ns: int, msg: Any) -> list[Evidence]:
        """Process one message (in time order); return the tuples it completes, in certificate order."""
        handlers = self._by_topic.get(topic)
        if not handlers:
            return []
        self.stats.messages += 1
        if self.t0 is None:
            if self.await_mission_start and not any(kind == "event" and h.label == MISSION_START
                                                    for kind, h in handlers):
                self.stats.before_start += 1
                return []
            self.t0 = ts_ns
        t = ts_ns - self.t0
        if t < 0:
            self.stats.before_start += 1
            return []
        out: list[Evidence] = []
        for kind, h in handlers:
            if kind == "event":
                self._event(h, t, msg, out)
            else:
                self._sample(h[0], h[1], t, msg, out)
        return out

    def _event(self, b: Binding, t: int, msg: Any, out: list[Evidence]) -> None:
        if b.label == LEG_DONE:
            job = b.ref.get(msg)
            if not isinstance(job, str):
                raise BridgeError(f"leg_done on {b.ref.topic}: field {b.ref.path!r} is not a string job id")
            known = False
            for p in self.cert.deadlines:
                d = p.deadlines.get(job)
                if d is None:
                    continue
                known = True
                if job in self._done[p.id]:
                    self.stats.duplicate_legs += 1
                    continue
                self._done[p.id].add(job)
                rob = _decimal_text(EXACT.subtract(d, EXACT.scaleb(Decimal(t), -9)))
                out.append(self._tuple(t, self._pid_json[p.id],
                                       ',"job_id":' + json.dumps(job) + ',"robustness":' + rob))
            if not known:
                self.stats.unknown_legs += 1
        elif b.label == TRIAL:
            ok = b.ref.get(msg)
            if getattr(ok, "dtype", None) is not None and ok.dtype.kind == "b":
                ok = bool(ok)  # rosbags gives the elements of a bool[N] field as numpy.bool_
            if not isinstance(ok, (bool, int)):
                raise BridgeError(f"trial on {b.ref.topic}: field {b.ref.path!r} is not a bool")
            counters = ',"counters":{"failures":' + ("0" if ok else "1") + ',"trials":1}'
            for pid in ((b.property_id,) if b.property_id else self.cert.probabilistic):
                out.append(self._tuple(t, self._prob_json[pid], counters))
        # mission_start after the start: nothing to do

    def _sample(self, st: _StlState, refs: Sequence[tuple[int, FieldRef]], t: int, msg: Any,
                out: list[Evidence]) -> None:
        values = st.values
        for i, ref in refs:
            v = ref.get(msg)
            try:
                f = float(v)
            except (TypeError, ValueError):
                raise BridgeError(f"signal {st.prop.signals[i][0]!r} of {st.prop.id!r}: {ref.topic}:{ref.path} "
                                  f"is not a number ({type(v).__name__})") from None
            if not math.isfinite(f):
                st.skipped_nonfinite += 1
                return
            if values[i] is None:
                st.missing -= 1
            values[i] = f
        if st.missing:
            return
        if st.last_ts is not None:
            dt = t - st.last_ts
            if not st.period_ns * (1 - stl.DEFAULT_TOLERANCE) <= dt <= st.period_ns * (1 + stl.DEFAULT_TOLERANCE):
                st.sampling_violations += 1
        st.last_ts = t
        st.times.append(t)
        rob = st.monitor.update(t, values)  # type: ignore[arg-type]
        st.samples += 1
        if st.samples <= st.monitor.delay:
            return
        if math.isinf(rob) or math.isnan(rob):
            st.vacuous += 1
            return
        t_ref = st.times[0]
        out.append(self._tuple(t_ref, self._pid_json[st.prop.id], ',"robustness":' + _float_text(rob)))

    def finish(self) -> EngineStats:
        """Final counters (STL samples still waiting for their look-ahead are reported as `pending`)."""
        for st in self._stl:
            self.stats.stl[st.prop.id].update({
                "samples": st.samples, "pending": min(st.samples, st.monitor.delay), "vacuous": st.vacuous,
                "skipped_nonfinite": st.skipped_nonfinite, "sampling_violations": st.sampling_violations})
        return self.stats
