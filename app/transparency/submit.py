"""The CA's witness client: submit each new checkpoint to the configured witnesses and collect cosignatures.

`VERIROS_WITNESSES` lists witnesses as ``URL VKEY`` pairs separated by ``;`` (the URL is the witness's
submission prefix; VKEY its `veriros witness key`). For every new checkpoint, `WitnessSubmitter.submit` asks
each witness in parallel, with the consistency proof from the size that witness last cosigned. It does not
know that size after a restart, so it starts from 0 and follows the witness's 409 answer (its size) once.
A witness that refuses (4xx, a size above ours, a bad answer) or cannot be reached is logged and counted and
never stops the CA: the checkpoint is then served with the cosignatures that were obtained.

The returned note is the checkpoint with the cosignature lines appended that verify against the witnesses'
own keys; anything else a witness answers is dropped.
"""

from __future__ import annotations

import base64
import logging
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import httpx

from app.transparency.checkpoint import Checkpoint
from app.transparency.note import ALG_COSIGNATURE_V1, Note, NoteError, Signature, Verifier, open_note, parse_note

log = logging.getLogger("veriros.witnesses")

SIZE_CONTENT_TYPE = "text/x.tlog.size"
MAX_ATTEMPTS = 3
ConsistencyProof = Callable[[int, int], Sequence[bytes]]


class WitnessConfigError(ValueError):
    """`VERIROS_WITNESSES` is malformed; the message names the entry."""


@dataclass(frozen=True, slots=True)
class WitnessConfig:
    """One configured witness: its submission URL and its cosignature/v1 verifier key."""

    url: str
    verifier: Verifier

    @property
    def name(self) -> str:
        return self.verifier.name


def parse_witnesses(text: str | None) -> list[WitnessConfig]:
    """Parse ``URL VKEY;URL VKEY...`` (blank entries ignored); raise WitnessConfigError naming the bad entry."""
    out: list[WitnessConfig] = []
    for i, entry in enumerate((text or "").split(";")):
        entry = entry.strip()
        if not entry:
            continue
        parts = entry.split()
        if len(parts) != 2:
            raise WitnessConfigError(f"VERIROS_WITNESSES entry {i + 1}: expected 'URL VKEY', got {entry!r}")
        url, vkey = parts
        if not url.startswith(("http://", "https://")):
            raise WitnessConfigError(f"VERIROS_WITNESSES entry {i + 1}: {url!r} is not an http(s) URL")
        try:
            v = Verifier.parse(vkey)
        except NoteError as exc:
            raise WitnessConfigError(f"VERIROS_WITNESSES entry {i + 1}: witness key: {exc}") from None
        if v.alg != ALG_COSIGNATURE_V1:
            raise WitnessConfigError(f"VERIROS_WITNESSES entry {i + 1}: {v.name} is not a cosignature/v1 "
                                     "witness key (type 0x04); `veriros witness key` prints one")
        if any(w.verifier == v for w in out):
            raise WitnessConfigError(f"VERIROS_WITNESSES entry {i + 1}: witness {v.name} is listed twice")
        out.append(WitnessConfig(url.rstrip("/"), v))
    return out


@dataclass
class WitnessState:
    """What the CA knows about one witness (shown by health and metrics)."""

    config: WitnessConfig
    size: int | None = None             # the size the witness last cosigned, as far as we know
    cosigned_at: float | None = None    # when it last cosigned (our clock)
    refusals: int = 0                   # answers that were a refusal (4xx, rollback, bad cosignature)
    errors: int = 0                     # unreachable, timeouts, 5xx
    last_problem: str | None = None

    def to_dict(self, now: float) -> dict[str, Any]:
        return {"name": self.config.name, "url": self.config.url, "size": self.size,
                "cosignature_age_s": None if self.cosigned_at is None else round(now - self.cosigned_at, 3),
                "refusals": self.refusals, "errors": self.errors, "last_problem": self.last_problem}


class _Refused(Exception):
    def __init__(self, reason: str, *, error: bool = False) -> None:
        super().__init__(reason)
        self.reason = reason
        self.error = error


@dataclass
class SubmitResult:
    """The checkpoint note with the cosignatures obtained, and who cosigned or refused."""

    note: str
    cosigned_by: list[str] = field(default_factory=list)
    refused: list[tuple[str, str]] = field(default_factory=list)


