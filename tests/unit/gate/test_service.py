"""The gate's decision with witness parts (app/gate/service.py): exact, best_effort with a reason, 500."""

from __future__ import annotations

import dataclasses

import pytest

from app.errors import InternalError
from app.gate import parallel, service, witness
from app.gate.model import JobSet

OPTS = service.GateOptions(timeout_ms=20_000)


def many_jobs(n: int) -> JobSet:
    return JobSet.from_tuples([(f"j{i}", 3 * (i // 2), 1, 3 * (i // 2) + 4) for i in range(n)])


def test_a_large_set_is_exact_with_its_parts_in_the_provenance() -> None:
    parallel.stop()
    js = many_jobs(witness.SPLIT_MIN_JOBS + 1000)
    d = service.decide(js, OPTS)
    assert isinstance(d, service.Admitted)
    assert d.cert_quality == "exact" and d.smt.answer == "sat"
    assert len(d.smt.parts) >= 2 and d.smt.reason is not None and "parts cut" in d.smt.reason


def test_z3_unknown_on_one_part_is_best_effort_with_the_reason(monkeypatch: pytest.MonkeyPatch) -> None:
    parallel.stop()
    real = witness.check_part

    def slow_second(spec: witness.PartSpec, timeout_ms: int) -> witness.PartResult:
        res = real(spec, timeout_ms)
        return dataclasses.replace(res, answer="unknown") if spec.index == 1 else res

    monkeypatch.setattr(parallel, "check_part", slow_second)
    d = service.decide(many_jobs(witness.SPLIT_MIN_JOBS + 1000), OPTS)
    assert isinstance(d, service.Admitted) and d.cert_quality == "best_effort"
    assert d.smt.reason is not None and "did not answer part(s) 2 of" in d.smt.reason


def test_z3_unsat_on_a_part_of_a_feasible_set_is_an_internal_error(monkeypatch: pytest.MonkeyPatch) -> None:
    parallel.stop()
    real = witness.check_part

    def lying(spec: witness.PartSpec, timeout_ms: int) -> witness.PartResult:
        res = real(spec, timeout_ms)
        return dataclasses.replace(res, answer="unsat") if spec.index == 0 else res

    monkeypatch.setattr(parallel, "check_part", lying)
    with pytest.raises(InternalError, match="disagree"):
        service.decide(many_jobs(witness.SPLIT_MIN_JOBS + 1000), OPTS)


def test_the_disagreement_log_holds_only_the_parts_z3_refuted(monkeypatch: pytest.MonkeyPatch,
                                                               caplog: pytest.LogCaptureFixture) -> None:
    parallel.stop()
    real = witness.check_part

    def lying(spec: witness.PartSpec, timeout_ms: int) -> witness.PartResult:
        res = real(spec, timeout_ms)
        return dataclasses.replace(res, answer="unsat") if spec.index == 1 else res

    monkeypatch.setattr(parallel, "check_part", lying)
    with caplog.at_level("ERROR", logger="veriros.gate"), pytest.raises(InternalError):
        service.decide(many_jobs(witness.SPLIT_MIN_JOBS + 1000), OPTS)
    [record] = [r for r in caplog.records if "disagreement" in r.getMessage()]
    assert record.getMessage().count("; VeriROS CA gate instance") == 1
    assert "; part 2 of" in record.getMessage()
