"""Due times of schedules (service.schedules.cron): cron expressions and intervals."""

from __future__ import annotations

import datetime as dt
from types import SimpleNamespace
from typing import Any

import pytest

from service.schedules.cron import cron_next, next_due, parse_cron
from tests.service.conftest import Backend, make_robot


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


def test_schedule_and_rule_bodies_name_the_field(backend: Backend) -> None:
    """The request models (service.schedules.schemas) refuse a wrong shape, naming the field;
    a good body is stored with its defaults and its start time."""
    op = backend.as_("operator")
    _, cid = make_robot(op)
    url = f"/configurations/{cid}/schedules"
    ok = {"interval_seconds": 3600, "method": "nonlinear"}
    for body, field, reason in (
        ({**ok, "every": "day"}, "every", "unknown field"),
        ({**ok, "cron": "0 3 * * *"}, "interval_seconds", "give exactly one of"),
        ({**ok, "start_at": "tomorrow"}, "start_at", "must be an ISO 8601 date-time"),
        ({**ok, "start_at": 5}, "start_at", "must be an ISO 8601 date-time"),
        ({**ok, "enabled": "yes"}, "enabled", "must be true or false"),
        ({**ok, "source": "sessions"}, "source", "must be one of latest-session, gateway"),
        ({**ok, "name": "x" * 201}, "name", "at most 200 characters"),
    ):
        r = op.post(url, json=body)
        assert r.status_code == 422, (body, r.text)
        err = r.json()["errors"][0]
        assert err["field"] == field and err["reason"].startswith(reason), (body, err)
    r = op.post(url, json={**ok, "start_at": "2030-01-02T03:04:05"})
    assert r.status_code == 201, r.text
    s = r.json()
    assert s["next_run_at"] == "2030-01-02T03:04:05+00:00"  # naive: UTC
    assert (s["source"], s["policy"], s["enabled"], s["name"]) == (
        "latest-session",
        "propose",
        True,
        "",
    )
    for patch in ({}, {"enabled": 1}, {"enabled": True, "name": "x"}):
        r = op.patch(f"/schedules/{s['id']}", json=patch)
        assert r.status_code == 422, (patch, r.text)
    assert op.patch(f"/schedules/{s['id']}", json={"enabled": False}).json()["enabled"] is False
    rule = f"/configurations/{cid}/acceptance-rule"
    bad_rules: list[tuple[dict[str, Any], str]] = [
        ({"alias": "deployed"}, "alias"),
        ({"metric": ""}, "metric"),
        ({"drift_threshold_mm": 0}, "drift_threshold_mm"),
        ({"working_poses": []}, "working_poses"),
        ({"working_poses": [[0.1, "x"]]}, "working_poses[0][1]"),
        ({"max_value": "0.1"}, "max_value"),
    ]
    for body, field in bad_rules:
        r = op.put(rule, json=body)
        assert r.status_code == 422, (body, r.text)
        assert r.json()["errors"][0]["field"] == field, (body, r.json())
    r = op.put(rule, json={"working_poses": [[0.1, 0.2, 0.3]], "min_improvement": 0})
    assert r.status_code == 200, r.text
    assert r.json()["working_poses"] == [[0.1, 0.2, 0.3]] and r.json()["alias"] == "candidate"