class WitnessSubmitter:
    """Submit checkpoints to witnesses (thread-safe; one instance per CA process)."""

    def __init__(self, witnesses: Sequence[WitnessConfig], *, client: httpx.Client | None = None,
                 timeout_s: float = 5.0, clock: Callable[[], float] = time.time,
                 registry: Any | None = None) -> None:
        self.states = [WitnessState(w) for w in witnesses]
        self._own_client = client is None
        self.client = client or httpx.Client(timeout=timeout_s, trust_env=False)
        self.clock = clock
        self._lock = threading.Lock()
        self._pool = ThreadPoolExecutor(max_workers=max(1, len(self.states)), thread_name_prefix="veriros-witness")
        self._refusal_counter: Any = None
        self._size_gauge: Any = None
        if registry is not None:
            from prometheus_client import Counter, Gauge

            self._refusal_counter = Counter("veriros_witness_refusals_total",
                                            "Checkpoints a witness refused or could not be asked to cosign",
                                            ["witness", "kind"], registry=registry)
            self._size_gauge = Gauge("veriros_witness_cosigned_size", "Tree size each witness last cosigned",
                                     ["witness"], registry=registry)

    @property
    def refusals_total(self) -> int:
        """Refusals and errors over all witnesses since start."""
        with self._lock:
            return sum(s.refusals + s.errors for s in self.states)

    def status(self) -> list[dict[str, Any]]:
        """Per witness: name, URL, size it cosigned, age of its last cosignature, refusals, errors, last problem."""
        now = self.clock()
        with self._lock:
            return [s.to_dict(now) for s in self.states]

    def close(self) -> None:
        self._pool.shutdown(wait=True)
        if self._own_client:
            self.client.close()

    def submit(self, note: str, consistency: ConsistencyProof) -> SubmitResult:
        """Ask every witness to cosign `note` (a signed checkpoint); return it with the cosignatures obtained.

        `consistency(old_size, new_size)` gives the RFC 9162 consistency proof between two sizes of the log.
        Never raises for a witness's failure; raises NoteError only if `note` itself is not a checkpoint.
        """
        parsed = parse_note(note)
        cp = Checkpoint.parse(parsed.text)
        if not self.states:
            return SubmitResult(note)
        futures = [self._pool.submit(self._one, s, note, parsed, cp, consistency) for s in self.states]
        result = SubmitResult(note)
        extra: list[Signature] = []
        for s, f in zip(self.states, futures, strict=True):
            outcome = f.result()
            if isinstance(outcome, str):
                result.refused.append((s.config.name, outcome))
            else:
                extra.extend(x for x in outcome if x not in parsed.signatures and x not in extra)
                result.cosigned_by.append(s.config.name)
        if extra:
            result.note = Note(parsed.text, (*parsed.signatures, *extra)).format()
        return result

    def _one(self, state: WitnessState, note: str, parsed: Note, cp: Checkpoint,
             consistency: ConsistencyProof) -> tuple[Signature, ...] | str:
        try:
            sigs = self._ask(state, note, parsed, cp, consistency)
        except _Refused as r:
            with self._lock:
                if r.error:
                    state.errors += 1
                else:
                    state.refusals += 1
                state.last_problem = r.reason
            if self._refusal_counter is not None:
                self._refusal_counter.labels(state.config.name, "error" if r.error else "refused").inc()
            log.warning("witness %s (%s) did not cosign %s at size %d: %s", state.config.name, state.config.url,
                        cp.origin, cp.size, r.reason)
            return r.reason
        with self._lock:
            state.size = cp.size
            state.cosigned_at = self.clock()
            state.last_problem = None
        if self._size_gauge is not None:
            self._size_gauge.labels(state.config.name).set(cp.size)
        return sigs

    def _ask(self, state: WitnessState, note: str, parsed: Note, cp: Checkpoint,
             consistency: ConsistencyProof) -> tuple[Signature, ...]:
        with self._lock:
            old = state.size if state.size is not None and state.size <= cp.size else 0
        for _ in range(MAX_ATTEMPTS):
            if old > cp.size:
                raise _Refused(f"the witness has cosigned size {old}, larger than this checkpoint's {cp.size}: "
                               "the log was rolled back or replaced")
            try:
                proof = list(consistency(old, cp.size)) if 0 < old < cp.size else []
            except Exception as exc:  # noqa: BLE001 - the tree could not prove it; report, keep serving
                raise _Refused(f"no consistency proof from {old} to {cp.size}: {exc}", error=True) from None
            body = f"old {old}\n" + "".join(base64.b64encode(h).decode("ascii") + "\n" for h in proof) + "\n" + note
            try:
                resp = self.client.post(state.config.url + "/add-checkpoint", content=body.encode("utf-8"))
            except httpx.HTTPError as exc:
                raise _Refused(f"unreachable: {exc}", error=True) from None
            if resp.status_code == 409 and resp.headers.get("content-type", "").split(";")[0] == SIZE_CONTENT_TYPE:
                text = resp.text.strip()
                if not text.isdigit():
                    raise _Refused(f"409 with an unreadable size {text[:40]!r}")
                old = int(text)
                with self._lock:
                    state.size = old
                continue
            if resp.status_code != 200:
                raise _Refused(f"HTTP {resp.status_code}: {resp.text.strip()[:200]}",
                               error=resp.status_code >= 500)
            return self._cosignatures(state, parsed, resp.text)
        raise _Refused(f"the witness's size kept changing over {MAX_ATTEMPTS} attempts")

    def _cosignatures(self, state: WitnessState, parsed: Note, answer: str) -> tuple[Signature, ...]:
        try:
            extra = parse_note(parsed.text + "\n" + answer).signatures
            opened = open_note(Note(parsed.text, extra), [state.config.verifier])
        except NoteError as exc:
            raise _Refused(f"its answer is not a valid cosignature: {exc}") from None
        return opened.verified
