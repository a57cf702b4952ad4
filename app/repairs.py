"""Repairs without issuance (SPEC §4): verified hints for a job set."""

from __future__ import annotations

from app.certificates.payload import validate_jobs
from app.certificates.schemas import RepairRequest
from app.config import Settings
from app.gate import repair
from app.gate.repair import RepairResult


def repair_hints(req: RepairRequest, settings: Settings) -> RepairResult:
    """Validate the job set and compute its repairs (nothing is stored)."""
    js = validate_jobs(req.jobs, settings.max_jobs)
    return repair.repair(js, max_hints=req.max_hints or settings.max_hints, max_iterations=settings.repair_iterations)
