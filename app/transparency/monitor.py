"""`veriros log verify`: a monitor that audits the whole log from what it publishes (SPEC §13).

It reads the checkpoint, every entry bundle and every hash tile over the C2SP tlog-tiles API, and checks:

1. the checkpoint is signed by the log key (pinned in the state file after the first run, or `--log-key`)
   and, if asked, cosigned by K of the given witnesses;
2. every leaf is a ledger entry in the exact RFC 8785 form §6 hashes, with seq = index + 1;
3. the root recomputed from the leaves is the checkpoint's, and every hash tile equals the recomputed one
   (a rewritten entry shows up at its own seq);
4. the tree extends the checkpoint seen last (the state file keeps it and its leaf hashes, so a rewrite is
   located) and any `--from-checkpoint` one; the log's own consistency proof is cross-checked;
5. the §6 hash chain over the same entries (with an auditor token, compared with the CA's stored chain);
6. every status and revocation entry is the one the policy rules produce from the log's evidence
   (app/transparency/replay.py; needs the certificates, so an auditor token, or `--no-replay`).

The run stops judging at the first bad entry and names its seq. Entry bundles and tiles are fetched in
parallel ahead of the check, so a 1 000 000-entry log is read in well under a minute.
"""

from __future__ import annotations

import base64
import json
import os
import secrets
from collections import deque
from collections.abc import Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import orjson

from app.certs.jws import TYP_CERT, verify_token
from app.errors import VerificationFailed, VerirosError
from app.ledger.hashing import GENESIS_HASH, CanonicalError, canonical_body, chain_hash, entry_bytes
from app.transparency.checkpoint import Checkpoint, open_checkpoint
from app.transparency.note import ALG_COSIGNATURE_V1, ALG_ED25519, NoteError, Verifier
from app.transparency.replay import BadEntry, PolicyReplay, jws_sha256
from app.transparency.verify import HASH_SIZE, CompactRange, ProofError, leaf_hash, verify_consistency

TILE_HEIGHT = 8
TILE_WIDTH = 1 << TILE_HEIGHT
STATE_FORMAT = "veriros-monitor-state/v1"
LOG_PREFIX = "/v1/log/"
PREFETCH = 24


class MonitorError(VerirosError):
    """The monitor could not do its work (unreachable server, unreadable state file): exit 1, not 4."""

    code = "monitor_error"


class LogInconsistent(VerificationFailed):
    """The log contradicts itself, its signatures, a checkpoint seen before or the policy rules: exit 4."""

    def __init__(self, message: str, seq: int | None = None) -> None:
        super().__init__(message if seq is None else f"seq {seq}: {message}")
        self.seq = seq


def tile_path(level: int | str, index: int, width: int | None = None) -> str:
    """`tile/<L>/<N>[.p/<W>]` with N in zero-padded 3-digit groups, all but the last prefixed `x`."""
    groups = [f"{index % 1000:03d}"]
    index //= 1000
    while index:
        groups.append(f"x{index % 1000:03d}")
        index //= 1000
    path = f"tile/{level}/" + "/".join(reversed(groups))
    return path if width is None else f"{path}.p/{width}"


def parse_bundle(data: bytes, expected: int) -> list[bytes]:
    """An entry bundle: big-endian uint16 length and the leaf data, `expected` times, nothing after."""
    out: list[bytes] = []
    pos, n = 0, len(data)
    while pos < n:
        if pos + 2 > n:
            raise ValueError("a truncated length prefix")
        size = int.from_bytes(data[pos:pos + 2], "big")
        pos += 2
        if pos + size > n:
            raise ValueError("an entry runs past the end of the bundle")
        out.append(data[pos:pos + size])
        pos += size
    if len(out) != expected:
        raise ValueError(f"{len(out)} entries where {expected} were expected")
    return out


@dataclass(slots=True)
class Leaf:
    """A leaf read back as a ledger entry (`body` parsed, numbers as the JSON text has them)."""

    seq: int
    kind: str
    certificate_id: str | None
    body_text: str
    recorded_at: str
    body: Any


