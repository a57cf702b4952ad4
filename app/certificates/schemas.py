"""Request models of the certificate lifecycle (SPEC §1, §3, §5, §8): what admit, repair and recertify accept.

Numbers are exact Decimals: bodies are parsed with Decimal floats (app/jsonio.py) and checked by app/numbers.py.
The HTTP layer documents these in OpenAPI; the lifecycle validates with them.
"""

from __future__ import annotations

from decimal import Decimal
from typing import Annotated, Any, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, WithJsonSchema, field_validator

from app import robot_ids
from app.jsonio import MAX_DEPTH, depth_ok
from app.numbers import NumberError, to_decimal
from app.policy.rules import MAX_VALIDITY_S

_INT_LIMIT = 10**12


def _plainly_valid(v: Decimal) -> bool:
    """True when `v`'s own text shows it within every SPEC §1 limit (plain notation, below 10^12, at most 18
    significant digits and 40 decimal places): the common case, decided without normalizing. False means
    "not shown here", and the full check decides (and names the failure)."""
    text = str(v)
    whole, _, frac = (text[1:] if text[:1] == "-" else text).partition(".")
    if not whole.isdigit() or (frac and not frac.isdigit()):
        return False                      # exponent, NaN, Infinity
    frac = frac.rstrip("0")
    # below 10^12 iff the integer part has at most 12 digits; normalizing strips trailing zeros (of the
    # fraction, or of the integer part when there is no fraction left) and leading zeros
    return (len(whole.lstrip("0")) <= 12 and len(frac) <= 40
            and len((whole + frac).strip("0")) <= 18)


def _exact(v: Any) -> Decimal:
    # 300 000 numbers in a 100 000-job mission: the usual shapes skip the general check's normalizations
    if type(v) is int and -_INT_LIMIT < v < _INT_LIMIT:
        return Decimal(v)
    if type(v) is Decimal and _plainly_valid(v):
        return v
    if isinstance(v, str):
        raise ValueError("must be a JSON number, not a string")
    try:
        return to_decimal(v)
    except NumberError as exc:
        raise ValueError(str(exc)) from None


Num = Annotated[Decimal, BeforeValidator(_exact), WithJsonSchema({"type": "number"})]
Hex64 = Annotated[str, Field(pattern=r"^[0-9a-f]{64}$")]


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class JobIn(Strict):
    id: str = Field(min_length=1, max_length=128)
    release: Num
    wcet: Num
    deadline: Num


class TimingPropertyIn(Strict):
    id: str = Field(min_length=1, max_length=128)
    kind: Literal["deadlines", "stl"] = "deadlines"
    jobs: list[str] | None = Field(default=None, description="deadlines: the legs it covers (default: all jobs)")
    stl: str | None = Field(default=None, max_length=4096, description="stl: formula in RTAMT syntax")
    signals: dict[str, str] | None = Field(default=None, description="stl: signal name -> 'topic:field.path'")
    min_slack: Num | None = Field(default=None, description="stl: the declared robustness margin")
    alpha: Num | None = None


class ProbabilisticPropertyIn(Strict):
    id: str = Field(min_length=1, max_length=128)
    bound: Num
    gamma: Num | None = None
    min_trials: int | None = Field(default=None, ge=1)


class PropertiesIn(Strict):
    timing: list[TimingPropertyIn] = Field(default_factory=list)
    probabilistic: list[ProbabilisticPropertyIn] = Field(default_factory=list)


class BindingsIn(Strict):
    config_sha256: Hex64 | None = None
    event_map: dict[str, str] = Field(default_factory=dict)


class PolicyIn(Strict):
    alpha: Num | None = None
    k: int | None = Field(default=None, ge=1, le=1_000_000)
    delta_rev_s: Num | None = None
    gamma: Num | None = None
    prob_test: Literal["significant", "conservative"] | None = None
    min_trials: int | None = Field(default=None, ge=1)
    stale_after_s: Num | None = None


class AdmissionRequest(Strict):
    mission_id: str | None = Field(default=None, max_length=256)
    robot_id: str = Field(min_length=1, max_length=128)
    jobs: list[JobIn] = Field(min_length=1)
    properties: PropertiesIn | None = None
    bindings: BindingsIn = Field(default_factory=BindingsIn)
    pta: dict[str, Any] | None = None
    wcet_method: Literal["measured", "static", "hybrid"] = "measured"
    policy: PolicyIn = Field(default_factory=PolicyIn)
    validity_s: int = Field(default=86400, ge=1, le=MAX_VALIDITY_S)

    _robot_id_readable = field_validator("robot_id")(robot_ids.pydantic_check)

    @field_validator("pta")
    @classmethod
    def _pta_depth(cls, pta: dict[str, Any] | None) -> dict[str, Any] | None:
        if pta is not None and not depth_ok(pta):
            raise ValueError(f"nests deeper than {MAX_DEPTH} levels")
        return pta

    @field_validator("jobs")
    @classmethod
    def _unique_ids(cls, jobs: list[JobIn]) -> list[JobIn]:
        seen: set[str] = set()
        for j in jobs:
            if j.id in seen:
                raise ValueError(f"duplicate job id {j.id!r}")
            seen.add(j.id)
        return jobs


class RepairRequest(Strict):
    jobs: list[JobIn] = Field(min_length=1)
    max_hints: int | None = Field(default=None, ge=1, le=1000)
    # An admission request is accepted as is, so a rejected mission file can be sent unchanged; repairs
    # look only at the jobs. Other names are still refused (a typo must not pass silently).
    mission_id: Any = Field(default=None, description="admission field; ignored")
    robot_id: Any = Field(default=None, description="admission field; ignored")
    properties: Any = Field(default=None, description="admission field; ignored")
    bindings: Any = Field(default=None, description="admission field; ignored")
    pta: Any = Field(default=None, description="admission field; ignored")
    wcet_method: Any = Field(default=None, description="admission field; ignored")
    policy: Any = Field(default=None, description="admission field; ignored")
    validity_s: Any = Field(default=None, description="admission field; ignored")


class RecertifyRequest(Strict):
    jobs: list[JobIn] | None = Field(default=None, description="new job set (default: the old certificate's)")
    mission_id: str | None = None
    properties: PropertiesIn | None = None
    bindings: BindingsIn | None = None
    pta: dict[str, Any] | Literal["derived"] | None = Field(
        default=None, description='a PTA document, or "derived"; required when the old PTA was supplied')
    wcet_method: Literal["measured", "static", "hybrid"] | None = None
    policy: PolicyIn | None = None
    validity_s: int | None = Field(default=None, ge=1, le=MAX_VALIDITY_S)
