"""ASGI middleware: request ids, request size limit, body read timeout, security headers,
structured access logs, metrics.

Written as plain ASGI (not ``BaseHTTPMiddleware``) to keep the per-request
overhead to a few microseconds.
"""

from __future__ import annotations

import asyncio
import base64
import hashlib
import json
import logging
import re
import time
import uuid
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Histogram

from service.problems import PROBLEM_TYPE

log = logging.getLogger("parcal.access")

Scope = dict[str, Any]
ASGIApp = Any


class Metrics:
    """The service's Prometheus metrics (one registry per app, so tests stay independent)."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.requests = Counter(
            "parcal_http_requests_total",
            "HTTP requests",
            ["method", "route", "status"],
            registry=self.registry,
        )
        self.latency = Histogram(
            "parcal_http_request_duration_seconds",
            "HTTP request latency",
            ["method", "route"],
            buckets=(0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10),
            registry=self.registry,
        )
        self.jobs_created = Counter(
            "parcal_jobs_created_total", "Calibration jobs created", registry=self.registry
        )


class _TooLarge(Exception):
    pass


class _BodyTimeout(Exception):
    pass


def _problem_413(limit: int, rid: str) -> bytes:
    return json.dumps(
        {
            "type": PROBLEM_TYPE + "request-too-large",
            "title": "Request too large",
            "status": 413,
            "detail": f"the request body exceeds {limit} bytes (PARCAL_MAX_REQUEST_BYTES)",
            "errors": [{"field": "body", "reason": f"larger than {limit} bytes"}],
            "request_id": rid,
        }
    ).encode()


def _problem_408(timeout: float, rid: str) -> bytes:
    return json.dumps(
        {
            "type": PROBLEM_TYPE + "request-timeout",
            "title": "Request timeout",
            "status": 408,
            "detail": f"the request body did not arrive within {timeout:g} s "
            "(PARCAL_BODY_TIMEOUT_SECONDS)",
            "errors": [{"field": "body", "reason": f"not received within {timeout:g} s"}],
            "request_id": rid,
        }
    ).encode()


def _request_id(scope: Scope) -> str:
    """The client's ``X-Request-ID`` (at most 64 characters), or a new random one."""
    for k, v in scope.get("headers", ()):
        if k == b"x-request-id":
            rid = v.decode("latin-1")[:64]
            if rid:
                return rid
            break
    return uuid.uuid4().hex[:16]


def _declared_body(scope: Scope, max_body: int) -> tuple[bool, bool]:
    """``(has_body, too_big)`` from the request's headers.

    Only a declared body (``Transfer-Encoding`` or a non-zero ``Content-Length``)
    is read against the deadline; a ``Content-Length`` above ``max_body`` is
    refused at once. An unreadable ``Content-Length`` counts as a body of
    unknown size (read and counted).
    """
    has_body = False
    for k, v in scope.get("headers", ()):
        if k == b"transfer-encoding":
            has_body = True
        elif k == b"content-length":
            try:
                if int(v) > max_body:
                    return True, True
                has_body = has_body or int(v) > 0
            except ValueError:
                has_body = True
    return has_body, False


class _BodyReader:
    """The ASGI ``receive`` of one request, counting body bytes against a size and a deadline.

    Raises :class:`_TooLarge` past ``limit`` bytes and :class:`_BodyTimeout` when
    the body has not arrived ``timeout`` seconds after the request started; the
    flags stay set so that the middleware answers 413 / 408 even when the app
    catches the exception.
    """

    def __init__(self, receive: Any, limit: int, timeout: float, has_body: bool) -> None:
        self._receive = receive
        self._limit = limit
        self._deadline = time.monotonic() + timeout
        self._seen = 0
        self._done = not has_body
        self.too_large = False
        self.timed_out = False

    async def receive(self) -> Any:
        if self._done:  # no body, or all of it (e.g. waiting for http.disconnect)
            return await self._receive()
        try:
            msg = await asyncio.wait_for(
                self._receive(), max(self._deadline - time.monotonic(), 0.0)
            )
        except TimeoutError:
            self.timed_out = True
            raise _BodyTimeout() from None
        if msg["type"] == "http.request":
            self._seen += len(msg.get("body", b""))
            if self._seen > self._limit:
                self.too_large = True
                raise _TooLarge()
            if not msg.get("more_body", False):
                self._done = True
        else:
            self._done = True
        return msg


