"""RFC 9457 problem details (``application/problem+json``).

Domain code raises :class:`Problem` (or one of the helpers); the handlers
installed by :func:`install_handlers` turn it, FastAPI's request validation
errors and any unexpected exception into a problem document with ``errors``:
a list of ``{"field": ..., "reason": ...}`` naming what is wrong.
"""

from __future__ import annotations

import importlib
import json
import logging
import re
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from sqlalchemy.exc import DataError, DBAPIError, InterfaceError, OperationalError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.responses import Response

PROBLEM_TYPE = "https://parcal.dev/problems/"
log = logging.getLogger("parcal.service")


class Problem(Exception):
    """An error the client can act on; rendered as problem+json with ``status``."""

    def __init__(
        self,
        status: int,
        title: str,
        detail: str = "",
        *,
        slug: str | None = None,
        errors: list[dict[str, str]] | None = None,
        headers: dict[str, str] | None = None,
        **extra: Any,
    ) -> None:
        super().__init__(detail or title)
        self.status = status
        self.title = title
        self.detail = detail or title
        self.slug = slug or title.lower().replace(" ", "-")
        self.errors = errors or []
        self.headers = headers or {}
        self.extra = extra

    def document(self, instance: str = "", request_id: str | None = None) -> dict[str, Any]:
        doc: dict[str, Any] = {
            "type": PROBLEM_TYPE + self.slug,
            "title": self.title,
            "status": self.status,
            "detail": self.detail,
        }
        if instance:
            doc["instance"] = instance
        if self.errors:
            doc["errors"] = self.errors
        if request_id:
            doc["request_id"] = request_id
        doc.update(self.extra)
        return doc


def invalid(field: str, reason: str, title: str = "Invalid input") -> Problem:
    """422 for one bad field."""
    return Problem(
        422,
        title,
        f"{field}: {reason}",
        slug="invalid-input",
        errors=[{"field": field, "reason": reason}],
    )


def invalid_many(errors: list[dict[str, str]], title: str = "Invalid input") -> Problem:
    first = errors[0]
    more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
    return Problem(
        422,
        title,
        f"{first['field']}: {first['reason']}{more}",
        slug="invalid-input",
        errors=errors,
    )


def bad_request(field: str, reason: str) -> Problem:
    return Problem(
        400,
        "Bad request",
        f"{field}: {reason}",
        slug="bad-request",
        errors=[{"field": field, "reason": reason}],
    )


def not_found(what: str, ident: Any) -> Problem:
    return Problem(404, "Not found", f"{what} {ident} does not exist", slug="not-found")


def conflict(detail: str, field: str | None = None) -> Problem:
    errors = [{"field": field, "reason": detail}] if field else None
    return Problem(409, "Conflict", detail, slug="conflict", errors=errors)


def precondition_failed(detail: str, header: str, reason: str, **extra: Any) -> Problem:
    """412: the request's ``header`` (If-Match, If-None-Match) does not hold."""
    return Problem(
        412,
        "Precondition failed",
        detail,
        slug="precondition-failed",
        errors=[{"field": f"header.{header}", "reason": reason}],
        **extra,
    )


def not_implemented(what: str) -> Problem:
    return Problem(
        501,
        "Not implemented",
        f"{what} is not available in this build yet",
        slug="not-implemented",
    )


def import_feature(name: str, what: str | None = None) -> Any:
    """The module ``name`` (a numerical part of parcal); a 501 problem if it is not installed."""
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError as exc:
        if exc.name == name:
            raise not_implemented(what or name) from None
        raise


def unavailable(detail: str, retry_after_s: int, title: str = "Service unavailable") -> Problem:
    """503 with ``Retry-After`` (seconds): the server is busy, try again later."""
    return Problem(
        503, title, detail, slug="unavailable", headers={"Retry-After": str(int(retry_after_s))}
    )


#: Retry-After (seconds) of a 503 for a lost or refused database connection.
DB_RETRY_AFTER_S = 1

#: SQLSTATE classes of a lost connection: 08 connection exception, 57P01-03 admin /
#: crash shutdown, cannot connect now (PostgreSQL's pg_terminate_backend is 57P01).
_LOST_SQLSTATES = ("08", "57P01", "57P02", "57P03")
#: SQLite OperationalErrors that a retry can fix.
_SQLITE_TRANSIENT = ("locked", "busy", "disk i/o", "unable to open")


