"""Settings: one object, env prefix VERIROS_, with an override point for tests (SPEC §1-§9 defaults).

`load_settings()` is what commands call: it refuses unknown `VERIROS_*` names and invalid values with one
line naming the variable (SPEC §14), instead of a pydantic traceback or a silently ignored typo.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from functools import lru_cache
from pathlib import Path
from typing import Any

from pydantic import Field, ValidationError
from pydantic_settings import BaseSettings, SettingsConfigDict

ENV_PREFIX = "VERIROS_"

# Variables read by the clients, the bridge and the test/benchmark harnesses, not by the server's Settings.
CLIENT_ENV = frozenset({"VERIROS_TOKEN", "VERIROS_TOKEN_FILE", "VERIROS_SERVER", "VERIROS_CACERT",
                        "VERIROS_SPOOL_DIR"})
HARNESS_PREFIXES = ("VERIROS_SOAK", "VERIROS_FUZZ_", "VERIROS_BENCH", "VERIROS_TEST_", "VERIROS_BRIDGE_", "VERIROS_ROS_",
                    "VERIROS_CHROMIUM")


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix=ENV_PREFIX, extra="ignore")

    data_dir: Path = Field(default=Path("veriros-data"), description="Keys, database and logs live here.")
    db_url: str | None = Field(default=None, description="SQLAlchemy URL; default sqlite:///<data_dir>/veriros.db")
    ca_name: str = "veriros-ca"
    max_jobs: int = Field(default=100_000, ge=1)
    smt_timeout_ms: int = Field(default=2000, ge=1)
    smt_seed: int = 0
    gate_workers: int = Field(default=2, ge=0, le=64,
                              description="Processes that check large witnesses with Z3 (0: in the API process).")
    max_hints: int = Field(default=50, ge=1)
    repair_iterations: int = Field(default=5, ge=1)
    status_ttl_s: int = Field(default=60, ge=1)
    max_body_bytes: int = Field(default=8 * 1024 * 1024, ge=1024)
    worker_poll_s: float = Field(default=0.02, gt=0)
    access_log: bool = Field(default=True, description="one JSON line per request on the veriros.access logger")
    ready_max_lag_entries: int = Field(default=10_000, ge=0,
                                       description="/readyz fails when the worker is further behind than this")
    ready_max_lag_s: float = Field(default=60.0, ge=0,
                                   description="/readyz fails when the oldest unapplied entry is older than this")
    log_origin: str | None = Field(default=None, description="Checkpoint origin and log key name (SPEC §13).")
    checkpoint_interval_ms: int = Field(default=500, ge=1, description="Least time between two checkpoints.")
    witnesses: str = Field(default="", description="Witnesses as 'URL VKEY' pairs separated by ';'.")

    @property
    def database_url(self) -> str:
        return self.db_url or f"sqlite:///{(self.data_dir / 'veriros.db').resolve()}"


class SettingsError(Exception):
    """A setting is unknown or invalid; the message is one line naming the variable."""


def unknown_env_names(environ: Mapping[str, str] | None = None) -> list[str]:
    """`VERIROS_*` variables that no setting, client or harness reads (most likely typos)."""
    env = os.environ if environ is None else environ
    known = {ENV_PREFIX + name.upper() for name in Settings.model_fields}
    return sorted(n for n in env if n.upper().startswith(ENV_PREFIX) and n.upper() not in known
                  and n.upper() not in CLIENT_ENV and not n.upper().startswith(HARNESS_PREFIXES))


def _close(name: str) -> str:
    import difflib

    fields = [ENV_PREFIX + f.upper() for f in Settings.model_fields]
    match = difflib.get_close_matches(name.upper(), fields, n=1)
    return f" (did you mean {match[0]}?)" if match else ""


def load_settings(*, check_unknown: bool = True, **overrides: Any) -> Settings:
    """Settings from the environment plus `overrides`; SettingsError (one line) on a bad name or value."""
    if check_unknown:
        unknown = unknown_env_names()
        if unknown:
            raise SettingsError(f"unknown setting {unknown[0]}{_close(unknown[0])}; "
                                f"known: {', '.join(ENV_PREFIX + f.upper() for f in Settings.model_fields)}")
    try:
        return Settings(**overrides)
    except ValidationError as exc:
        err = exc.errors()[0]
        field = str(err["loc"][0]) if err.get("loc") else "?"
        name = ENV_PREFIX + field.upper()
        value = os.environ.get(name)
        shown = f"={value!r}" if value is not None and field not in overrides else ""
        raise SettingsError(f"invalid setting {name}{shown}: {err.get('msg', 'invalid value')}") from None


@lru_cache
def get_settings() -> Settings:
    return load_settings()