#: Headers on every response. The API serves JSON (and PNG, CSV, SSE): nothing on it may
#: load, run or frame anything.
SECURITY_HEADERS: tuple[tuple[bytes, bytes], ...] = (
    (b"x-content-type-options", b"nosniff"),
    (b"x-frame-options", b"DENY"),
    (b"referrer-policy", b"no-referrer"),
    (b"cross-origin-resource-policy", b"same-origin"),
)
API_CSP = "default-src 'none'; frame-ancestors 'none'; base-uri 'none'; form-action 'none'"

#: /docs (Swagger UI) and /redoc load their scripts and styles from the console's vendored
#: copies (service/console/static/vendor: no CDN, the docs work offline); their inline
#: scripts are allowed by hash (computed from the page served), their inline styles are
#: the libraries' own (styled components), ReDoc's search runs in a blob: worker.
DOCS_PATHS = frozenset({"/docs", "/redoc", "/docs/oauth2-redirect"})
DOCS_CSP = (
    "default-src 'none'; "
    "script-src 'self'{hashes}; "
    "style-src 'self' 'unsafe-inline'; "
    "font-src 'self'; "
    "img-src 'self' data:; "
    "connect-src 'self'; worker-src 'self' blob:; "
    "frame-ancestors 'none'; base-uri 'none'; form-action 'self'"
)
#: The operator console (``/`` and ``/console/...``): its own scripts, styles and images
#: only, no inline script or style at all, forms post back to it.
CONSOLE_CSP = (
    "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data:; "
    "connect-src 'self'; frame-ancestors 'none'; base-uri 'none'; form-action 'self'"
)


def is_console_path(path: str) -> bool:
    """The console's pages and assets (no API route is ``/`` or starts with ``/console/``)."""
    return path == "/" or path.startswith("/console/")


_INLINE_SCRIPT = re.compile(rb"<script>(.*?)</script>", re.S)


def docs_csp(html: bytes) -> bytes:
    """The docs pages' CSP, with the sha256 of each inline script of ``html``."""
    hashes = "".join(
        f" 'sha256-{base64.b64encode(hashlib.sha256(m[1]).digest()).decode()}'"
        for m in _INLINE_SCRIPT.finditer(html)
    )
    return DOCS_CSP.format(hashes=hashes).encode()


