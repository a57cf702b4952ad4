"""Helpers shared by the security and soak tests: JSON posts, a case-A certificate, evidence tuples, DB snapshots."""

from __future__ import annotations

import sqlite3
from decimal import Decimal
from pathlib import Path
from typing import Any, Protocol

from app import jsonio

# Tables whose rows are the CA's durable state; a refused request must leave every one of them unchanged.
STATE_TABLES = ("api_tokens", "certificates", "idempotency_records", "ledger_entries", "evidence_index",
                "certificate_status")


class HTTP(Protocol):
    """What the helpers need of a client: Starlette's TestClient and httpx.Client both fit."""

    def post(self, url: str, **kwargs: Any) -> Any: ...

    def get(self, url: str, **kwargs: Any) -> Any: ...


def post_json(c: HTTP, path: str, body: Any, headers: dict[str, str] | None = None) -> Any:
    """POST `body` as exact-decimal JSON (Decimals stay decimals on the wire)."""
    return c.post(path, content=jsonio.dumps(body).encode("utf-8"),
                  headers={**(headers or {}), "Content-Type": "application/json"})


def admit(c: HTTP, headers: dict[str, str], request: dict[str, Any]) -> dict[str, Any]:
    """Admit a mission that must be admitted; return the certificate `{"id", "jws", "payload"}`."""
    r = post_json(c, "/v1/admissions", request, headers)
    assert r.status_code == 201, r.text
    cert: dict[str, Any] = jsonio.loads(r.content)["certificate"]
    return cert


def leg_tuple(cert: dict[str, Any], seq: int, job_id: str = "leg-1", robustness: str = "2.5",
              property_id: str = "leg_deadlines", **extra: Any) -> dict[str, Any]:
    """One `deadlines` evidence tuple bound to the certificate's PTA and config hashes."""
    return {"seq": seq, "t": Decimal(seq) + Decimal("0.5"), "property_id": property_id, "job_id": job_id,
            "robustness": Decimal(robustness), "pta_hash": cert["payload"]["pta"]["hash"],
            "config_sha256": cert["payload"]["bindings"].get("config_sha256"), **extra}


def error_shape_ok(resp: Any) -> bool:
    """Whether a 4xx/5xx answer is JSON `{"error": {"code": str, "message": str, ...}}` (SPEC §8)."""
    try:
        body = resp.json()
    except ValueError:
        return False
    err = body.get("error") if isinstance(body, dict) else None
    return (isinstance(err, dict) and isinstance(err.get("code"), str) and bool(err["code"])
            and isinstance(err.get("message"), str) and bool(err["message"]))


def db_path(data_dir: Path) -> Path:
    return Path(data_dir) / "veriros.db"


def snapshot(data_dir: Path) -> dict[str, Any]:
    """Row counts of the state tables and the ledger head, read with a separate read-only connection."""
    con = sqlite3.connect(f"file:{db_path(data_dir)}?mode=ro", uri=True, timeout=30)
    try:
        out: dict[str, Any] = {t: con.execute(f"SELECT count(*) FROM {t}").fetchone()[0] for t in STATE_TABLES}
        head = con.execute("SELECT seq, hash FROM ledger_entries ORDER BY seq DESC LIMIT 1").fetchone()
        out["ledger_head"] = tuple(head) if head else (0, "0" * 64)
        return out
    finally:
        con.close()
