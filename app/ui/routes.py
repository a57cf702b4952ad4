"""The dashboard at /ui/ (SPEC §15): server-rendered pages over the same services and roles as the API.

Handlers parse the request, call one function of app/ui/queries.py and render a template. Domain errors are
rendered as an HTML page (or the form again, with the message next to the field) with the API's status
code; nothing here answers JSON except the small status feed the live badges poll.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Coroutine
from datetime import datetime, timezone
from decimal import Decimal
from pathlib import Path
from typing import Any
from urllib.parse import quote, urlencode

from fastapi import APIRouter, FastAPI, Request
from fastapi.routing import APIRoute
from jinja2 import Environment, FileSystemLoader, select_autoescape
from markupsafe import Markup
from sqlalchemy.exc import OperationalError
from sqlmodel import Session
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import UploadFile
from starlette.responses import HTMLResponse, PlainTextResponse, RedirectResponse, Response

from app import errors
from app.api.errors import STATUS
from app.api.responses import JSONResponse
from app.auth import Principal, authenticate
from app.config import Settings
from app.ui import auth as ui_auth
from app.ui import charts, queries

HERE = Path(__file__).resolve().parent
STATIC = {"app.css": "text/css; charset=utf-8", "app.js": "text/javascript; charset=utf-8"}
PER_PAGE_DEFAULT = 50
PER_PAGE_MAX = 200
GANTT_LANES = 200
MAX_MISSION_BYTES = 4 * 1024 * 1024
ROLE_NAMES = {"admin": "admin", "fleet": "fleet manager", "auditor": "auditor"}

env = Environment(loader=FileSystemLoader(HERE / "templates"), autoescape=select_autoescape(["html"]),
                  trim_blocks=True, lstrip_blocks=True)
env.filters["dec"] = charts.dec_text
env.filters["utc"] = lambda ts: datetime.fromtimestamp(int(ts), timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
env.globals["quote"] = quote

# Pages are same-origin only: no inline script, no frames, nothing from another host (SPEC §15: no CDN).
CSP = ("default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data:; object-src 'none'; "
       "base-uri 'none'; frame-ancestors 'none'; form-action 'self'")
SECURITY_HEADERS = {"Content-Security-Policy": CSP, "X-Content-Type-Options": "nosniff",
                    "Referrer-Policy": "same-origin", "Cache-Control": "no-store", "X-Frame-Options": "DENY"}


class SignInRequired(Exception):
    """The page needs a session; the handler answers a redirect to the sign-in page."""


def _status_of(exc: errors.VerirosError) -> int:
    for cls in type(exc).__mro__:
        if cls in STATUS:
            return STATUS[cls]
    return 400


class UIRoute(APIRoute):
    """Renders domain errors as HTML pages instead of the API's JSON errors."""

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()

        async def route(request: Request) -> Response:
            try:
                return await handler(request)
            except SignInRequired:
                nxt = request.url.path + (f"?{request.url.query}" if request.url.query else "")
                return RedirectResponse("/ui/signin?" + urlencode({"next": nxt}), status_code=303)
            except errors.VerirosError as exc:
                return error_page(request, exc, _status_of(exc))
            except OperationalError as exc:
                return error_page(request, errors.StorageUnavailable(f"storage unavailable: {exc.orig}"), 503)

        return route


router = APIRouter(prefix="/ui", route_class=UIRoute, include_in_schema=False)


# ------------------------------------------------------------------------------------------------ helpers


def _settings(request: Request) -> Settings:
    s: Settings = request.app.state.settings
    return s


def _now(request: Request) -> datetime:
    """The app's clock (tests move it instead of sleeping), as the API's status answers read it."""
    now: datetime = request.app.state.lifecycle.clock.now()
    return now


def _session_token(request: Request) -> str | None:
    return request.cookies.get(ui_auth.SESSION_COOKIE)


def _principal(request: Request) -> Principal | None:
    token = _session_token(request)
    if not token:
        return None
    with Session(request.app.state.read_engine) as s:
        try:
            return authenticate(s, token)
        except errors.Unauthenticated:
            return None


