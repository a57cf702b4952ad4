"""The client commands' pure parts: applying a repair hint, the rejection text, token files."""

from __future__ import annotations

import argparse
import os
from decimal import Decimal
from pathlib import Path

import pytest

from app.commands.client import apply_hint, fixes_window, rejection_lines
from app.commands.common import CommandError, resolve_token

D = Decimal
MISSION = {"robot_id": "r", "mission_id": "m", "jobs": [
    {"id": "a", "release": D("0"), "wcet": D("3"), "deadline": D("5")},
    {"id": "b", "release": D("1.5"), "wcet": D("3.2"), "deadline": D("7")}]}


@pytest.mark.parametrize("hint,job,key,expected", [
    ({"kind": "extend_deadline", "job_id": "b", "delta": "2.4"}, 1, "deadline", D("9.4")),
    ({"kind": "reduce_wcet", "job_id": "a", "delta": "0.25"}, 0, "wcet", D("2.75")),
    ({"kind": "advance_release", "job_id": "b", "delta": "1.5"}, 1, "release", D("0")),
    ({"kind": "extend_all_deadlines", "delta": "1"}, 0, "deadline", D("6")),
    ({"kind": "scale_wcets", "jobs": ["a", "b"], "delta": "0", "factor": "0.5"}, 1, "wcet", D("1.6")),
])
def test_apply_hint_is_exact(hint: dict[str, str], job: int, key: str, expected: Decimal) -> None:
    fixed = apply_hint(MISSION, hint)
    assert fixed["jobs"][job][key] == expected
    assert MISSION["jobs"][1]["deadline"] == D("7")  # the input is not changed
    assert fixed["robot_id"] == "r" and fixed["mission_id"] == "m"


def test_apply_hint_refuses_an_unknown_job() -> None:
    with pytest.raises(CommandError, match="'zz'"):
        apply_hint(MISSION, {"kind": "extend_deadline", "job_id": "zz", "delta": "1"})


def test_rejection_lines_show_every_window_and_the_hints_that_change_it() -> None:
    w1 = {"jobs": ["a"], "t1": 0, "t2": 5, "demand": 6, "length": 5, "deficit": 1}
    w2 = {"jobs": ["a", "b"], "t1": 0, "t2": 7, "demand": 9, "length": 7, "deficit": 2}
    hints = [{"kind": "extend_deadline", "job_id": "b", "delta": 2, "resulting_min_slack": 0},
             {"kind": "reduce_wcet", "job_id": "a", "delta": 2, "resulting_min_slack": 0},
             {"kind": "extend_all_deadlines", "delta": 2, "resulting_min_slack": 0}]
    text = "\n".join(rejection_lines({"unsat_core": w2, "violations": [w1, w2], "repair_hints": hints}))
    assert "[0, 5] jobs a: demand 6 in 5, deficit 1; fixed by #2, #3" in text
    assert "[0, 7] jobs a, b: demand 9 in 7, deficit 2; fixed by #1, #2, #3" in text
    assert "#1 extend_deadline b: delta 2" in text
    assert not fixes_window(hints[0], w1)


def _args(**kw: str | None) -> argparse.Namespace:
    return argparse.Namespace(token=kw.get("token"), token_file=kw.get("token_file"))


def test_token_file_is_read_and_must_be_private(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("VERIROS_TOKEN", raising=False)
    monkeypatch.delenv("VERIROS_TOKEN_FILE", raising=False)
    f = tmp_path / "tok"
    f.write_text("\nvr_tk_1.secret\n")
    os.chmod(f, 0o600)
    assert resolve_token(_args(token_file=str(f))) == "vr_tk_1.secret"
    monkeypatch.setenv("VERIROS_TOKEN_FILE", str(f))
    assert resolve_token(_args()) == "vr_tk_1.secret"
    assert resolve_token(_args(token="vr_tk_2.x")) == "vr_tk_2.x"  # a flag beats the environment
    os.chmod(f, 0o644)
    with pytest.raises(CommandError, match="readable by others"):
        resolve_token(_args(token_file=str(f)))
    with pytest.raises(CommandError, match="not both"):
        resolve_token(_args(token="a", token_file=str(f)))
    with pytest.raises(CommandError, match="cannot read token file"):
        resolve_token(_args(token_file=str(tmp_path / "missing")))
