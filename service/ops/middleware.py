"""ASGI middleware: request ids, request size limit, structured access logs, metrics.

Written as plain ASGI (not ``BaseHTTPMiddleware``) to keep the per-request
overhead to a few microseconds.
"""

from __future__ import annotations

import json
import logging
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


class RequestMiddleware:
    """Request id (``X-Request-ID``), body size limit, access log and metrics."""

    def __init__(self, app: ASGIApp, max_body: int, metrics: Metrics) -> None:
        self.app = app
        self.max_body = max_body
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()
        rid = ""
        for k, v in scope.get("headers", ()):
            if k == b"x-request-id":
                rid = v.decode("latin-1")[:64]
                break
        if not rid:
            rid = uuid.uuid4().hex[:16]
        scope.setdefault("state", {})["request_id"] = rid
        rid_header = (b"x-request-id", rid.encode("latin-1"))
        status = 500
        started = False

        for k, v in scope.get("headers", ()):
            if k == b"content-length":
                try:
                    too_big = int(v) > self.max_body
                except ValueError:
                    too_big = False
                if too_big:
                    await self._send_413(send, rid_header, rid)
                    self._observe(scope, 413, t0, rid)
                    return

        seen = 0
        limit = self.max_body
        too_large = False

        async def limited_receive() -> Any:
            nonlocal seen, too_large
            msg = await receive()
            if msg["type"] == "http.request":
                seen += len(msg.get("body", b""))
                if seen > limit:
                    too_large = True
                    raise _TooLarge()
            return msg

        async def send_wrapper(message: Any) -> None:
            nonlocal status, started
            if too_large:
                # the app caught the overflow (e.g. FastAPI's "error parsing the body"):
                # answer 413 instead of whatever it made of it
                if message["type"] == "http.response.start" and not started:
                    started = True
                    await self._send_413(send, rid_header, rid)
                return
            if message["type"] == "http.response.start":
                started = True
                status = message["status"]
                message.setdefault("headers", [])
                message["headers"] = [*message["headers"], rid_header]
            await send(message)

        try:
            await self.app(scope, limited_receive, send_wrapper)
        except _TooLarge:
            if not started:
                await self._send_413(send, rid_header, rid)
        finally:
            if too_large:
                status = 413
            self._observe(scope, status, t0, rid)

    async def _send_413(self, send: Any, rid_header: tuple[bytes, bytes], rid: str) -> None:
        body = _problem_413(self.max_body, rid)
        await send(
            {
                "type": "http.response.start",
                "status": 413,
                "headers": [
                    (b"content-type", b"application/problem+json"),
                    (b"content-length", str(len(body)).encode()),
                    rid_header,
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