def signed_in(request: Request, *roles: str) -> Principal:
    """The session's principal; redirects to sign-in without one, 403 when the role may not see this."""
    p = _principal(request)
    if p is None:
        raise SignInRequired()
    if not p.has(*(roles or ("fleet", "auditor"))):
        raise errors.Forbidden(f"role '{p.role}' may not do this (needs {' or '.join(roles)})")
    return p


def render(request: Request, name: str, status_code: int = 200, **ctx: Any) -> HTMLResponse:
    principal = ctx.pop("principal", None)
    token = _session_token(request)
    html = env.get_template(name).render(
        request=request, principal=principal, role_name=ROLE_NAMES.get(getattr(principal, "role", ""), ""),
        csrf=ui_auth.csrf_for(token) if token and principal else "",
        can_act=bool(principal and principal.has("fleet")), **ctx)
    return HTMLResponse(html, status_code=status_code, headers=SECURITY_HEADERS)


def error_page(request: Request, exc: errors.VerirosError, status: int) -> HTMLResponse:
    return render(request, "error.html", status_code=status, principal=_principal(request), status=status,
                  code=exc.code, message=exc.message, field=exc.field)


async def _form(request: Request) -> dict[str, Any]:
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype not in ("application/x-www-form-urlencoded", "multipart/form-data"):
        raise errors.InvalidInput("expected a form post (application/x-www-form-urlencoded or multipart/form-data)",
                                  field="body")
    try:
        form = await request.form(max_files=1, max_fields=20, max_part_size=MAX_MISSION_BYTES)
    except Exception as exc:  # noqa: BLE001 - any malformed form is the client's error, named as such
        raise errors.InvalidInput(f"the form could not be read: {exc}", field="body") from None
    out: dict[str, Any] = {}
    try:
        for k, v in form.multi_items():
            if isinstance(v, UploadFile):
                data = await v.read(MAX_MISSION_BYTES + 1)
                if len(data) > MAX_MISSION_BYTES:
                    raise errors.InvalidInput(f"file is larger than {MAX_MISSION_BYTES} bytes", field=k)
                if data:
                    try:
                        out[k] = data.decode("utf-8")
                    except UnicodeDecodeError:
                        raise errors.InvalidInput("the uploaded file is not UTF-8 text", field=k) from None
            else:
                out[k] = v
    finally:
        await form.close()  # uploads are spooled to temporary files
    return out


async def _checked_form(request: Request, principal: Principal) -> dict[str, Any]:
    """A state-changing form: same origin and the session's CSRF value, else 403 (nothing is changed)."""
    form = await _form(request)
    token = _session_token(request) or ""
    if not ui_auth.same_origin(request) or not ui_auth.csrf_ok(token, form.get("csrf")):
        raise errors.Forbidden("the form's CSRF token is missing or wrong; reload the page and try again")
    return form


def _int_param(request: Request, name: str, default: int, lo: int, hi: int) -> int:
    raw = request.query_params.get(name)
    if raw is None or raw == "":
        return default
    if not raw.isdigit() or not lo <= int(raw) <= hi:
        raise errors.InvalidInput(f"{name} must be an integer from {lo} to {hi} (got {raw[:40]!r})", field=name)
    return int(raw)


def _text_param(request: Request, name: str, max_len: int) -> str | None:
    raw = request.query_params.get(name)
    if raw is None or raw.strip() == "":
        return None
    if len(raw) > max_len:
        raise errors.InvalidInput(f"{name} must be at most {max_len} characters", field=name)
    return raw.strip()


def _known_params(request: Request, *names: str) -> None:
    unknown = sorted(set(request.query_params) - set(names))
    if unknown:
        raise errors.InvalidInput(f"{unknown[0]}: unknown query parameter", field=unknown[0])


def _read(request: Request, fn: Callable[..., Any], *args: Any, **kw: Any) -> Any:
    with Session(request.app.state.read_engine, expire_on_commit=False) as s:
        return fn(s, *args, **kw)


# ------------------------------------------------------------------------------------------------ static, sign-in


