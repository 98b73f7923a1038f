"""Health (liveness), readiness (database, broker) and Prometheus metrics."""

from __future__ import annotations

import time
from typing import Any

from fastapi import APIRouter, Request
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from starlette.responses import Response

from service.common.jsonutil import json_response
from service.common.routing import Routes, StrictRoute
from service.deps import Viewer
from service.ops.schemas import LiveOut, ReadyOut

router = APIRouter(tags=["operations"], route_class=StrictRoute)
api = Routes(router)


@api.get("/health/live", LiveOut, "Liveness: the process answers (no token needed)")
async def live() -> dict[str, str]:
    return {"status": "ok"}


def _check_broker(url: str) -> dict[str, Any]:
    t0 = time.perf_counter()
    try:
        import redis

        client = redis.Redis.from_url(url, socket_connect_timeout=1.0, socket_timeout=1.0)
        client.ping()
        client.close()
    except Exception as exc:
        return {"status": "down", "error": f"{type(exc).__name__}: {exc}"}
    return {"status": "ok", "latency_ms": round((time.perf_counter() - t0) * 1000, 2)}


@api.get(
    "/health/ready",
    ReadyOut,
    "Readiness: the database (and the broker, when configured) answer",
    responses={503: ("a dependency is down", ReadyOut)},
)
def ready(request: Request) -> Response:
    db = request.app.state.db
    checks: dict[str, Any] = {}
    t0 = time.perf_counter()
    try:
        db.ping()
        checks["database"] = {
            "status": "ok",
            "dialect": db.engine.dialect.name,
            "latency_ms": round((time.perf_counter() - t0) * 1000, 2),
        }
    except Exception as exc:
        checks["database"] = {"status": "down", "error": f"{type(exc).__name__}: {exc}"}
    broker = request.app.state.settings.broker_url
    checks["broker"] = _check_broker(broker) if broker else {"status": "not configured"}
    ok = all(c["status"] in ("ok", "not configured") for c in checks.values())
    return json_response(
        {"status": "ok" if ok else "unavailable", "checks": checks}, 200 if ok else 503
    )


@api.get("/health", LiveOut, "Same as /health/live", include_in_schema=False)
async def health() -> dict[str, str]:
    return {"status": "ok"}


@api.get(
    "/metrics",
    None,
    "Prometheus metrics (viewer token)",
    response_class=Response,
    responses={
        200: {
            "description": "Prometheus text exposition format",
            "content": {CONTENT_TYPE_LATEST: {"schema": {"type": "string"}}},
        }
    },
)
def metrics(request: Request, _who: Viewer) -> Response:
    reg = request.app.state.metrics.registry
    return Response(generate_latest(reg), media_type=CONTENT_TYPE_LATEST)