_REWRITTEN = ("the entry the log serves does not hash to the leaf in its hash tiles: the entry was rewritten "
              "after it was logged")
_TAIL = ',"certificate_id":'
_FIELDS = frozenset({"body", "certificate_id", "kind", "recorded_at", "seq"})


_NESTED = (dict, list, float)


def _has_float(obj: Any) -> bool:
    """Does a parsed JSON value hold a non-integer number anywhere? (Flat objects, the usual evidence body,
    are answered by one pass over their values.)"""
    if type(obj) is dict and not any(type(v) in _NESTED for v in obj.values()):
        return False
    stack = [obj]
    while stack:
        o = stack.pop()
        if isinstance(o, float):
            return True
        if isinstance(o, dict):
            stack.extend(o.values())
        elif isinstance(o, list):
            stack.extend(o)
    return False


def _canonical(body: Any, body_text: str, body_bytes: bytes) -> bool:
    """Is `body_text` exactly the RFC 8785 text of `body`? For ASCII text without non-integer numbers, sorted
    compact JSON (orjson writes it byte for byte as the stdlib encoder does) is RFC 8785: floats need ECMAScript
    formatting and non-ASCII keys UTF-16 order, so those take the full canonicaliser."""
    if body_text.isascii() and not _has_float(body):
        try:
            return bool(orjson.dumps(body, option=orjson.OPT_SORT_KEYS) == body_bytes)
        except (TypeError, orjson.JSONEncodeError):
            pass  # e.g. an integer beyond 64 bits: the canonicaliser decides
    try:
        return canonical_body(body) == body_text
    except CanonicalError:
        return False


def parse_leaf(data: bytes, seq: int) -> Leaf:
    """Read a leaf as the §6 entry it must be, in exactly the RFC 8785 bytes the chain hashes (or BadEntry)."""
    try:
        text = data.decode("utf-8")
        try:
            entry = orjson.loads(data)
        except orjson.JSONDecodeError:
            entry = json.loads(text)  # what orjson refuses (integers beyond 64 bits, NaN) still gets judged
    except (UnicodeDecodeError, ValueError):
        raise BadEntry(seq, "the leaf is not a ledger entry (not UTF-8 JSON)") from None
    if not isinstance(entry, dict) or entry.keys() != _FIELDS:
        raise BadEntry(seq, "the leaf is not a ledger entry ({body, certificate_id, kind, recorded_at, seq})")
    cid, kind, recorded_at, leaf_seq = entry["certificate_id"], entry["kind"], entry["recorded_at"], entry["seq"]
    if leaf_seq != seq or isinstance(leaf_seq, bool):
        raise BadEntry(seq, f"leaf {seq - 1} holds the entry with seq {leaf_seq!r}")
    if not isinstance(kind, str) or not isinstance(recorded_at, str) or not (cid is None or isinstance(cid, str)):
        raise BadEntry(seq, "the leaf's kind, recorded_at or certificate_id has the wrong type")
    # The fixed fields follow the body, and no string value can hold an unescaped quote: the last
    # occurrence of the certificate_id key is the real one.
    cut = text.rfind(_TAIL)
    ok = text.startswith('{"body":') and cut > 8
    body_text = text[8:cut] if ok else ""
    if not ok or not _canonical(entry["body"], body_text, data[8:8 + len(body_text.encode("utf-8"))]) \
            or entry_bytes(seq, kind, cid, body_text, recorded_at) != data:
        raise BadEntry(seq, "the leaf is not the RFC 8785 form of its entry, so it is not what the chain hashes")
    return Leaf(seq, kind, cid, body_text, recorded_at, entry["body"])


# ---------------------------------------------------------------------------------------------------- state