@router.get("/static/{name}")
def static(name: str) -> Response:
    """The dashboard's own CSS and script (vendored: nothing is fetched from another host)."""
    if name not in STATIC:
        raise errors.NotFound(f"no static file {name}", field="name")
    return Response((HERE / "static" / name).read_bytes(), media_type=STATIC[name],
                    headers={"Cache-Control": "public, max-age=300", "X-Content-Type-Options": "nosniff"})


@router.get("/")
def home(request: Request) -> Response:
    if _principal(request) is None:
        return RedirectResponse("/ui/signin", status_code=303)
    return RedirectResponse("/ui/certificates", status_code=303)


def _safe_next(nxt: str | None) -> str:
    """Only a path of this dashboard (no scheme, no host: no open redirect)."""
    if nxt and nxt.startswith("/ui/") and not nxt.startswith("//") and "\\" not in nxt and "\n" not in nxt:
        return nxt
    return "/ui/certificates"


def _signin_page(request: Request, status: int = 200, error: str | None = None, nxt: str | None = None) -> Response:
    nonce = ui_auth.new_nonce()
    page = render(request, "signin.html", status_code=status, error=error, next=_safe_next(nxt), nonce=nonce)
    ui_auth.set_signin_nonce(page, request, nonce)
    return page


@router.get("/signin")
def signin_form(request: Request) -> Response:
    _known_params(request, "next")
    return _signin_page(request, nxt=request.query_params.get("next"))


@router.post("/signin")
async def signin(request: Request) -> Response:
    """Check the token like the API does; robot tokens are refused (the dashboard is for fleet and auditors)."""
    form = await _form(request)
    nxt = form.get("next")
    if not ui_auth.same_origin(request) or not ui_auth.signin_nonce_ok(request, form.get("nonce")):
        return _signin_page(request, 403, "The sign-in form expired or came from another site; try again.", nxt)
    token = str(form.get("token") or "").strip()
    if not token:
        return _signin_page(request, 422, "token: paste your API token (veriros token create).", nxt)
    with Session(request.app.state.read_engine) as s:
        try:
            p = authenticate(s, token)
        except errors.Unauthenticated:
            return _signin_page(request, 401, "token: unknown or revoked token.", nxt)
    if not p.has("fleet", "auditor"):
        return _signin_page(request, 403, f"token: a {p.role} token cannot sign in to the dashboard; use a fleet, "
                                          "auditor or admin token.", nxt)
    resp = RedirectResponse(_safe_next(nxt), status_code=303)
    ui_auth.set_session(resp, request, token)
    resp.delete_cookie(ui_auth.SIGNIN_COOKIE, path=ui_auth.COOKIE_PATH)
    return resp


@router.post("/signout")
async def signout(request: Request) -> Response:
    p = _principal(request)
    if p is not None:
        await _checked_form(request, p)
    resp = RedirectResponse("/ui/signin", status_code=303)
    ui_auth.clear_session(resp, request)
    return resp


# ------------------------------------------------------------------------------------------------ certificates


@router.get("/certificates")
def certificates(request: Request) -> Response:
    """The certificates table: filters (robot, mission, status), pages, live status badges."""
    p = signed_in(request)
    _known_params(request, "robot", "mission", "status", "page", "per_page")
    robot = _text_param(request, "robot", 128)
    mission = _text_param(request, "mission", 256)
    status = _text_param(request, "status", 16)
    if status is not None and status not in queries.STATUSES:
        raise errors.InvalidInput(f"status must be one of {', '.join(queries.STATUSES)}", field="status")
    per_page = _int_param(request, "per_page", PER_PAGE_DEFAULT, 1, PER_PAGE_MAX)
    page = _int_param(request, "page", 1, 1, 10**9)
    with Session(request.app.state.read_engine) as s:
        result = queries.certificate_page(s.connection(), robot_id=robot, mission_id=mission, status=status,
                                          page=page, per_page=per_page, now=_now(request))
    filters = {k: v for k, v in (("robot", robot), ("mission", mission), ("status", status)) if v}
    if per_page != PER_PAGE_DEFAULT:
        filters["per_page"] = str(per_page)

    def page_url(n: int) -> str:
        return "/ui/certificates?" + urlencode({**filters, "page": n})

    return render(request, "certificates.html", principal=p, page=result, robot=robot or "",
                  mission=mission or "", status=status or "", statuses=queries.STATUSES, page_url=page_url,
                  done=request.query_params.get("done"))


