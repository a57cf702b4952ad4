"""Settings: one object, env prefix VERIROS_, with an override point for tests (SPEC §1-§9 defaults)."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="VERIROS_", extra="ignore")

    data_dir: Path = Field(default=Path("veriros-data"), description="Keys, database and logs live here.")
    db_url: str | None = Field(default=None, description="SQLAlchemy URL; default sqlite:///<data_dir>/veriros.db")
    ca_name: str = "veriros-ca"
    max_jobs: int = Field(default=100_000, ge=1)
    smt_timeout_ms: int = Field(default=2000, ge=1)
    smt_seed: int = 0
    max_hints: int = Field(default=50, ge=1)
    repair_iterations: int = Field(default=5, ge=1)
    status_ttl_s: int = Field(default=60, ge=1)
    max_body_bytes: int = Field(default=8 * 1024 * 1024, ge=1024)
    worker_poll_s: float = Field(default=0.02, gt=0)
    log_origin: str | None = Field(default=None, description="Checkpoint origin and log key name (SPEC §13).")
    checkpoint_interval_ms: int = Field(default=500, ge=1, description="Least time between two checkpoints.")
    witnesses: str = Field(default="", description="Witnesses as 'URL VKEY' pairs separated by ';'.")

    @property
    def database_url(self) -> str:
        return self.db_url or f"sqlite:///{(self.data_dir / 'veriros.db').resolve()}"


@lru_cache
def get_settings() -> Settings:
    return Settings()