@dataclass
class MonitorState:
    """What a monitor remembers between runs: the log key, the last verified checkpoint and its leaf hashes."""

    log_key: str
    checkpoint: str
    size: int
    root: bytes
    chain_head: str
    leaves: bytes | None = None  # size * 32 bytes, when the sidecar file was readable

    @classmethod
    def load(cls, path: Path) -> MonitorState | None:
        """Read a state file (None if it does not exist yet); MonitorError if it is unreadable."""
        try:
            raw = path.read_text(encoding="utf-8")
        except FileNotFoundError:
            return None
        except OSError as exc:
            raise MonitorError(f"cannot read the state file {path}: {exc.strerror}") from None
        try:
            d = json.loads(raw)
            if d.get("format") != STATE_FORMAT:
                raise ValueError(f"format is not {STATE_FORMAT}")
            state = cls(str(d["log_key"]), str(d["checkpoint"]), int(d["size"]), base64.b64decode(d["root"]),
                        str(d["chain_head"]))
        except (ValueError, KeyError, TypeError) as exc:
            raise MonitorError(f"{path} is not a monitor state file: {exc}") from None
        try:
            leaves = _leaves_path(path).read_bytes()
        except OSError:
            leaves = b""
        state.leaves = leaves if len(leaves) == state.size * HASH_SIZE else None
        return state

    def save(self, path: Path) -> None:
        """Write the state atomically (leaf hashes first, then the JSON that refers to them)."""
        d = {"format": STATE_FORMAT, "log_key": self.log_key, "checkpoint": self.checkpoint, "size": self.size,
             "root": base64.b64encode(self.root).decode("ascii"), "chain_head": self.chain_head}
        try:
            if self.leaves is not None:
                _atomic_write(_leaves_path(path), self.leaves)
            _atomic_write(path, (json.dumps(d, indent=1) + "\n").encode("utf-8"))
        except OSError as exc:
            raise MonitorError(f"cannot write the state file {path}: {exc.strerror}") from None


def _leaves_path(path: Path) -> Path:
    return path.with_name(path.name + ".leaves")


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view):]
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


# ---------------------------------------------------------------------------------------------------- HTTP


class LogClient:
    """Reads a CA's public log over HTTP, a few requests in flight at a time."""

    def __init__(self, server: str, *, token: str | None = None, timeout_s: float = 30.0, workers: int = 4,
                 transport: httpx.BaseTransport | None = None) -> None:
        self.server = server.rstrip("/")
        self._http = httpx.Client(base_url=self.server, timeout=timeout_s, trust_env=False, transport=transport,
                                  limits=httpx.Limits(max_keepalive_connections=workers, max_connections=workers))
        self._auth = {"Authorization": f"Bearer {token}"} if token else {}
        self._pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="veriros-monitor")

    @property
    def has_token(self) -> bool:
        """Whether requests that need an auditor can be made."""
        return bool(self._auth)

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)
        self._http.close()

    def get(self, path: str, *, auth: bool = False, params: dict[str, Any] | None = None) -> httpx.Response:
        try:
            return self._http.get(path, headers=self._auth if auth else None, params=params)
        except httpx.HTTPError as exc:
            raise MonitorError(f"cannot reach {self.server}: {exc}") from None

    def log_get(self, path: str) -> bytes | None:
        """A log resource under /v1/log/ (None for 404); other failures are MonitorError."""
        r = self.get(LOG_PREFIX + path)
        if r.status_code == 404:
            return None
        if r.status_code != 200:
            raise MonitorError(f"GET {LOG_PREFIX}{path}: HTTP {r.status_code}")
        return r.content

    def prefetch(self, paths: Sequence[tuple[str, ...]]) -> Iterator[list[bytes | None]]:
        """For each tuple of paths, in order, their contents (fetched ahead in parallel)."""
        window: deque[list[Future[bytes | None]]] = deque()
        it = iter(paths)

        def fill() -> None:
            while len(window) < PREFETCH:
                nxt = next(it, None)
                if nxt is None:
                    return
                window.append([self._pool.submit(self.log_get, p) for p in nxt])

        fill()
        while window:
            futures = window.popleft()
            fill()
            yield [f.result() for f in futures]


# ---------------------------------------------------------------------------------------------------- the run