@router.get("/api/statuses")
def status_feed(request: Request) -> Response:
    """Current statuses of the certificates a page shows (the live badges poll this; at most 500 ids)."""
    p = _principal(request)
    if p is None:
        return JSONResponse({"error": {"code": "unauthenticated", "message": "sign in first"}}, status_code=401)
    if not p.has("fleet", "auditor"):
        return JSONResponse({"error": {"code": "forbidden", "message": f"role '{p.role}' may not do this"}},
                            status_code=403)
    ids = [i for i in request.query_params.get("ids", "").split(",") if i][:500]
    with Session(request.app.state.read_engine) as s:
        return JSONResponse({"statuses": queries.statuses(s.connection(), ids, now=_now(request))},
                            headers={"Cache-Control": "no-store"})


@router.get("/certificates/{cert_id}")
def certificate(cert_id: str, request: Request) -> Response:
    """One certificate: Gantt, demand, robustness, Wilson, history, SMT-LIB2, revoke and recertify."""
    p = signed_in(request)
    _known_params(request, "lanes", "done")
    view: queries.CertificateView = _read(request, queries.certificate_view, cert_id, now=_now(request))
    n_jobs = len(view.jobs)
    first = _int_param(request, "lanes", 0, 0, max(0, n_jobs - 1))
    lanes = view.jobs[first:first + GANTT_LANES]
    bands = []
    if view.tightest is not None:
        t = view.tightest
        bands.append(charts.Band(t.t1, t.t2, "tightest", f"tightest window [{charts.dec_text(t.t1)}, "
                                                         f"{charts.dec_text(t.t2)}]: slack {charts.dec_text(t.slack)} s"))
    in_view = {j.id for j in lanes}
    scale = charts.gantt_scale(lanes)
    # On a page of lanes, the tightest window is drawn where it overlaps the page's time range.
    shown = [charts.Band(max(b.t1, scale.t_min), min(b.t2, scale.t_max), b.kind, b.label) for b in bands
             if b.t1 < scale.t_max and b.t2 > scale.t_min]
    gantt = charts.gantt_svg(lanes, (x for x in view.pieces if x.job in in_view), bands=shown, scale=scale,
                             title=f"EDF schedule of {cert_id}")
    curve = charts.demand_curve(view.jobs, view.tightest.t1) if view.tightest else []
    demand = charts.demand_svg(view.windows, highlight=[view.tightest] if view.tightest else [],
                               curve=charts.thin_staircase(curve, queries.STAIRCASE_STEPS_MAX))
    mission_end = max([j.deadline for j in view.jobs] + [pt.t for ts in view.timing for pt in ts.points]
                      + [Decimal(1)])
    robustness = [(ts, Markup(charts.robustness_svg(ts.points, ts.threshold, t_range=(Decimal(0), mission_end),
                                                    title=f"robustness of {ts.id}", total=ts.total)))
                  for ts in view.timing]
    wilson = [(ps, Markup(charts.wilson_svg(ps.steps, ps.bound, title=f"failure rate of {ps.id}")))
              for ps in view.probabilistic]
    pages = [(i, f"/ui/certificates/{quote(cert_id)}?lanes={i}") for i in range(0, n_jobs, GANTT_LANES)]
    sched_jobs = view.payload["properties"]["schedulability"]["jobs"][first:first + GANTT_LANES]
    job_rows = [(j["id"], *(charts.dec_text(j[k]) if k in j else "" for k in
                            ("release", "wcet", "deadline", "finish", "slack", "wcet_margin"))) for j in sched_jobs]
    return render(request, "certificate.html", principal=p, v=view, rows_max=queries.CRITICAL_WINDOWS_MAX_JOBS,
                  job_rows=job_rows, n_rows=len({j.release for j in view.jobs}), gantt=Markup(gantt), demand=Markup(demand),
                  robustness=robustness, wilson=wilson, lane_first=first, lane_pages=pages, lanes=GANTT_LANES,
                  done=request.query_params.get("done"), proofs=_has_log(request))


