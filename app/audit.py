"""The audit log: one JSON line per token event in <data_dir>/audit.jsonl, appended by the CLI and the server.

Token events are not ledger entries (the ledger is about certificates and evidence); they are kept here so
`token create` run beside a live server and `POST /v1/tokens` land in the same file. Never a secret.
"""

from __future__ import annotations

import json
import logging
import os
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from app.errors import StorageUnavailable

AUDIT_FILE = "audit.jsonl"
log = logging.getLogger("veriros.audit")


def record(data_dir: Path, event: str, **fields: Any) -> dict[str, Any]:
    """Append one event (time, event, fields) to the data directory's audit log and the `veriros.audit` logger."""
    line = {"time": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%fZ"), "event": event, **fields}
    text = json.dumps(line, separators=(",", ":"), sort_keys=True)
    path = data_dir / AUDIT_FILE
    # O_APPEND writes of one short line are atomic, so the CLI and the server may append concurrently.
    try:
        fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o600)
        try:
            os.write(fd, (text + "\n").encode("utf-8"))
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError as exc:
        # e.g. the file was created by another user (run the CLI as the service's user); say so, no 500.
        raise StorageUnavailable(f"cannot write the audit log {AUDIT_FILE}: {exc.strerror}") from None
    log.info(text)
    return line


def read(data_dir: Path) -> list[dict[str, Any]]:
    """Every event in the audit log, oldest first (empty when there is none yet)."""
    path = data_dir / AUDIT_FILE
    if not path.exists():
        return []
    return [json.loads(ln) for ln in path.read_text(encoding="utf-8").splitlines() if ln.strip()]