def db_connection_lost(exc: BaseException) -> bool:
    """True for a database error that a retry on a fresh connection can fix.

    ``DBAPIError.connection_invalidated`` (SQLAlchemy saw a disconnect), any
    ``InterfaceError`` or ``OperationalError`` (connection cut, server shutting
    down, SQLite busy), and a DBAPI error whose SQLSTATE names a lost connection.
    """
    if isinstance(exc, DBAPIError):
        if exc.connection_invalidated or isinstance(exc, InterfaceError):
            return True
        orig = exc.orig
        if isinstance(exc, OperationalError):
            # SQLite's OperationalError is also "no such table" (a bug, not an outage)
            if type(orig).__module__ != "sqlite3":
                return True
            return any(w in str(orig).lower() for w in _SQLITE_TRANSIENT)
        exc = orig if isinstance(orig, BaseException) else exc
    state = getattr(exc, "sqlstate", None) or getattr(exc, "pgcode", None)
    if isinstance(state, str) and state.startswith(_LOST_SQLSTATES):
        return True
    return type(exc).__name__ in ("OperationalError", "InterfaceError") and type(
        exc
    ).__module__.startswith("psycopg")


def db_unavailable() -> Problem:
    return unavailable(
        "the database connection was lost or refused; try again shortly",
        DB_RETRY_AFTER_S,
        title="Database unavailable",
    )


def problem_response(problem: Problem, request: Request) -> Response:
    rid = getattr(request.state, "request_id", None)
    body = json.dumps(problem.document(request.url.path, rid), allow_nan=False, default=str)
    return Response(
        body,
        status_code=problem.status,
        media_type="application/problem+json",
        headers=problem.headers,
    )


def _loc_to_field(loc: tuple[Any, ...] | list[Any], body: Any = None) -> str:
    """The field a validation error's ``loc`` names, written as the hand-written checks do.

    ``("body", "legs", 0, "dyads")`` is ``legs[0].dyads`` (no ``body.`` prefix, list
    indices in brackets); ``("query", "after")`` is ``query.after``. The parts pydantic
    adds for the member of a union (a tag such as ``fields``, a type such as ``int``) are
    not in the request: walking ``body`` along the path drops them.
    """
    parts = list(loc)
    where = str(parts[0]) if parts else ""
    if where in ("query", "path", "header", "cookie"):
        rest = ".".join(str(p) for p in parts[1:])
        return f"{where}.{rest}" if rest else where
    if where == "body":
        parts = parts[1:]
    out = ""
    node = body
    for i, part in enumerate(parts):
        last = i == len(parts) - 1
        if isinstance(part, int):
            out += f"[{part}]"
            node = node[part] if isinstance(node, list) and 0 <= part < len(node) else None
            continue
        if isinstance(node, dict) and part in node:
            node = node[part]
        elif not (isinstance(node, dict) and last) and body is not None:
            continue  # a union member's label: not a field of the request
        else:
            node = None
        out += f".{part}" if out else str(part)
    return out or "body"


#: Readable reasons for pydantic's error types (``{}`` takes the error's context).
_REASONS: dict[str, str] = {
    "extra_forbidden": "unknown field",
    "missing": "required",
    "string_type": "must be a string",
    "int_type": "must be an integer",
    "int_parsing": "must be an integer",
    "int_from_float": "must be an integer",
    "float_type": "must be a number",
    "float_parsing": "must be a number",
    "bool_type": "must be true or false",
    "bool_parsing": "must be true or false",
    "dict_type": "must be a JSON object",
    "model_type": "must be a JSON object",
    "model_attributes_type": "must be a JSON object",
    "list_type": "must be a list",
    "greater_than": "must be greater than {gt}",
    "greater_than_equal": "must be at least {ge}",
    "less_than": "must be less than {lt}",
    "less_than_equal": "must be at most {le}",
    "string_too_short": "must have at least {min_length} characters",
    "string_too_long": "at most {max_length} characters",
    "too_short": "must have at least {min_length} items",
    "too_long": "must have at most {max_length} items",
    "literal_error": "must be {expected}",
    "enum": "must be {expected}",
    "string_pattern_mismatch": "must match {pattern}",
    "datetime_type": "must be an ISO 8601 time",
    "datetime_parsing": "not an ISO 8601 time",
    "datetime_from_date_parsing": "not an ISO 8601 time",
    "union_tag_invalid": "must be one of the documented shapes",
}


def _reason(error: dict[str, Any]) -> str:
    kind = str(error.get("type", ""))
    ctx = error.get("ctx") or {}
    if kind == "parcal":  # service.common.schemas.field_error: the reason as written
        return str(ctx.get("reason", error.get("msg", "invalid")))
    if kind == "string_too_short" and ctx.get("min_length") == 1:
        return "must not be empty"
    template = _REASONS.get(kind)
    if template is not None:
        try:
            return template.format(**ctx)
        except (KeyError, IndexError):
            pass
    msg = str(error.get("msg", "invalid"))
    return msg.removeprefix("Value error, ").removeprefix("Assertion failed, ")


