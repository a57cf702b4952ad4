"""The certificate's verified status, for the robot: polled from the CA, checked offline, mapped to levels.

`StatusTracker.poll()` fetches `GET /v1/certificates/{id}/status`, verifies its `jws` against the JWKS the
certificate was verified with, and keeps the newest verified status until its `next_update`. `current()`
is that status, or an ERROR with reason `status_unverified` once no verified, unexpired status is at hand
(the CA unreachable, a bad signature, a stale answer): silence is not health on the robot either.

`StatusPublisher` (live mode) publishes it on `/veriros/status` as `diagnostic_msgs/msg/DiagnosticArray`
(SPEC §12): one `DiagnosticStatus` named `veriros: <certificate id>`, level OK / WARN / ERROR for valid /
degraded / revoked or expired (anything else, and `status_unverified`, is ERROR), `message` the reason
(the status itself while there is none), key-values `certificate_id`, `status`, `reason`, `property_id`,
`since`, `evaluated_through` (empty string for null), reliable and transient-local so a behaviour tree
that starts later still gets the latest one; on every change and at least every `period` seconds.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from veriros_bridge.client import CAClient, Transient
from veriros_bridge.errors import BridgeError, VerificationFailed
from veriros_bridge.verify import time_value, verify_status

log = logging.getLogger("veriros.bridge")

OK, WARN, ERROR = 0, 1, 2
LEVELS = {"valid": OK, "degraded": WARN, "revoked": ERROR, "expired": ERROR}
UNVERIFIED = "status_unverified"
KEYS = ("certificate_id", "status", "reason", "property_id", "since", "evaluated_through")


@dataclass(frozen=True)
class Status:
    """One status as the robot sees it: the signed fields (verified) or the `status_unverified` stand-in."""

    certificate_id: str
    status: str
    reason: str | None
    property_id: str | None
    since: str | None
    evaluated_through: int | None
    verified: bool
    next_update: float | None = None
    detail: str | None = None

    @property
    def level(self) -> int:
        return LEVELS.get(self.status, ERROR) if self.verified else ERROR

    @property
    def message(self) -> str:
        return self.reason or self.status

    def key_values(self) -> list[tuple[str, str]]:
        """The DiagnosticStatus key-values, in SPEC order; null as an empty string."""
        return [(k, "" if getattr(self, k) is None else str(getattr(self, k))) for k in KEYS]

    def summary(self) -> dict[str, Any]:
        out: dict[str, Any] = {"status": self.status, "reason": self.reason, "property_id": self.property_id,
                               "since": self.since, "evaluated_through": self.evaluated_through,
                               "status_verified": self.verified}
        if self.detail:
            out["status_detail"] = self.detail
        return out

    def change_key(self) -> tuple[Any, ...]:
        """What a subscriber would call a change (evaluated_through alone moving on is not one)."""
        return (self.status, self.reason, self.property_id, self.since, self.verified)


def unverified(cert_id: str, detail: str) -> Status:
    """The ERROR stand-in published when no verified, unexpired status is at hand."""
    return Status(cert_id, "unverified", UNVERIFIED, None, None, None, False, None, detail)


class StatusTracker:
    """Polls and verifies the certificate's signed status (see the module docstring). Thread-safe."""

    def __init__(self, client: CAClient, cert_id: str, jwks: Any, *,
                 clock: Callable[[], float] = time.time) -> None:
        self.client = client
        self.cert_id = cert_id
        self.jwks = jwks
        self.clock = clock
        self._last: Status | None = None
        self._problem = "no status fetched yet"
        self._lock = threading.Lock()

    def poll(self) -> Status:
        """Fetch and verify once; return `current()` afterwards. Never raises for CA or signature trouble."""
        try:
            body = self.client.get_status(self.cert_id)
            token = body.get("jws") if isinstance(body, dict) else None
            if not isinstance(token, str):
                raise VerificationFailed("the status answer carries no jws")
            p = verify_status(token, self.jwks, certificate_id=self.cert_id, now=self.clock())
            et = p.get("evaluated_through")
            st = Status(self.cert_id, str(p["status"]), _opt(p.get("reason")), _opt(p.get("property_id")),
                        _opt(p.get("since")), et if isinstance(et, int) and not isinstance(et, bool) else None,
                        True, float(time_value(p["next_update"], "next_update")))
            with self._lock:
                self._last = st
                self._problem = ""
        except (Transient, BridgeError) as exc:
            text = exc.message if isinstance(exc, BridgeError) else str(exc)
            with self._lock:
                self._problem = text
            log.debug("status poll failed: %s", text)
        return self.current()

    def current(self) -> Status:
        """The newest verified status while it is unexpired, else the `status_unverified` ERROR."""
        with self._lock:
            last, problem = self._last, self._problem
        if last is not None and last.next_update is not None and last.next_update > self.clock():
            return last
        if last is not None:
            problem = f"the last verified status expired at next_update; {problem or 'no newer one'}"
        return unverified(self.cert_id, problem or "no verified status")

    def wait_evaluated(self, seq: int | None, timeout: float, *, sleep: Callable[[float], Any] = time.sleep,
                       poll_every: float = 0.1) -> Status:
        """Poll until the verified status has evaluated ledger seq `seq` (or `timeout` s passed)."""
        deadline = time.monotonic() + timeout
        while True:
            st = self.poll()
            done = st.verified and (seq is None or (st.evaluated_through is not None and st.evaluated_through >= seq))
            if done or time.monotonic() >= deadline:
                return st
            sleep(poll_every)


