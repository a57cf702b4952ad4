"""What tests share besides fixtures: the paper's cases, loaded from the repository's one copy."""

from __future__ import annotations

import json
from decimal import Decimal
from pathlib import Path
from typing import Any

PAPER_CASES_FILE = Path(__file__).resolve().parents[2] / "app" / "paper_cases.json"

CASES: dict[str, Any] = json.loads(PAPER_CASES_FILE.read_text())["cases"]


def exact_cases() -> dict[str, Any]:
    """The cases with numbers as exact Decimals (a fresh copy each call)."""
    cases: dict[str, Any] = json.loads(PAPER_CASES_FILE.read_text(), parse_float=Decimal)["cases"]
    return cases