def validation_problem(
    errors: list[Any], body: Any = None, *, loc_prefix: tuple[Any, ...] = ()
) -> Problem:
    """The 422 problem of pydantic's ``errors`` (one entry per error, each naming its field).

    ``body`` is the validated input (the walk drops union labels from the paths);
    an error raised by :func:`service.common.schemas.field_error` names its field
    itself (``ctx["field"]``, below the error's location).
    """
    out: list[dict[str, str]] = []
    for e in errors:
        loc = (*loc_prefix, *tuple(e.get("loc", ())))
        field = _loc_to_field(loc, body)
        sub = (e.get("ctx") or {}).get("field") if e.get("type") == "parcal" else None
        if sub:
            sep = "" if str(sub).startswith("[") else "."
            field = str(sub) if field == "body" else f"{field}{sep}{sub}"
        item = {"field": field, "reason": _reason(e)}
        if item not in out:
            out.append(item)
    return invalid_many(out or [{"field": "body", "reason": "invalid request"}])


def allowed_methods(request: Request) -> list[str]:
    """Every method of the routes whose path matches the request's (for ``Allow``).

    From the OpenAPI document's paths (every API route) plus the app's own plain
    routes (docs, health); built once per app.
    """
    app = request.app
    table: list[tuple[re.Pattern[str], set[str]]] | None = getattr(app.state, "allow_table", None)
    if table is None:
        table = []
        for path, ops in app.openapi().get("paths", {}).items():
            parts = re.split(r"(\{[^}]+\})", path)
            rx = "".join("[^/]+" if p.startswith("{") else re.escape(p) for p in parts)
            table.append((re.compile(f"^{rx}$"), {m.upper() for m in ops}))
        for route in app.router.routes:
            route_methods = getattr(route, "methods", None)
            route_regex = getattr(route, "path_regex", None)
            if route_methods and route_regex is not None:
                table.append((route_regex, set(route_methods)))
        app.state.allow_table = table
    path = request.url.path
    methods: set[str] = set()
    for pattern, ms in table:
        if pattern.match(path):
            methods |= ms
    order = ["GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"]
    return sorted(methods, key=lambda m: (order.index(m) if m in order else len(order), m))


async def _on_problem(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, Problem)
    return problem_response(exc, request)


async def _on_validation(request: Request, exc: Exception) -> Response:
    """The one handler of request validation errors (path, query, header and body models)."""
    assert isinstance(exc, RequestValidationError)
    return problem_response(validation_problem(list(exc.errors()), exc.body), request)


async def _on_http(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, StarletteHTTPException)
    problem = getattr(exc, "problem", None)  # service.common.routing.BodyProblem
    if isinstance(problem, Problem):
        return problem_response(problem, request)
    title = {404: "Not found", 405: "Method not allowed"}.get(exc.status_code, "HTTP error")
    headers = dict(exc.headers or {})
    if exc.status_code == 405:
        # the router answers from the first route whose path matches: list the methods
        # of every route of this path
        allowed = allowed_methods(request)
        headers["Allow"] = ", ".join(allowed)
        detail = f"{request.method} is not allowed here; allowed: {', '.join(allowed)}"
    else:
        detail = str(exc.detail)
    return problem_response(
        Problem(
            exc.status_code,
            title,
            detail,
            slug=title.lower().replace(" ", "-"),
            headers=headers,
        ),
        request,
    )


async def _on_data_error(request: Request, exc: Exception) -> Response:
    # a backstop: the views bound ids, numbers and text, so this is a missed check
    log.warning("database refused a value: %s", exc, extra={"path": request.url.path})
    return problem_response(
        Problem(
            422,
            "Invalid input",
            "a value is out of range or not storable",
            slug="invalid-input",
            errors=[{"field": "body", "reason": "a value is out of range or not storable"}],
        ),
        request,
    )


async def _on_db_error(request: Request, exc: Exception) -> Response:
    if db_connection_lost(exc):
        # the engine invalidated the connection (service.db: handle_error), so the
        # pool reconnects; the client retries after Retry-After
        log.warning(
            "database connection lost: %s",
            str(exc).partition("\n")[0],
            extra={"path": request.url.path},
        )
        return problem_response(db_unavailable(), request)
    return await _on_error(request, exc)


async def _on_error(request: Request, exc: Exception) -> Response:
    if db_connection_lost(exc):  # a raw DBAPI error (not wrapped by SQLAlchemy)
        return await _on_db_error(request, exc)
    log.exception("unhandled error", extra={"path": request.url.path})
    return problem_response(
        Problem(500, "Internal server error", "an unexpected error occurred; see the logs"),
        request,
    )


def install_handlers(app: FastAPI) -> None:
    """Render every error as problem+json."""
    app.add_exception_handler(Problem, _on_problem)
    app.add_exception_handler(RequestValidationError, _on_validation)
    app.add_exception_handler(StarletteHTTPException, _on_http)
    app.add_exception_handler(DataError, _on_data_error)
    app.add_exception_handler(DBAPIError, _on_db_error)
    try:  # a raw driver error that escaped SQLAlchemy's wrapping
        import psycopg
    except ImportError:  # pragma: no cover - SQLite-only install
        pass
    else:
        app.add_exception_handler(psycopg.Error, _on_db_error)
    app.add_exception_handler(Exception, _on_error)
