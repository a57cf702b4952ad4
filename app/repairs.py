"""POST /v1/repairs: hints for a job set without issuing anything (SPEC §4)."""

from __future__ import annotations

from typing import Any

from app.admission import repairs_json, validate_jobs
from app.api.schemas import RepairRequest
from app.config import Settings
from app.gate import repair


def repair_answer(req: RepairRequest, settings: Settings) -> dict[str, Any]:
    js = validate_jobs(req.jobs, settings.max_jobs)
    result = repair.repair(js, max_hints=req.max_hints or settings.max_hints,
                           max_iterations=settings.repair_iterations)
    return repairs_json(result)