class RequestMiddleware:
    """Request id (``X-Request-ID``), body size limit, access log and metrics."""

    def __init__(
        self, app: ASGIApp, max_body: int, metrics: Metrics, body_timeout: float = 30.0
    ) -> None:
        self.app = app
        self.max_body = max_body
        self.metrics = metrics
        self.body_timeout = body_timeout
        self._api_headers = [*SECURITY_HEADERS, (b"content-security-policy", API_CSP.encode())]
        self._console_headers = [
            *SECURITY_HEADERS,
            (b"content-security-policy", CONSOLE_CSP.encode()),
        ]

    async def __call__(self, scope: Scope, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()
        rid = _request_id(scope)
        scope.setdefault("state", {})["request_id"] = rid
        rid_header = (b"x-request-id", rid.encode("latin-1"))
        status = 500
        started = False
        console = is_console_path(scope.get("path", ""))
        extra_headers = [rid_header, *(self._console_headers if console else self._api_headers)]

        has_body, too_big = _declared_body(scope, self.max_body)
        if too_big:  # refused before a byte of the body is read
            await self._send_error(send, 413, _problem_413(self.max_body, rid), extra_headers)
            self._observe(scope, 413, t0, rid)
            return
        body = _BodyReader(receive, self.max_body, self.body_timeout, has_body)

        async def send_error() -> None:
            if body.too_large:
                await self._send_error(send, 413, _problem_413(self.max_body, rid), extra_headers)
            else:
                await self._send_error(
                    send, 408, _problem_408(self.body_timeout, rid), extra_headers
                )

        docs_start: dict[str, Any] | None = None

        async def send_wrapper(message: Any) -> None:
            nonlocal status, started, docs_start
            if body.too_large or body.timed_out:
                # the app caught the overflow or timeout (e.g. FastAPI's "error parsing the
                # body"): answer 413 / 408 instead of whatever it made of it
                if message["type"] == "http.response.start" and not started:
                    started = True
                    await send_error()
                return
            if message["type"] == "http.response.start":
                started = True
                status = message["status"]
                if scope.get("path") in DOCS_PATHS:
                    docs_start = message  # the CSP needs the page's inline scripts
                    return
                message["headers"] = [*message.get("headers", []), *extra_headers]
            elif docs_start is not None:
                start, docs_start = docs_start, None
                csp = docs_csp(message.get("body", b""))
                start["headers"] = [
                    *start.get("headers", []),
                    rid_header,
                    *SECURITY_HEADERS,
                    (b"content-security-policy", csp),
                ]
                await send(start)
            await send(message)

        try:
            await self.app(scope, body.receive, send_wrapper)
        except (_TooLarge, _BodyTimeout):
            if not started:
                started = True
                await send_error()
        finally:
            if body.too_large:
                status = 413
            elif body.timed_out:
                status = 408
            self._observe(scope, status, t0, rid)

    async def _send_error(
        self, send: Any, status: int, body: bytes, headers: list[tuple[bytes, bytes]]
    ) -> None:
        await send(
            {
                "type": "http.response.start",
                "status": status,
                "headers": [
                    (b"content-type", b"application/problem+json"),
                    (b"content-length", str(len(body)).encode()),
                    (b"connection", b"close"),
                    *headers,
                ],
            }
        )
        await send({"type": "http.response.body", "body": body})

    def _observe(self, scope: Scope, status: int, t0: float, rid: str) -> None:
        dt = time.perf_counter() - t0
        route = scope.get("route")
        template = getattr(route, "path", None) or "unmatched"
        method = scope.get("method", "")
        self.metrics.requests.labels(method, template, str(status)).inc()
        self.metrics.latency.labels(method, template).observe(dt)
        if log.isEnabledFor(logging.INFO):
            principal = scope.get("state", {}).get("principal")
            log.info(
                "request",
                extra={
                    "request_id": rid,
                    "actor": getattr(principal, "name", None),
                    "method": method,
                    "path": scope.get("path", ""),
                    "route": template,
                    "status": status,
                    "duration_ms": round(dt * 1000, 3),
                },
            )


class JsonFormatter(logging.Formatter):
    """One JSON object per line: time, level, logger, message and any extra fields."""

    _STD = frozenset(vars(logging.makeLogRecord({})).keys()) | {"message", "asctime"}

    def format(self, record: logging.LogRecord) -> str:
        doc: dict[str, Any] = {
            "ts": self.formatTime(record, "%Y-%m-%dT%H:%M:%S") + f".{int(record.msecs):03d}Z",
            "level": record.levelname.lower(),
            "logger": record.name,
            "msg": record.getMessage(),
        }
        for k, v in vars(record).items():
            if k not in self._STD:
                doc[k] = v
        if record.exc_info:
            doc["exc"] = self.formatException(record.exc_info)
        return json.dumps(doc, default=str)


def configure_logging(fmt: str, level: str) -> None:
    """Structured (JSON) or text logs on stderr for the parcal loggers."""
    handler = logging.StreamHandler()
    if fmt == "json":
        handler.setFormatter(JsonFormatter())
        handler.formatter.converter = time.gmtime  # type: ignore[union-attr]
    else:
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s %(message)s"))
    for name in ("parcal.access", "parcal.service"):
        lg = logging.getLogger(name)
        lg.handlers[:] = [handler]
        lg.setLevel(level.upper())
        lg.propagate = False
