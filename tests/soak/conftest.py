"""The soak runs are not part of `make test`: they are collected only with VERIROS_SOAK=1 (`make soak` sets it).

Durations and sizes come from the environment so CI can run them shorter:
VERIROS_SOAK_SECONDS (load test, default 60), VERIROS_SOAK_ROBOTS (50), VERIROS_SOAK_KILLS (3 per fault run),
VERIROS_SOAK_REPORT (a JSON file to write the figures to; default: printed only).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import pytest

collect_ignore_glob = [] if os.environ.get("VERIROS_SOAK") == "1" else ["test_*.py"]


def env_int(name: str, default: int) -> int:
    return int(os.environ.get(name, str(default)))


def env_float(name: str, default: float) -> float:
    return float(os.environ.get(name, str(default)))


@pytest.fixture(scope="session")
def soak_report() -> Any:
    """Collects figures from every soak test; printed (and written to VERIROS_SOAK_REPORT) at the end."""
    figures: dict[str, Any] = {}
    yield figures
    text = json.dumps(figures, indent=2, sort_keys=True)
    print("\n===== soak figures =====\n" + text)
    target = os.environ.get("VERIROS_SOAK_REPORT")
    if target:
        Path(target).write_text(text + "\n")
