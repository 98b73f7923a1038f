"""Due times of schedules (service.schedules.cron): cron expressions and intervals."""

from __future__ import annotations

import datetime as dt
from types import SimpleNamespace

import pytest

from service.schedules.cron import cron_next, next_due, parse_cron


def test_cron_next_and_bad_cron() -> None:
    base = dt.datetime(2026, 12, 14, 5, 7, 30, tzinfo=dt.UTC)  # a Monday
    assert cron_next(parse_cron("*/15 * * * *"), base) == base.replace(minute=15, second=0)
    assert cron_next(parse_cron("0 3 * * 0"), base) == dt.datetime(
        2026, 12, 20, 3, 0, tzinfo=dt.UTC
    )
    with pytest.raises(ValueError, match="5 fields"):
        parse_cron("0 3 * *")
    with pytest.raises(ValueError, match="not a valid"):
        parse_cron("99 3 * * *")
    # celery refuses "0 0 31 2 *" itself; a crontab-like value that never fires
    never = SimpleNamespace(
        minute={0}, hour={0}, day_of_month={30}, month_of_year={2}, day_of_week=set(range(7))
    )
    with pytest.raises(ValueError, match="never fires within a year"):
        cron_next(never, base)


def test_next_due_skips_missed_slots_and_needs_a_rule() -> None:
    due = dt.datetime(2026, 12, 14, 3, 0, tzinfo=dt.UTC)
    # on time: the next slot
    assert next_due(3600.0, None, due, due) == due + dt.timedelta(hours=1)
    # beat was down for 5.5 h: the first slot after now, no burst of missed runs
    now = due + dt.timedelta(hours=5, minutes=30)
    assert next_due(3600.0, None, due, now) == due + dt.timedelta(hours=6)
    assert next_due(None, "0 3 * * *", due, now) == due + dt.timedelta(days=1)
    with pytest.raises(ValueError, match="neither interval_seconds nor cron"):
        next_due(None, None, due, now)
