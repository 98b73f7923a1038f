"""Due times of recalibration schedules: 5-field cron expressions (UTC) and intervals.

The schedules domain owns this so that validating a schedule (the API,
:func:`service.schedules.service.create_schedule`) and running it (beat,
:func:`workers.scheduler.run_due`) compute the same times. A cron expression is
``minute hour day-of-month month day-of-week``, parsed by
:class:`celery.schedules.crontab` (its field syntax) and evaluated here minute
by minute, so the result does not depend on Celery's own clock handling.
"""

from __future__ import annotations

import datetime as dt
from typing import Any

from service.db import utcnow

__all__ = ["cron_next", "next_due", "parse_cron"]


def parse_cron(expr: str) -> Any:
    """A :class:`celery.schedules.crontab` from ``"m h dom mon dow"``.

    Raises
    ------
    ValueError
        ``"cron: ..."`` when the expression does not have 5 fields or a field is invalid.
    """
    from celery.schedules import crontab

    parts = expr.split()
    if len(parts) != 5:
        raise ValueError(
            f"cron: expected 5 fields 'minute hour day-of-month month day-of-week', got {expr!r}"
        )
    m, h, dom, mon, dow = parts
    try:
        c = crontab(minute=m, hour=h, day_of_month=dom, month_of_year=mon, day_of_week=dow)
        c.remaining_estimate(utcnow())
    except Exception as exc:
        raise ValueError(f"cron: {expr!r} is not a valid expression: {exc}") from None
    return c


def cron_next(c: Any, base: dt.datetime) -> dt.datetime:
    """The first whole minute after ``base`` at which crontab ``c`` fires.

    Raises
    ------
    ValueError
        If it never fires within a year (e.g. 31 February).
    """
    t = base.replace(second=0, microsecond=0) + dt.timedelta(minutes=1)
    for _ in range(366 * 24 * 60):  # at most a year of minutes
        if (
            t.minute in c.minute
            and t.hour in c.hour
            and t.day in c.day_of_month
            and t.month in c.month_of_year
            and ((t.isoweekday() % 7) in c.day_of_week)
        ):
            return t
        t += dt.timedelta(minutes=1)
    raise ValueError("the cron expression never fires within a year")


def next_due(
    interval_seconds: float | None,
    cron: str | None,
    after: dt.datetime,
    now: dt.datetime,
) -> dt.datetime:
    """The first due time after both ``after`` and ``now`` (missed slots are skipped:
    no catch-up burst after a beat outage).

    Raises
    ------
    ValueError
        For a malformed or never-firing cron, or a schedule with neither time rule.
    """
    if interval_seconds:
        step = dt.timedelta(seconds=float(interval_seconds))
        nxt = after + step
        if nxt <= now:
            k = int((now - after) / step) + 1
            nxt = after + k * step
        return nxt
    if cron:
        return cron_next(parse_cron(cron), max(after, now))
    raise ValueError("the schedule has neither interval_seconds nor cron")
