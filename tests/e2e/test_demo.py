"""`veriros demo` reproduces the paper's Table 1 through a real service (SPEC §11)."""

from __future__ import annotations

import subprocess

import pytest

from tests.e2e.conftest import VERIROS


@pytest.mark.slow
def test_demo_prints_table_1_and_succeeds() -> None:
    out = subprocess.run([VERIROS, "demo"], capture_output=True, text=True, timeout=180)
    assert out.returncode == 0, out.stdout + out.stderr
    lines = {line.split()[0]: line for line in out.stdout.splitlines() if line[:2] in ("A ", "B ", "C ")}
    assert "PASS" in lines["A"] and "min_slack = 2.4 s" in lines["A"] and "valid" in lines["A"]
    assert "UNSAT" in lines["B"] and "demand 12.4 s in 10 s; deficit 2.4 s" in lines["B"]
    assert "REVOKE" in lines["C"] and "0.08" in lines["C"] and "revoked (probabilistic) at tuple 7" in lines["C"]
    assert "NOT AS EXPECTED" not in out.stdout