@dataclass
class MonitorResult:
    """The outcome of one run (`--json` prints `to_dict()`)."""

    ok: bool = False
    origin: str | None = None
    size: int = 0
    root: str | None = None
    chain_head: str | None = None
    first_bad_seq: int | None = None
    problem: str | None = None
    previous_size: int | None = None
    witnesses: list[str] = field(default_factory=list)
    replay: dict[str, Any] | None = None
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {"ok": self.ok, "origin": self.origin, "size": self.size, "root": self.root,
                "chain_head": self.chain_head, "first_bad_seq": self.first_bad_seq, "problem": self.problem,
                "previous_size": self.previous_size, "witnesses": self.witnesses, "replay": self.replay,
                "notes": self.notes}


@dataclass
class MonitorOptions:
    """What to check beyond the log itself."""

    log_key: Verifier | None = None
    witnesses: Sequence[Verifier] = ()
    min_witnesses: int = 0
    from_checkpoint: str | None = None
    replay: bool = True
    all_tiles: bool = False  # also read every full level-0 tile (the level-1 tiles cover them already)


class Monitor:
    """One audit run against `client`; `run(state)` returns the result and the state to save (if all is well)."""

    def __init__(self, client: LogClient, options: MonitorOptions) -> None:
        self.client = client
        self.options = options
        self._jwks: Any = None
        self._chain = bytearray()  # the recomputed chain hash after every entry, to locate a divergence
        self.note_text = ""

    # -------------------------------------------------------------------------------------------- set-up

    def _log_key(self, state: MonitorState | None, result: MonitorResult) -> Verifier:
        pinned = None if state is None else _parse_vkey(state.log_key, "the state file's log key", ALG_ED25519)
        given = self.options.log_key
        if given is not None:
            if pinned is not None and pinned != given:
                raise LogInconsistent(f"--log-key {given.vkey} is not the key pinned in the state file "
                                      f"({pinned.vkey}); a changed log key needs a new state file")
            return given
        if pinned is not None:
            return pinned
        raw = self.client.log_get("key")
        if raw is None:
            raise MonitorError(f"{self.client.server} serves no log key at {LOG_PREFIX}key; pass --log-key")
        key = _parse_vkey(raw.decode("utf-8", "replace"), "the served log key", ALG_ED25519)
        result.notes.append(f"trusted the log key the server serves ({key.vkey}) on first use; pass --log-key "
                            "to pin one you obtained independently")
        return key

    def _checkpoint(self, key: Verifier, result: MonitorResult) -> Checkpoint:
        raw = self.client.log_get("checkpoint")
        if raw is None:
            raise MonitorError(f"{self.client.server} serves no checkpoint at {LOG_PREFIX}checkpoint")
        try:
            cp, opened = open_checkpoint(raw, key, self.options.witnesses)
        except NoteError as exc:
            raise LogInconsistent(f"the checkpoint does not verify with the log key {key.vkey}: {exc}") from None
        result.origin, result.size, result.root = cp.origin, cp.size, base64.b64encode(cp.root_hash).decode()
        names = {w.name: w for w in self.options.witnesses}
        result.witnesses = sorted({s.name for s in opened.verified if s.name in names and
                                   opened.verified_by(names[s.name])})
        if len(result.witnesses) < self.options.min_witnesses:
            raise LogInconsistent(f"the checkpoint carries {len(result.witnesses)} valid cosignature(s) of the "
                                  f"given witnesses, fewer than --min-witnesses {self.options.min_witnesses}")
        self.note_text = raw.decode("utf-8")
        return cp

    def _prior(self, key: Verifier, state: MonitorState | None) -> list[tuple[str, Checkpoint, bytes | None]]:
        """Checkpoints the log must extend: the one seen last (with its leaf hashes) and --from-checkpoint."""
        out: list[tuple[str, Checkpoint, bytes | None]] = []
        if state is not None:
            try:
                cp, _ = open_checkpoint(state.checkpoint, key)
            except NoteError as exc:
                raise MonitorError(f"the state file's checkpoint does not verify: {exc}") from None
            out.append(("the checkpoint this monitor verified last", cp, state.leaves))
        if self.options.from_checkpoint is not None:
            try:
                cp, _ = open_checkpoint(self.options.from_checkpoint, key)
            except NoteError as exc:
                raise LogInconsistent(f"--from-checkpoint does not verify with the log key: {exc}") from None
            out.append(("the --from-checkpoint checkpoint", cp, None))
        return out

    # -------------------------------------------------------------------------------------------- run

    def run(self, state: MonitorState | None) -> tuple[MonitorResult, MonitorState | None]:
        """Audit the log. LogInconsistent and BadEntry end up in the result (ok False); MonitorError propagates."""
        result = MonitorResult()
        try:
            new_state = self._run(state, result)
        except BadEntry as exc:
            result.first_bad_seq, result.problem = exc.seq, exc.message
            return result, None
        except LogInconsistent as exc:
            result.first_bad_seq, result.problem = exc.seq, exc.message
            return result, None
        result.ok = True
        return result, new_state

    def _run(self, state: MonitorState | None, result: MonitorResult) -> MonitorState:
        key = self._log_key(state, result)
        cp = self._checkpoint(key, result)
        prior = self._prior(key, state)
        for what, old, _ in prior:
            if old.size > cp.size:
                raise LogInconsistent(f"the log shrank: {what} has {old.size} entries, the log now {cp.size} "
                                      "(rolled back or truncated)", seq=cp.size + 1)
        if state is not None:
            result.previous_size = state.size
        roots_at = {old.size for _, old, _ in prior}
        seen_roots: dict[int, bytes] = {}
        old_leaves = next((lv for _, _, lv in prior if lv is not None), None)
        computed: dict[int, list[bytes]] = {}

        def on_subtree(height: int, index: int, digest: bytes) -> None:
            if height and height % TILE_HEIGHT == 0:
                computed.setdefault(height // TILE_HEIGHT, []).append(digest)

        tree = CompactRange(on_subtree)
        prev = GENESIS_HASH
        replay = PolicyReplay(self._certificate_payload) if self.options.replay else None
        # Problems found while reading are kept, not raised at once: a rewritten entry can make the policy
        # replay stumble a few entries later, and the report must name the rewritten one (the lowest seq).
        found: list[tuple[int, str]] = []
        leaf_hashes = bytearray()
        full, rest = divmod(cp.size, TILE_WIDTH)
        jobs: list[tuple[str, ...]] = []
        widths: list[int] = []
        for n in range(full + (1 if rest else 0)):
            w = TILE_WIDTH if n < full else rest
            paths: tuple[str, ...] = (tile_path("entries", n, None if w == TILE_WIDTH else w),)
            # Full level-0 tiles are covered by the level-1 tiles checked below (each hashes to one entry
            # there); the partial one at the right edge is not, so it is read with its bundle.
            if self.options.all_tiles or w != TILE_WIDTH:
                paths += (tile_path(0, n, None if w == TILE_WIDTH else w),)
            jobs.append(paths)
            widths.append(w)
        for n, fetched in enumerate(self.client.prefetch(jobs)):
            w = widths[n]
            bundle = fetched[0] if fetched[0] is not None else self._full_fallback("entries", n, w)
            if bundle is None:
                raise LogInconsistent(f"the log does not serve entry bundle {n} ({jobs[n][0]}) that its checkpoint "
                                      "covers", seq=n * TILE_WIDTH + 1)
            try:
                leaves = parse_bundle(bundle, w)
            except ValueError as exc:
                raise LogInconsistent(f"entry bundle {n} is malformed: {exc}", seq=n * TILE_WIDTH + 1) from None
            tile: bytes | None = None
            if len(fetched) > 1:
                tile = fetched[1] if fetched[1] is not None else self._full_fallback(0, n, w)
                if tile is None or len(tile) < w * HASH_SIZE:
                    raise LogInconsistent(f"the log does not serve hash tile {jobs[n][1]} that its checkpoint "
                                          "covers", seq=n * TILE_WIDTH + 1)
            base = n * TILE_WIDTH
            for i, data in enumerate(leaves):
                index = base + i
                seq = index + 1
                lh = leaf_hash(data)
                tree.append(lh)
                leaf_hashes += lh
                prev = chain_hash(prev, data)
                self._chain += prev
                if tree.size in roots_at:
                    seen_roots[tree.size] = tree.root()
                if found:
                    continue  # judged already: only the hashes are still needed
                if tile is not None and tile[i * HASH_SIZE:(i + 1) * HASH_SIZE] != lh:
                    found.append((seq, _REWRITTEN))
                    continue
                if old_leaves is not None and index * HASH_SIZE < len(old_leaves) and \
                        old_leaves[index * HASH_SIZE:(index + 1) * HASH_SIZE] != lh:
                    found.append((seq, "this entry differs from the one the log served when this monitor last "
                                       "verified it: history was rewritten"))
                    continue
                try:
                    leaf = parse_leaf(data, seq)
                    if replay is not None:
                        replay.feed(seq, leaf.kind, leaf.certificate_id, leaf.body_text, leaf.recorded_at, leaf.body)
                except BadEntry as exc:
                    found.append((exc.seq, exc.detail))
        root = tree.root()
        located = self._check_upper_tiles(cp.size, computed, leaf_hashes)
        if located is not None:
            found.append(located)
        if root != cp.root_hash and not found:
            found.append((1, f"the entries hash to root {base64.b64encode(root).decode()}, not the checkpoint's "
                             f"{result.root}"))
        if found:
            seq, message = min(found)
            raise LogInconsistent(message, seq=seq)
        for what, old, _ in prior:
            got = seen_roots.get(old.size, tree.root() if old.size == 0 else None)
            if old.size and got != old.root_hash:
                raise LogInconsistent(f"the log is not consistent with {what} (size {old.size}): its first "
                                      f"{old.size} entries now hash to another root (a fork, or a rewrite)")
            self._cross_check_proof(old, cp, what, result)
        result.chain_head = prev.hex()
        self._compare_chain(cp.size, prev, result)
        if replay is not None:
            try:
                result.replay = replay.finish().to_dict()
            except BadEntry as exc:
                raise LogInconsistent(exc.detail, seq=exc.seq) from None
        else:
            result.notes.append("policy replay skipped (--no-replay)")
        return MonitorState(key.vkey, self.note_text, cp.size, cp.root_hash, prev.hex(), bytes(leaf_hashes))

    def _full_fallback(self, level: int | str, n: int, width: int) -> bytes | None:
        """A partial tile may be gone once the full one exists (tlog-tiles): read the full one's prefix."""
        if width == TILE_WIDTH:
            return None
        full = self.client.log_get(tile_path(level, n))
        if full is None:
            return None
        if level == "entries":
            try:
                return _bundle_prefix(full, width)
            except ValueError:
                return None
        return full[:width * HASH_SIZE]

    def _check_upper_tiles(self, size: int, computed: dict[int, list[bytes]],
                           leaf_hashes: bytes | bytearray) -> tuple[int, str] | None:
        """Hash tiles at level 1 and up must equal the subtree hashes recomputed from the entries.

        Returns (seq, problem) for the first difference, located down to the entry: the lowest level's first
        differing hash names a 256-entry block, whose level-0 tile then names the leaf.
        """
        level = 1
        while size >> (TILE_HEIGHT * level):
            count = size >> (TILE_HEIGHT * level)  # complete hashes at this level
            hashes = computed.get(level, [])
            for n in range((count + TILE_WIDTH - 1) // TILE_WIDTH):
                w = min(TILE_WIDTH, count - n * TILE_WIDTH)
                path = tile_path(level, n, None if w == TILE_WIDTH else w)
                tile = self.client.log_get(path) or self._full_fallback(level, n, w)
                want = b"".join(hashes[n * TILE_WIDTH:n * TILE_WIDTH + w])
                if tile is not None and tile[:w * HASH_SIZE] == want:
                    continue
                if tile is None or len(tile) < w * HASH_SIZE:
                    first = n * TILE_WIDTH ** (level + 1)
                    return first + 1, f"the log does not serve hash tile {path} that its checkpoint covers"
                k = next(j for j in range(w) if tile[j * HASH_SIZE:(j + 1) * HASH_SIZE] != want[j * HASH_SIZE:
                                                                                             (j + 1) * HASH_SIZE])
                block = n * TILE_WIDTH + k  # a subtree of 256**level entries whose served hash differs
                if level == 1:
                    return self._locate_leaf(block, leaf_hashes)
                first = block * TILE_WIDTH ** level
                return first + 1, (f"hash tile {path} differs from the hashes of the entries it covers (from seq "
                                   f"{first + 1}), while the tiles below agree: the tiles contradict each other")
            level += 1
        return None

    def _locate_leaf(self, block: int, leaf_hashes: bytes | bytearray) -> tuple[int, str]:
        """Within a full 256-entry block whose hash differs, the first entry whose leaf hash differs."""
        tile = self.client.log_get(tile_path(0, block))
        first = block * TILE_WIDTH
        if tile is None or len(tile) != TILE_WIDTH * HASH_SIZE:
            return first + 1, (f"the entries from seq {first + 1} to {first + TILE_WIDTH} do not hash to the log's "
                               f"tiles, and the log does not serve {tile_path(0, block)}")
        for j in range(TILE_WIDTH):
            at = (first + j) * HASH_SIZE
            if tile[j * HASH_SIZE:(j + 1) * HASH_SIZE] != leaf_hashes[at:at + HASH_SIZE]:
                return first + j + 1, _REWRITTEN
        return first + 1, (f"hash tile {tile_path(0, block)} does not hash to its entry in {tile_path(1, block // 256)}"
                           ": the tiles contradict each other")

    def _cross_check_proof(self, old: Checkpoint, cp: Checkpoint, what: str, result: MonitorResult) -> None:
        """The log's own consistency proof from `old` must verify (an independent check of the producer)."""
        if not 0 < old.size < cp.size:
            return
        r = self.client.get(LOG_PREFIX + "proof/consistency", params={"from": old.size, "to": cp.size})
        if r.status_code != 200:
            result.notes.append(f"the log serves no consistency proof from {old.size} to {cp.size} "
                                f"(HTTP {r.status_code}); checked from the entries instead")
            return
        try:
            hashes = [base64.b64decode(h, validate=True) for h in r.json()["hashes"]]
            verify_consistency(old.size, cp.size, old.root_hash, cp.root_hash, hashes)
        except (ValueError, KeyError, TypeError, ProofError) as exc:
            raise LogInconsistent(f"the log's consistency proof from {what} (size {old.size}) to size {cp.size} "
                                  f"does not verify: {exc}") from None

    def _compare_chain(self, size: int, head: bytes, result: MonitorResult) -> None:
        """With an auditor token, the CA's stored §6 chain at the checkpoint's size must be the recomputed one."""
        if size == 0 or not self.client.has_token:
            if size:
                result.notes.append("the §6 chain was recomputed from the log; give an auditor token to compare "
                                    "it with the CA's stored chain")
            return
        stored = self._stored_hash(size)
        if stored is None:
            return
        if stored == head.hex():
            return
        # Find the first seq where the CA's stored chain and the log's entries part (binary search).
        lo, hi = 1, size
        while lo < hi:
            mid = (lo + hi) // 2
            if self._stored_hash(mid) != self._chain_at(mid):
                hi = mid
            else:
                lo = mid + 1
        raise LogInconsistent("the CA's stored ledger chain differs from the chain of the entries the log "
                              "published: the ledger row was changed after it was logged", seq=lo)

    def _stored_hash(self, seq: int) -> str | None:
        r = self.client.get("/v1/ledger/entries", auth=True, params={"from": seq, "limit": 1})
        if r.status_code in (401, 403):
            raise MonitorError(f"GET /v1/ledger/entries: HTTP {r.status_code}; the token must be an auditor's")
        if r.status_code != 200:
            raise MonitorError(f"GET /v1/ledger/entries: HTTP {r.status_code}")
        line = r.text.strip()
        if not line:
            raise LogInconsistent(f"the CA's ledger has no entry {seq}, which its log publishes", seq=seq)
        try:
            row = json.loads(line.splitlines()[0])
            if row.get("seq") != seq:
                raise LogInconsistent(f"the CA's ledger has no entry {seq}, which its log publishes", seq=seq)
            return str(row["hash"])
        except (ValueError, KeyError, AttributeError):
            raise MonitorError("GET /v1/ledger/entries answered something that is not a ledger entry") from None

    def _chain_at(self, seq: int) -> str:
        return bytes(self._chain[(seq - 1) * HASH_SIZE:seq * HASH_SIZE]).hex()

    # -------------------------------------------------------------------------------------------- certificates

    def _certificate_payload(self, certificate_id: str, want_sha256: str) -> Any:
        r = self.client.get(f"/v1/certificates/{certificate_id}", auth=True)
        if r.status_code in (401, 403):
            raise MonitorError(f"the policy replay reads each certificate (GET /v1/certificates/{{id}}: HTTP "
                               f"{r.status_code}): give an auditor token (--token, $VERIROS_TOKEN) or --no-replay")
        if r.status_code == 404:
            raise VerificationFailed("the log admits it but the CA does not serve it (GET /v1/certificates: 404)")
        if r.status_code != 200:
            raise MonitorError(f"GET /v1/certificates/{certificate_id}: HTTP {r.status_code}")
        try:
            token = r.json()["jws"]
        except (ValueError, KeyError, TypeError):
            raise MonitorError(f"GET /v1/certificates/{certificate_id} holds no jws") from None
        if not isinstance(token, str) or jws_sha256(token) != want_sha256:
            raise VerificationFailed("the certificate the CA serves is not the one its admission entry logged "
                                     "(jws_sha256 differs)")
        if self._jwks is None:
            jr = self.client.get("/.well-known/jwks.json")
            if jr.status_code != 200:
                raise MonitorError(f"GET /.well-known/jwks.json: HTTP {jr.status_code}")
            self._jwks = jr.json()
        header_payload = token.split(".")
        if len(header_payload) != 3:
            raise VerificationFailed("the certificate is not a compact JWS")
        # Verified as of its own issue time: an expired certificate's decisions are still audited.
        iat = _iat_of(token)
        return verify_token(token, self._jwks, typ=TYP_CERT, now=iat).payload


def _iat_of(token: str) -> float | None:
    try:
        part = token.split(".")[1]
        payload = json.loads(base64.urlsafe_b64decode(part + "=" * (-len(part) % 4)))
        iat = payload.get("iat")
        return float(iat) if isinstance(iat, (int, float)) and not isinstance(iat, bool) else None
    except (ValueError, IndexError, AttributeError):
        return None


def _bundle_prefix(full: bytes, count: int) -> bytes:
    pos = 0
    for _ in range(count):
        if pos + 2 > len(full):
            raise ValueError("short bundle")
        pos += 2 + int.from_bytes(full[pos:pos + 2], "big")
    if pos > len(full):
        raise ValueError("short bundle")
    return full[:pos]


def _parse_vkey(text: str, what: str, alg: int) -> Verifier:
    try:
        v = Verifier.parse(text.strip())
    except NoteError as exc:
        raise MonitorError(f"{what} is not a verifier key: {exc}") from None
    if v.alg != alg:
        kind = "an Ed25519 log key (type 0x01)" if alg == ALG_ED25519 else "a cosignature/v1 witness key (type 0x04)"
        raise MonitorError(f"{what} {v.name} is not {kind}")
    return v


def parse_witness_key(text: str) -> Verifier:
    """A witness's verifier key (type 0x04) for --witness, or MonitorError."""
    return _parse_vkey(text, "--witness", ALG_COSIGNATURE_V1)


def parse_log_key(text: str) -> Verifier:
    """A log's verifier key (type 0x01) for --log-key, or MonitorError."""
    return _parse_vkey(text, "--log-key", ALG_ED25519)

