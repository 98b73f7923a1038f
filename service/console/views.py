"""The console's routes: sign-in/out, fleet overview, job page, offline API docs (see also
robot_pages.py and ops_pages.py).

Pages are server-rendered Jinja2 templates; the only script is a static file per
page that needs one (``static/job.js``: the live progress). Every state-changing
request carries the session's synchronizer CSRF token (form field ``csrf_token`` or
header ``X-CSRF-Token``) and is checked against the role of the session's API token
with the same rule as the API (:meth:`Principal.allows`), so a viewer's forged POST
gets 403 whatever the page offered.
"""

from __future__ import annotations

import secrets
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any
from urllib.parse import quote

from fastapi import APIRouter, Depends, Form, Header, Query, Request
from fastapi.openapi.docs import (
    get_redoc_html,
    get_swagger_ui_html,
    get_swagger_ui_oauth2_redirect_html,
)
from fastapi.staticfiles import StaticFiles
from fastapi.templating import Jinja2Templates
from starlette.concurrency import run_in_threadpool
from starlette.responses import HTMLResponse, RedirectResponse, Response

from service.audit.service import record
from service.auth.authn import Authenticator
from service.auth.models import Role
from service.common.types import MAX_ID, PathId
from service.console import service as svc
from service.deps import DbSession
from service.jobs.models import TERMINAL
from service.jobs.stream import job_events
from service.problems import Problem

HERE = Path(__file__).resolve().parent
STATIC_URL = "/console/static"
VENDOR_URL = STATIC_URL + "/vendor"
SESSION_COOKIE = "parcal_session"
#: The sign-in form's double-submit CSRF cookie (there is no session to hold a token yet).
SIGNIN_COOKIE = "parcal_signin"
SWAGGER_REDIRECT = "/docs/oauth2-redirect"

router = APIRouter(include_in_schema=False)
templates = Jinja2Templates(directory=HERE / "templates")
templates.env.globals["static"] = STATIC_URL


def mount_static(app: Any) -> None:
    """Serve ``static/`` (the console's CSS and JS, the vendored Swagger UI and ReDoc)."""
    app.mount(STATIC_URL, StaticFiles(directory=HERE / "static"), name="console-static")


# ---------------------------------------------------------------- helpers


def _secure(request: Request) -> bool:
    return request.url.scheme == "https"


def _local(path: str | None) -> str:
    """``path`` if it is a path on this site (no open redirect), else ``/``."""
    if path and path.startswith("/") and not path.startswith(("//", "/\\")):
        return path
    return "/"


def _to_sign_in(request: Request) -> RedirectResponse:
    target = request.url.path + (f"?{request.url.query}" if request.url.query else "")
    return RedirectResponse(f"/console/sign-in?next={quote(target, safe='/')}", status_code=303)


def _page(
    request: Request,
    name: str,
    me: svc.SignedIn | None,
    context: dict[str, Any],
    status: int = 200,
) -> HTMLResponse:
    ctx = {"me": me, "roles": Role, **context}
    return templates.TemplateResponse(request, name, ctx, status_code=status)


def _error(request: Request, me: svc.SignedIn | None, status: int, detail: str) -> HTMLResponse:
    titles = {401: "Sign-in needed", 403: "Not allowed", 404: "Not found", 409: "Conflict"}
    ctx = {"status": status, "title": titles.get(status, "Error"), "detail": detail}
    return _page(request, "error.html", me, ctx, status)


def _rid(request: Request) -> str | None:
    rid: str | None = getattr(request.state, "request_id", None)
    return rid


def _signed_in(request: Request, db: Any) -> svc.SignedIn | None:
    return svc.session_of(db, request.cookies.get(SESSION_COOKIE))


#: The CSRF token of a state-changing request: the form field, or the header (scripts).
CsrfField = Annotated[str | None, Form(max_length=100)]
CsrfHeader = Annotated[str | None, Header(alias="X-CSRF-Token", max_length=100)]


async def _presented_csrf(csrf_token: CsrfField = None, x_csrf: CsrfHeader = None) -> str | None:
    """The CSRF token a state-changing request presents: the form field, else the header
    (a coroutine: FastAPI runs it on the loop, no thread hop)."""
    return csrf_token or x_csrf


#: A state-changing route's CSRF token (form field ``csrf_token`` or ``X-CSRF-Token``).
Csrf = Annotated[str | None, Depends(_presented_csrf)]