@router.get("/certificates/{cert_id}/smt")
def certificate_smt(cert_id: str, request: Request) -> Response:
    """The full SMT-LIB2 instance as text (the page shows its first lines)."""
    signed_in(request)
    text: str = _read(request, queries.smt_script, cert_id)
    return PlainTextResponse(text, media_type="text/plain; charset=utf-8",
                             headers={"Content-Disposition": f'inline; filename="{cert_id}.smt2"',
                                      "X-Content-Type-Options": "nosniff"})


@router.post("/certificates/{cert_id}/revoke")
async def revoke(cert_id: str, request: Request) -> Response:
    """The revoke button (fleet): reason `manual`, the comment recorded in the ledger entry."""
    p = signed_in(request, "fleet")
    form = await _checked_form(request, p)
    if form.get("confirm") != "yes":
        raise errors.InvalidInput("confirm: tick 'revocation is final' to revoke", field="confirm")
    comment = str(form.get("comment") or "").strip() or None
    if comment is not None and len(comment) > 1000:
        raise errors.InvalidInput("comment must be at most 1000 characters", field="comment")
    await run_in_threadpool(queries.revoke, request.app.state.lifecycle, cert_id, comment)
    return RedirectResponse(f"/ui/certificates/{quote(cert_id)}?done=revoked", status_code=303)


@router.post("/certificates/{cert_id}/recertify")
async def recertify(cert_id: str, request: Request) -> Response:
    """The recertify button (fleet): the same job set through the gate; the new certificate supersedes this one."""
    p = signed_in(request, "fleet")
    await _checked_form(request, p)
    outcome = await run_in_threadpool(queries.recertify, request.app.state.lifecycle, cert_id)
    if outcome.certificate_id is not None:
        return RedirectResponse(f"/ui/certificates/{quote(outcome.certificate_id)}?done=recertified",
                                status_code=303)
    return render(request, "error.html", status_code=409, principal=p, status=409, code="rejected",
                  message="the gate rejected the job set on recertification; open the repair page with this mission",
                  field="jobs")


# ------------------------------------------------------------------------------------------------ repair


def _repair_page(request: Request, p: Principal, text: str, status: int = 200, error: errors.VerirosError | None = None,
                 check: queries.MissionCheck | None = None, applied: str | None = None) -> Response:
    gantt = demand = None
    if check is not None:
        bands = [charts.Band(w.t1, w.t2, "violated", f"violated window [{charts.dec_text(w.t1)}, "
                                                     f"{charts.dec_text(w.t2)}]: demand {charts.dec_text(w.demand)} "
                                                     f"s in {charts.dec_text(w.length)} s")
                 for w in check.violations[:20]]
        if check.feasible and check.tightest is not None:
            tight = check.tightest
            bands = [charts.Band(tight.t1, tight.t2, "tightest", "tightest window")]
        lanes = check.jobs[:GANTT_LANES]
        ids = {j.id for j in lanes}
        gantt = Markup(charts.gantt_svg(lanes, (x for x in check.pieces if x.job in ids), bands=bands,
                                        title="EDF schedule of the mission"))
        worst = check.violations[0] if check.violations else check.tightest
        curve = charts.demand_curve(check.jobs, worst.t1) if worst else []
        demand = Markup(charts.demand_svg(check.windows, highlight=check.violations[:20] or
                                          ([check.tightest] if check.tightest else []),
                                          curve=charts.thin_staircase(curve, queries.STAIRCASE_STEPS_MAX)))
    return render(request, "repair.html", status_code=status, principal=p, text=text, error=error, check=check,
                  gantt=gantt, demand=demand, applied=applied)


@router.get("/repair")
def repair_form(request: Request) -> Response:
    """Paste or upload a mission; see its schedule, violated windows and hints; apply one; admit."""
    p = signed_in(request, "fleet")
    _known_params(request)
    return _repair_page(request, p, "")


