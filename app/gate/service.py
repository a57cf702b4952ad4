"""The gate's decision: the exact direct algorithm and Z3 side by side (SPEC §3), plus repairs on UNSAT.

`decide` never turns a disagreement into an answer: if Z3 gives the opposite verdict of the direct
algorithm, it raises InternalError (no certificate). A Z3 `unknown` (timeout) leaves the direct algorithm
to decide alone; an admission is then labelled `best_effort`.
"""

from __future__ import annotations

import logging
import time
import uuid
from collections.abc import Sequence
from dataclasses import dataclass

from app.errors import InternalError
from app.gate import parallel, pdc, repair, smt, witness
from app.gate.model import JobSet

log = logging.getLogger("veriros.gate")


@dataclass(frozen=True)
class GateOptions:
    timeout_ms: int = 2000
    seed: int = 0
    max_hints: int = 50
    repair_iterations: int = 5


@dataclass(frozen=True)
class Admitted:
    jobset: JobSet
    analysis: pdc.Analysis
    smt: smt.SmtOutcome
    cert_quality: str            # "exact" | "best_effort"
    check_ms: float


@dataclass(frozen=True)
class Rejected:
    jobset: JobSet
    analysis: pdc.Analysis
    core: pdc.Window
    smt: smt.SmtOutcome
    repairs: repair.RepairResult
    decided_by: str              # "z3+direct" | "direct" (Z3 timed out)
    check_ms: float


def _disagree(what: str, script: str) -> InternalError:
    error_id = uuid.uuid4().hex
    log.error("gate disagreement %s (error id %s); SMT instance follows\n%s", what, error_id, script)
    return InternalError(f"the direct algorithm and Z3 disagree ({what}); no certificate issued",
                         error_id=error_id)


def _unsat_parts(outcome: smt.SmtOutcome) -> str:
    """The parts Z3 answered `unsat` (what the log needs; the whole script can be tens of MB)."""
    raw = outcome.script.encode("utf-8")
    picked = [raw[int(str(p["offset"])):int(str(p["offset"])) + int(str(p["length"]))].decode("utf-8")
              for p in outcome.parts if p.get("answer") == "unsat"]
    return "".join(picked) or outcome.script


def decide(js: JobSet, opts: GateOptions = GateOptions()) -> Admitted | Rejected:
    """Decide EDF feasibility of `js` exactly, confirmed by Z3."""
    started = time.perf_counter()
    pending: list[tuple[witness.Plan, parallel.Pending]] = []

    def start_z3(finish: Sequence[int], pj: Sequence[int], ps: Sequence[int], pe: Sequence[int], low: int) -> None:
        # Z3 starts on the witness parts (in worker processes for a large set) while the margins are computed
        if low >= 0:
            plan = witness.plan(js, finish, pj, ps, pe, low, seed=opts.seed)
            pending.append((plan, parallel.submit(plan.parts, opts.timeout_ms)))

    analysis = pdc.analyse(js, on_schedule=start_z3)
    if analysis.feasible:
        plan, parts = pending[0]
        outcome = witness.outcome(plan, parts.results(), started)
        if outcome.answer == "unsat":
            raise _disagree("direct: feasible, z3: unsat", _unsat_parts(outcome))
        quality = "exact" if outcome.answer == "sat" else "best_effort"
        return Admitted(js, analysis, outcome, quality, (time.perf_counter() - started) * 1000)
    core = pdc.unsat_core(js, analysis)
    outcome = smt.confirm_infeasible(js, core, timeout_ms=opts.timeout_ms, seed=opts.seed)
    if outcome.answer == "sat":
        raise _disagree("direct: infeasible, z3: sat on the core's window", outcome.script)
    if outcome.answer == "unsat" and outcome.core is not None and set(outcome.core) - set(core.jobs):
        raise _disagree("z3's core names jobs outside the irreducible core", outcome.script)
    repairs = repair.repair(js, max_hints=opts.max_hints, max_iterations=opts.repair_iterations,
                            analysis=analysis, core=core)
    decided_by = "z3+direct" if outcome.answer == "unsat" else "direct"
    return Rejected(js, analysis, core, outcome, repairs, decided_by, (time.perf_counter() - started) * 1000)