def _authorize(
    request: Request, db: Any, role: Role, presented: str | None
) -> tuple[svc.SignedIn | None, Response | None]:
    """The session of a state-changing request, or the response refusing it.

    No session: 401. Wrong or missing CSRF token (``presented``), or a role below
    ``role``: 403 -- the same rule and wording as the API's role check
    (service.deps.require).
    """
    me = _signed_in(request, db)
    if me is None:
        return None, _error(request, None, 401, "sign in first: the session is missing or ended")
    if not svc.csrf_ok(me.csrf_token, presented):
        return me, _error(request, me, 403, "the CSRF token is missing or wrong; reload the page")
    if not me.principal.allows(role):
        detail = f"this needs the {role.name} role; the token has {me.principal.role.name}"
        return me, _error(request, me, 403, detail)
    return me, None


def _search_page(
    request: Request,
    db: Any,
    name: str,
    query: Callable[[Any, int, str], tuple[list[Any], int | None]],
    q: str,
    after: int,
    extra: dict[str, Any] | None = None,
    status: int = 200,
) -> Response:
    """A list page searched by robot name: template ``name`` with one page of
    ``query(db, after, q)`` (its rows and the next page's cursor), the pager and
    ``extra`` (a refused form's errors, answered with ``status``)."""
    me = _signed_in(request, db)
    if me is None:
        return _to_sign_in(request)
    rows, next_after = query(db, after, q.strip())
    ctx = {"rows": rows, "q": q.strip(), "after": after, "next_after": next_after, **(extra or {})}
    return _page(request, name, me, ctx, status)


# ---------------------------------------------------------------- sign-in / sign-out


@router.get("/console/sign-in", response_class=HTMLResponse)
def sign_in_page(request: Request, db: DbSession, next: str = "/") -> Response:
    if _signed_in(request, db) is not None:
        return RedirectResponse(_local(next), status_code=303)
    token = secrets.token_urlsafe(32)
    resp = _page(request, "sign_in.html", None, {"csrf": token, "next": _local(next)})
    resp.set_cookie(
        SIGNIN_COOKIE,
        token,
        max_age=3600,
        httponly=True,
        samesite="strict",
        secure=_secure(request),
        path="/console/sign-in",
    )
    return resp


@router.post("/console/sign-in", response_class=HTMLResponse)
def sign_in(
    request: Request,
    db: DbSession,
    token: Annotated[str, Form(max_length=600)] = "",
    csrf_token: Annotated[str, Form(max_length=100)] = "",
    next: Annotated[str, Form(max_length=2000)] = "/",
) -> Response:
    """Check the API token like the API does (failed-auth limiter included), open a session."""
    target = _local(next)
    if not svc.csrf_ok(request.cookies.get(SIGNIN_COOKIE, ""), csrf_token):
        return _error(request, None, 403, "the sign-in form expired; reload it and try again")
    auth: Authenticator = request.app.state.auth
    address = request.client.host if request.client else "unknown"
    wait = auth.limiter.retry_after(address)
    if wait is not None:
        return _error(request, None, 429, f"too many failed sign-ins; wait {wait:.0f} s")
    token = token.strip()
    principal = auth.verify(db, token) if token and auth.well_formed(token) else None
    if principal is None:
        auth.limiter.failed(address)
        ctx = {"csrf": csrf_token, "next": target, "failed": True}
        return _page(request, "sign_in.html", None, ctx, 401)
    cookie, me = svc.open_session(db, principal)
    record(db, principal, "console.sign-in", f"console-sessions/{me.session_id}", {}, _rid(request))
    db.commit()
    resp = RedirectResponse(target, status_code=303)
    resp.set_cookie(
        SESSION_COOKIE,
        cookie,
        max_age=svc.SESSION_SECONDS,
        httponly=True,
        samesite="strict",
        secure=_secure(request),
        path="/",
    )
    resp.delete_cookie(SIGNIN_COOKIE, path="/console/sign-in")
    return resp


@router.post("/console/sign-out")
def sign_out(request: Request, db: DbSession, csrf: Csrf) -> Response:
    me, refused = _authorize(request, db, Role.viewer, csrf)
    if refused is not None:
        return refused
    assert me is not None
    svc.close_session(db, me.session_id)
    record(
        db, me.principal, "console.sign-out", f"console-sessions/{me.session_id}", {}, _rid(request)
    )
    db.commit()
    resp = RedirectResponse("/console/sign-in", status_code=303)
    resp.delete_cookie(SESSION_COOKIE, path="/", httponly=True, samesite="strict")
    return resp