@router.post("/repair")
async def repair_check(request: Request) -> Response:
    """Check (action=check), apply hint N (apply=N, or action=apply and hint=N) or admit (action=admit)."""
    p = signed_in(request, "fleet")
    form = await _checked_form(request, p)
    text = str(form.get("file") or form.get("mission") or "")
    action = str(form.get("action") or "check")
    if "apply" in form:  # a hint's Apply button submits the mission form with the hint's number
        action, form["hint"] = "apply", form["apply"]
    settings = _settings(request)
    lifecycle = request.app.state.lifecycle
    opts = lifecycle.gate
    applied = None
    try:
        if action == "apply":
            raw = str(form.get("hint") or "")
            if not raw.isdigit():
                raise errors.InvalidInput("hint must be the number of a listed hint", field="hint")
            text = await run_in_threadpool(functools.partial(queries.apply_hint, text, int(raw),
                                                             max_jobs=settings.max_jobs, opts=opts))
            applied = raw
        elif action == "admit":
            outcome = await run_in_threadpool(queries.admit_mission, lifecycle, text)
            if outcome.certificate_id is not None:
                return RedirectResponse(f"/ui/certificates/{quote(outcome.certificate_id)}?done=admitted",
                                        status_code=303)
        elif action != "check":
            raise errors.InvalidInput("action must be check, apply or admit", field="action")
        check = await run_in_threadpool(functools.partial(queries.check_mission, text, max_jobs=settings.max_jobs,
                                                          opts=opts))
    except errors.VerirosError as exc:
        return _repair_page(request, p, text, status=_status_of(exc), error=exc)
    return _repair_page(request, p, text, check=check, applied=applied)


# ------------------------------------------------------------------------------------------------ ledger and log


@router.get("/ledger/{seq_text}")
def ledger_entry(seq_text: str, request: Request) -> Response:
    """One ledger entry with its hash and the previous one (linked from a certificate's status history)."""
    p = signed_in(request)
    if not seq_text.isdigit() or not 1 <= int(seq_text) <= 2**63 - 1:
        raise errors.InvalidInput(f"seq must be a ledger sequence number from 1 (got {seq_text[:40]!r})", field="seq")
    seq = int(seq_text)
    with Session(request.app.state.read_engine) as s:
        entry = queries.ledger_entry(s.connection(), seq)
        if entry.certificate_id is None and not p.has("auditor"):
            # A certificate's own entries are what fleet already reads through the API (its evidence, its
            # status); entries of no certificate are the CA-wide ledger, which the API shows to auditors only.
            raise errors.Forbidden("this entry belongs to no certificate: the whole ledger is for auditors")
        size = queries.published_size(s.connection(), getattr(request.app.state, "tlog", None))
    return render(request, "entry.html", principal=p, e=entry, proofs=_has_log(request), log_size=size)


def _has_log(request: Request) -> bool:
    """Whether this server keeps the transparency log (SPEC §13) and so serves /v1/log/ and its proofs."""
    return getattr(request.app.state, "tlog", None) is not None


@router.get("/log")
def log_page(request: Request) -> Response:
    """The ledger head and a chain re-check; checkpoints and witnesses once the transparency log exists."""
    p = signed_in(request)
    _known_params(request)
    with Session(request.app.state.read_engine) as s:
        summary = queries.ledger_summary(s.connection())
        log = queries.transparency_view(s.connection(), getattr(request.app.state, "tlog", None), _now(request))
    return render(request, "log.html", principal=p, s=summary, proofs=_has_log(request), log=log, now=_now(request))


@router.get("/{path:path}")
def not_found(path: str, request: Request) -> Response:
    """Any other /ui/ path: an HTML 404 (the API's JSON 404 is for /v1/)."""
    raise errors.NotFound(f"no dashboard page /ui/{path[:200]}", field="path")


def install(app: FastAPI) -> None:
    """Serve the dashboard from `app` (one line in create_app)."""
    app.include_router(router)
