"""Response bodies of the health and readiness routes (``/metrics`` is Prometheus text)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from service.common.schemas import ResponseBody


class LiveOut(ResponseBody):
    status: Literal["ok"]


class CheckOut(ResponseBody):
    """One dependency: ``ok`` (with its latency), ``down`` (with the error) or
    ``not configured``."""

    status: Literal["ok", "down", "not configured"]
    dialect: str | None = Field(default=None, description="the database's SQL dialect")
    latency_ms: float | None = None
    error: str | None = None


class Checks(ResponseBody):
    database: CheckOut
    broker: CheckOut


class ReadyOut(ResponseBody):
    """200 when every configured dependency answers, else 503 with the same body."""

    status: Literal["ok", "unavailable"]
    checks: Checks
