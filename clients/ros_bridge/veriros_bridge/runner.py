"""One bridge run: certificate in, messages through the engine into the spool, spool out to the CA.

Two threads share the spool. The producer (the caller's thread) reads messages, evaluates them and commits
the resulting tuples to the spool in small batches (every `flush_tuples` tuples or `flush_s` seconds).
The sender posts the oldest spooled tuples in batches of up to `batch_size` (at most 1000, SPEC §6) and
deletes them only after the CA's 202. Transient failures are retried with capped backoff; with
`give_up_after` set, the sender stops when no batch has been acknowledged for that long while tuples are
waiting. A 4xx stops it at once. Either way what is unsent stays in the spool for the next run.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

from veriros_bridge.client import Backoff, CAClient, Transient, with_retries
from veriros_bridge.engine import CertificateView, Evidence, EvidenceEngine
from veriros_bridge.errors import BridgeError, GaveUp, ServerRefused, VerificationFailed
from veriros_bridge.spool import SourceCursor, Spool
from veriros_bridge.verify import verify_certificate

log = logging.getLogger("veriros.bridge")
MAX_BATCH = 1000

Message = tuple[str, int, Any]


def load_certificate(client: CAClient | None, spool: Spool, cert_id: str, *, backoff: Backoff,
                     give_up_after: float | None, jws: str | None = None, jwks: Any = None) -> CertificateView:
    """The certificate, verified (see `load_verified_certificate`)."""
    return load_verified_certificate(client, spool, cert_id, backoff=backoff, give_up_after=give_up_after,
                                     jws=jws, jwks=jwks)[0]


def load_verified_certificate(client: CAClient | None, spool: Spool, cert_id: str, *, backoff: Backoff,
                              give_up_after: float | None, jws: str | None = None,
                              jwks: Any = None) -> tuple[CertificateView, Any]:
    """The certificate and the JWKS it verified with, its signature checked before anything in it is used.

    Signed statuses are later checked against the same JWKS.

    Order: an explicit JWS + JWKS (offline start), else the copy this spool verified before (so a bridge
    restarted while the CA is down carries on), else fetched from the CA (retried like evidence).
    """
    now: float | None = None
    if jws is None:
        cached = spool.cached_certificate()
        if cached is not None:
            jws, jwks, now = cached["jws"], cached["jwks"], float(cached["verified_at"])
            log.info("using the certificate verified at %s from the spool", time.strftime(
                "%Y-%m-%dT%H:%M:%SZ", time.gmtime(now)))
        elif client is not None:
            c = client
            body = with_retries(lambda: c.get_certificate(cert_id), f"GET certificate {cert_id}",
                                backoff=backoff, give_up_after=give_up_after)
            jwks = with_retries(c.get_jwks, "GET /.well-known/jwks.json", backoff=backoff,
                                give_up_after=give_up_after)
            jws = body.get("jws") if isinstance(body, dict) else None
            if not isinstance(jws, str):
                raise BridgeError(f"GET /v1/certificates/{cert_id} returned no jws")
        else:
            raise BridgeError("no certificate: give --server (and --token) or --certificate-file and --jwks")
    try:
        summary = verify_certificate(jws, jwks, now=now)
    except VerificationFailed as exc:
        raise BridgeError(f"certificate {cert_id} does not verify: {exc.message}") from None
    payload = summary["payload"]
    if payload.get("jti") != cert_id:
        raise BridgeError(f"the certificate fetched for {cert_id} is {payload.get('jti')!r}")
    if now is None:
        spool.store_certificate(jws, jwks, time.time())
    return CertificateView.from_payload(payload), jwks


@dataclass
class RunResult:
    """How a run ended; `exit_code` is what `veriros-bridge` returns."""

    exit_code: int
    produced: int = 0
    acknowledged: int = 0
    duplicates: int = 0
    left: int = 0
    ledger_head: dict[str, Any] | None = None
    error: str | None = None
    delays_ms: list[float] = field(default_factory=list)
    stats: dict[str, Any] = field(default_factory=dict)
    final_status: dict[str, Any] | None = None  # the certificate's verified status once the CA evaluated the run

    def summary(self) -> dict[str, Any]:
        out: dict[str, Any] = {"ok": self.exit_code == 0, "produced": self.produced,
                               "acknowledged": self.acknowledged, "duplicates": self.duplicates,
                               "left_in_spool": self.left, "ledger_head": self.ledger_head}
        if self.delays_ms:
            d = sorted(self.delays_ms)
            out["delay_ms"] = {"p50": round(d[len(d) // 2], 2), "p99": round(d[min(len(d) - 1, len(d) * 99 // 100)], 2),
                               "max": round(d[-1], 2)}
        if self.final_status is not None:
            out.update(self.final_status)
        if self.error:
            out["error"] = self.error
        out.update(self.stats)
        return out


class Sender(threading.Thread):
    """Drains the spool to the CA (see the module docstring)."""

    def __init__(self, spool: Spool, client: CAClient, cert_id: str, *, batch_size: int = 500,
                 give_up_after: float | None = None, backoff: Backoff | None = None,
                 record_delays: bool = False) -> None:
        super().__init__(name="veriros-sender", daemon=True)
        self.spool = spool
        self.client = client
        self.cert_id = cert_id
        self.batch_size = max(1, min(MAX_BATCH, batch_size))
        self.give_up_after = give_up_after
        self.backoff = backoff or Backoff()
        self.wake = threading.Event()
        self.producer_done = threading.Event()
        self.stop_now = threading.Event()
        self.failure: BridgeError | None = None
        self.acknowledged = 0
        self.duplicates = 0
        self.ledger_head: dict[str, Any] | None = None
        self.record_delays = record_delays
        self.delays_ms: list[float] = []
        self._last_progress = time.monotonic()

    def run(self) -> None:
        try:
            self._loop()
        except BridgeError as exc:
            self.failure = exc
        except Exception as exc:
            log.exception("sender crashed")
            self.failure = BridgeError(f"sender crashed: {type(exc).__name__}: {exc}")

    def _loop(self) -> None:
        while not self.stop_now.is_set():
            batch = self.spool.pending(self.batch_size)
            if not batch:
                if self.producer_done.is_set() and self.spool.count() == 0:
                    return
                self._last_progress = time.monotonic()  # nothing waiting is not a lack of progress
                self.wake.wait(0.05)
                self.wake.clear()
                continue
            bodies = [p.body for p in batch]
            answer = with_retries(lambda b=bodies: self.client.post_evidence(self.cert_id, b),  # type: ignore[misc]
                                  f"POST evidence seq {batch[0].seq}..{batch[-1].seq}", backoff=self.backoff,
                                  give_up_after=self.give_up_after, since=self._last_progress,
                                  should_stop=self.stop_now.is_set)
            acked = time.time_ns()
            self.spool.acknowledge([p.seq for p in batch])
            self._last_progress = time.monotonic()
            self.acknowledged += int(answer.get("accepted", 0))
            self.duplicates += int(answer.get("duplicates", 0))
            self.ledger_head = answer.get("ledger_head")
            if self.record_delays:
                self.delays_ms.extend((acked - p.created_ns) / 1e6 for p in batch)


class Producer:
    """Feeds messages through the engine into the spool, skipping what a previous run of this source spooled."""

    def __init__(self, spool: Spool, engine: EvidenceEngine, cursor: SourceCursor, *, flush_tuples: int = 200,
                 flush_s: float = 0.02, on_flush: Callable[[], None] | None = None) -> None:
        self.spool = spool
        self.engine = engine
        self.cursor = cursor
        self.flush_tuples = flush_tuples
        self.flush_s = flush_s
        self.on_flush = on_flush
        self.index = 0  # index of the next tuple this source produces
        self.spooled = 0
        self._buffer: list[Evidence] = []
        self._stamps: list[int] = []
        self._last_flush = time.monotonic()

    def feed(self, messages: Iterable[Message | None]) -> None:
        """Evaluate and spool `messages`; a None item is an idle tick from a live source."""
        on_message = self.engine.on_message
        wall = time.time_ns
        for item in messages:
            if item is None:  # a live source with nothing new: still flush what waits (latency, durability)
                if self._buffer and time.monotonic() - self._last_flush >= self.flush_s:
                    self.flush()
                continue
            topic, ts, msg = item
            handled = wall()
            for ev in on_message(topic, ts, msg):
                if self.index >= self.cursor.produced:
                    self._buffer.append(ev)
                    self._stamps.append(handled)
                self.index += 1
            if self._buffer and (len(self._buffer) >= self.flush_tuples
                                 or time.monotonic() - self._last_flush >= self.flush_s):
                self.flush()

    def flush(self) -> None:
        self._last_flush = time.monotonic()
        if not self._buffer:
            return
        # Buffered tuples are the source's tuples cursor.produced, cursor.produced + 1, ... in order.
        self.cursor = self.spool.append(self.cursor, self.cursor.produced, self._buffer, self._stamps)
        self.spooled += len(self._buffer)
        self._buffer = []
        self._stamps = []
        if self.on_flush is not None:
            self.on_flush()


def run(spool: Spool, client: CAClient, engine: EvidenceEngine, cursor: SourceCursor,
        messages: Callable[[Callable[[], bool]], Iterable[Message | None]], *, batch_size: int = 500,
        give_up_after: float | None = None, record_delays: bool = False, drain_timeout: float | None = None,
        stop: threading.Event | None = None, backoff: Backoff | None = None) -> RunResult:
    """Produce and send concurrently; return once every tuple is acknowledged (or sending failed).

    `messages(should_stop)` yields the source's messages. `stop` (set by a signal handler) ends a run early:
    the producer stops, and the sender gets `drain_timeout` seconds to empty the spool (exit code 0 only if
    it did; what is left stays spooled either way).
    """
    stop = stop or threading.Event()
    sender = Sender(spool, client, engine.cert.cert_id, batch_size=batch_size, give_up_after=give_up_after,
                    record_delays=record_delays, backoff=backoff)
    producer = Producer(spool, engine, cursor, on_flush=sender.wake.set)
    sender.start()
    error: str | None = None
    exit_code = 0
    try:
        producer.feed(messages(lambda: stop.is_set() or (sender.failure is not None)))
        producer.flush()
        if not stop.is_set() and sender.failure is None:
            spool.mark_complete(producer.cursor)
    except BridgeError as exc:
        producer.flush()
        error, exit_code = exc.message, 1
    except KeyboardInterrupt:
        producer.flush()
        stop.set()
    finally:
        sender.producer_done.set()
        sender.wake.set()
    if exit_code == 0 and stop.is_set():
        sender.join(drain_timeout)
        sender.stop_now.set()
    if exit_code != 0:
        sender.stop_now.set()
    sender.join()
    if sender.failure is not None and error is None:
        error = sender.failure.message
        exit_code = 3 if isinstance(sender.failure, ServerRefused) else 4 if isinstance(sender.failure, GaveUp) else 1
    left = spool.count()
    if exit_code == 0 and left:  # stopped by a signal before the spool drained
        exit_code = 4
        error = "stopped before every tuple was acknowledged"
    stats = engine.finish()
    result = RunResult(exit_code, produced=producer.spooled, acknowledged=sender.acknowledged,
                       duplicates=sender.duplicates, left=left, ledger_head=sender.ledger_head, error=error,
                       delays_ms=sender.delays_ms,
                       stats={"messages": stats.messages, "tuples_evaluated": stats.tuples,
                              "skipped_already_spooled": min(producer.index, cursor.produced),
                              "before_mission_start": stats.before_start, "duplicate_legs": stats.duplicate_legs,
                              "unknown_legs": stats.unknown_legs, "stl": stats.stl})
    return result


__all__ = ["Producer", "RunResult", "Sender", "Transient", "load_certificate", "run"]
