"""A log served from memory in the C2SP tlog-tiles layout, for testing the monitor without the producer.

The tiles are computed here from the leaves (level 0 = leaf hashes, level L = hashes of 256**L-leaf
subtrees); tests then damage the served copy in the ways an attacker or a buggy CA would.
"""

from __future__ import annotations

import base64
import json
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import httpx
from starlette.testclient import TestClient

from app.ledger.hashing import canonical_body, entry_bytes
from app.transparency.checkpoint import Checkpoint, sign_checkpoint
from app.transparency.monitor import tile_path
from app.transparency.note import Signer
from app.transparency.verify import CompactRange, leaf_hash
from tests.unit.transparency.naivetree import consistency


@dataclass
class CA:
    """A CA running in-process, an auditor token, and its ledger as leaves and as parsed entries."""

    client: TestClient
    auditor: str
    leaves: list[bytes]
    entries: list[dict[str, Any]]


def leaves_from_ndjson(text: str) -> list[bytes]:
    """The leaf data (RFC 8785 entry bytes) of `GET /v1/ledger/entries` lines."""
    out = []
    for line in text.splitlines():
        e = json.loads(line)
        out.append(entry_bytes(e["seq"], e["kind"], e["certificate_id"], canonical_body(e["body"]),
                               e["recorded_at"]))
    return out


class StaticLog:
    """Resources under /v1/log/ for `leaves`, signed by `key`; `served` may be edited after `build()`."""

    def __init__(self, key: Signer, leaves: list[bytes]) -> None:
        self.key = key
        self.leaves = list(leaves)
        self.served: dict[str, bytes] = {}
        self.build()

    def build(self, size: int | None = None) -> None:
        """(Re)compute every tile, bundle and the checkpoint for the first `size` leaves (default: all)."""
        leaves = self.leaves[: len(self.leaves) if size is None else size]
        levels: dict[int, list[bytes]] = {}

        def on(height: int, index: int, digest: bytes) -> None:
            if height % 8 == 0:
                levels.setdefault(height // 8, []).append(digest)

        tree = CompactRange(on)
        for x in leaves:
            tree.append(leaf_hash(x))
        self.served = {"key": self.key.verifier.vkey.encode() + b"\n",
                       "checkpoint": sign_checkpoint(Checkpoint(self.key.name, len(leaves), tree.root()),
                                                     self.key).encode()}
        for level, hashes in levels.items():
            for n in range(0, len(hashes), 256):
                chunk = hashes[n:n + 256]
                path = tile_path(level, n // 256, None if len(chunk) == 256 else len(chunk))
                self.served[path] = b"".join(chunk)
        for n in range(0, len(leaves), 256):
            chunk = leaves[n:n + 256]
            path = tile_path("entries", n // 256, None if len(chunk) == 256 else len(chunk))
            self.served[path] = b"".join(len(x).to_bytes(2, "big") + x for x in chunk)
        self.size = len(leaves)

    def rewrite_bundle(self, index: int, data: bytes) -> None:
        """Serve other leaf data at `index` in its entry bundle, leaving tiles and checkpoint alone."""
        n = index // 256
        chunk = self.leaves[n * 256:min(len(self.leaves), n * 256 + 256)]
        chunk[index % 256] = data
        path = tile_path("entries", n, None if len(chunk) == 256 else len(chunk))
        self.served[path] = b"".join(len(x).to_bytes(2, "big") + x for x in chunk)

    def handler(self, fallback: Callable[[httpx.Request], httpx.Response]) -> Callable[[httpx.Request], httpx.Response]:
        """An httpx transport handler: /v1/log/ from here (proofs from the naive tree), the rest to `fallback`."""
        def handle(request: httpx.Request) -> httpx.Response:
            path = request.url.path
            if path == "/v1/log/proof/consistency":
                m, n = int(request.url.params["from"]), int(request.url.params["to"])
                hashes = [base64.b64encode(h).decode() for h in consistency(m, self.leaves[:n])]
                return httpx.Response(200, json={"from": m, "to": n, "hashes": hashes})
            if path.startswith("/v1/log/"):
                body = self.served.get(path[len("/v1/log/"):])
                return httpx.Response(404) if body is None else httpx.Response(200, content=body)
            return fallback(request)
        return handle


def forward_to(client: Any) -> Callable[[httpx.Request], httpx.Response]:
    """Send a request on to a Starlette TestClient (the real app) and hand back its answer."""
    def handle(request: httpx.Request) -> httpx.Response:
        r = client.request(request.method, request.url.path, params=request.url.params,
                           headers={k: v for k, v in request.headers.items() if k.lower() == "authorization"})
        return httpx.Response(r.status_code, content=r.content, headers={"content-type": r.headers.get(
            "content-type", "application/octet-stream")})
    return handle