# ---------------------------------------------------------------- pages


@router.get("/", response_class=HTMLResponse)
def fleet_page(
    request: Request,
    db: DbSession,
    q: Annotated[str, Query(max_length=200, description="name contains")] = "",
    after: Annotated[int, Query(ge=0, le=MAX_ID)] = 0,
) -> Response:
    """The fleet overview: every robot, its configuration, deployed version, last calibration."""
    return _search_page(request, db, "fleet.html", svc.fleet, q, after)


def _record_page(
    request: Request, db: Any, template: str, context: Callable[[], dict[str, Any]]
) -> Response:
    """The page ``template`` of one record for a signed-in browser, with ``context()`` (the
    record looked up); an error page for a refused look-up (404, ...)."""
    me = _signed_in(request, db)
    if me is None:
        return _to_sign_in(request)
    try:
        ctx = context()
    except Problem as p:
        return _error(request, me, p.status, p.detail)
    return _page(request, template, me, ctx)


@router.get("/console/jobs/{job_id}", response_class=HTMLResponse)
def job_page(request: Request, db: DbSession, job_id: PathId) -> Response:
    """A job: status, a live progress bar and residual curve, cancel (operator and up)."""

    def context() -> dict[str, Any]:
        job = svc.job_page(db, job_id)
        return {"job": job, "terminal": job["status"] in TERMINAL}

    return _record_page(request, db, "job.html", context)


@router.get("/console/jobs/{job_id}/events")
async def job_page_events(request: Request, db: DbSession, job_id: PathId) -> Response:
    """The job's event stream (``GET /jobs/{id}/events``) for a signed-in browser.

    An ``EventSource`` cannot send ``Authorization``, so the session cookie stands
    for the token here; the stream itself is the API's, unchanged.
    """
    me = await run_in_threadpool(_signed_in, request, db)  # never block the loop on the pool
    db.close()  # the stream polls with its own short transactions
    if me is None:
        return _error(request, None, 401, "sign in first")
    raw = request.headers.get("last-event-id", "")
    last = int(raw) if raw.isdigit() and len(raw) <= 12 and int(raw) <= MAX_ID else None
    return await job_events(job_id, request, me.principal, poll=0.2, last_event_id=last)


@router.post("/console/jobs/{job_id}/cancel")
def job_cancel(
    request: Request,
    db: DbSession,
    csrf: Csrf,
    job_id: PathId,
) -> Response:
    """Cancel a job (operator and up, as ``POST /jobs/{id}/cancel``), back to its page."""
    me, refused = _authorize(request, db, Role.operator, csrf)
    if refused is not None:
        return refused
    try:
        svc.cancel_job(db, job_id)
    except Problem as p:
        return _error(request, me, p.status, p.detail)
    return RedirectResponse(f"/console/jobs/{job_id}", status_code=303)


# ---------------------------------------------------------------- API docs (offline)
FAVICON = f"{VENDOR_URL}/swagger-ui/favicon-32x32.png"


def _docs_page(request: Request, what: str) -> dict[str, Any]:
    """The OpenAPI document and the title both documentation pages show."""
    return {"openapi_url": request.app.openapi_url, "title": f"{request.app.title} - {what}"}


@router.get("/docs", response_class=HTMLResponse)
def swagger_ui(request: Request) -> HTMLResponse:
    """Swagger UI from the vendored files (no CDN: factory networks are air-gapped)."""
    return get_swagger_ui_html(
        **_docs_page(request, "API docs"),
        swagger_js_url=f"{VENDOR_URL}/swagger-ui/swagger-ui-bundle.js",
        swagger_css_url=f"{VENDOR_URL}/swagger-ui/swagger-ui.css",
        swagger_favicon_url=FAVICON,
        oauth2_redirect_url=SWAGGER_REDIRECT,
        swagger_ui_parameters={"validatorUrl": None},  # the badge would call a public service
    )


@router.get(SWAGGER_REDIRECT, response_class=HTMLResponse)
def swagger_ui_redirect() -> HTMLResponse:
    return get_swagger_ui_oauth2_redirect_html()


@router.get("/redoc", response_class=HTMLResponse)
def redoc(request: Request) -> HTMLResponse:
    """ReDoc from the vendored bundle, without web fonts (system fonts instead)."""
    return get_redoc_html(
        **_docs_page(request, "API reference"),
        redoc_js_url=f"{VENDOR_URL}/redoc/redoc.standalone.js",
        redoc_favicon_url=FAVICON,
        with_google_fonts=False,
    )