def _opt(v: Any) -> str | None:
    return None if v is None else str(v)


class StatusPublisher(threading.Thread):
    """Publishes `tracker`'s status on /veriros/status (live mode; see the module docstring)."""

    def __init__(self, node: Any, tracker: StatusTracker, *, robot_id: str, period: float = 5.0,
                 poll_every: float = 1.0, topic: str = "/veriros/status") -> None:
        super().__init__(name="veriros-status", daemon=True)
        from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

        self._types = (DiagnosticArray, DiagnosticStatus, KeyValue)
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self._node = node
        self._pub = node.create_publisher(DiagnosticArray, topic, qos)
        self.tracker = tracker
        self.robot_id = robot_id
        self.period = period
        self.poll_every = min(poll_every, period)
        self.stop_event = threading.Event()
        self.published: list[Status] = []  # what went out, for the final report and tests
        self._due: deque[Status] = deque()  # polled here, published by the spinning thread (`flush`)

    def to_message(self, st: Status) -> Any:
        """The DiagnosticArray for one status."""
        array_t, status_t, kv_t = self._types
        arr = array_t()
        arr.header.stamp = self._node.get_clock().now().to_msg()
        ds = status_t()
        ds.level = bytes([st.level])
        ds.name = f"veriros: {st.certificate_id}"
        ds.message = st.message
        ds.hardware_id = self.robot_id
        ds.values = [kv_t(key=k, value=v) for k, v in st.key_values()]
        arr.status = [ds]
        return arr

    def publish(self, st: Status) -> None:
        """Publish now (call from the thread that spins the node, or after spinning stopped)."""
        self._pub.publish(self.to_message(st))
        self.published.append(st)

    def flush(self) -> None:
        """Publish what the polling thread queued; runs in the spinning thread, so rclpy is used by one thread."""
        while self._due:
            self.publish(self._due.popleft())

    def run(self) -> None:
        last_key: tuple[Any, ...] | None = None
        last_sent = 0.0
        try:
            while not self.stop_event.is_set():
                st = self.tracker.poll()
                now = time.monotonic()
                if st.change_key() != last_key or now - last_sent >= self.period:
                    if st.change_key() != last_key:
                        log.info("certificate status: %s (%s)", st.status, st.message)
                    self._due.append(st)
                    last_key, last_sent = st.change_key(), now
                self.stop_event.wait(self.poll_every)
        except Exception as exc:  # noqa: BLE001 - a dying status thread must say why, not vanish
            log.error("status publisher stopped: %s: %s", type(exc).__name__, exc)

    def stop(self) -> None:
        self.stop_event.set()
        self.join(5.0)
