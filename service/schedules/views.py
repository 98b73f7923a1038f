"""Routes: recalibration schedules, acceptance rules, drift flags."""

from __future__ import annotations

from fastapi import APIRouter
from sqlalchemy import select
from starlette.responses import Response

from service.common.jsonutil import json_response
from service.common.routing import Routes, StrictRoute
from service.common.types import PathId
from service.deps import DbSession, Operator, Viewer
from service.problems import not_found
from service.schedules import schemas as sch
from service.schedules import service as svc
from service.schedules.models import AcceptanceRule, DriftFlag

router = APIRouter(tags=["schedules"], route_class=StrictRoute)
api = Routes(router)


@api.created(
    "/configurations/{config_id}/schedules",
    sch.ScheduleOut,
    "Create a recalibration schedule (interval or cron; source; policy)",
)
def create_schedule(
    config_id: PathId, db: DbSession, who: Operator, body: sch.ScheduleCreate
) -> Response:
    row = svc.create_schedule(db, config_id, body, who)
    db.commit()
    return json_response(
        svc.schedule_view(db, row), 201, headers={"Location": f"/schedules/{row.id}"}
    )


@api.get("/configurations/{config_id}/schedules", sch.ScheduleList, "Schedules of a configuration")
def list_schedules(config_id: PathId, db: DbSession, who: Viewer) -> Response:
    rows = svc.list_schedules(db, config_id)
    return json_response({"items": [svc.schedule_view(db, r) for r in rows]})


@api.get("/schedules/{schedule_id}", sch.ScheduleOut, "A schedule and its recent runs")
def get_schedule(schedule_id: PathId, db: DbSession, who: Viewer) -> Response:
    return json_response(svc.schedule_view(db, svc.get_schedule(db, schedule_id)))


@api.patch(
    "/schedules/{schedule_id}",
    sch.ScheduleOut,
    "Enable or disable a schedule (auto-deploy schedules: deployer role)",
)
def patch_schedule(
    schedule_id: PathId, db: DbSession, who: Operator, body: sch.SchedulePatch
) -> Response:
    row = svc.set_enabled(db, schedule_id, body.enabled, who)
    db.commit()
    return json_response(svc.schedule_view(db, row))


@api.delete(
    "/schedules/{schedule_id}",
    None,
    "Delete a schedule (auto-deploy schedules: deployer role)",
    status_code=204,
)
def delete_schedule(schedule_id: PathId, db: DbSession, who: Operator) -> Response:
    svc.delete_schedule(db, schedule_id, who)
    db.commit()
    return Response(status_code=204)


@api.put(
    "/configurations/{config_id}/acceptance-rule",
    sch.AcceptanceRuleOut,
    "Set the rule that moves an alias to a better new version",
)
def put_rule(
    config_id: PathId, db: DbSession, who: Operator, body: sch.AcceptanceRuleSet
) -> Response:
    row = svc.set_rule(db, config_id, body)
    db.commit()
    return json_response(svc.rule_view(row))


@api.get(
    "/configurations/{config_id}/acceptance-rule", sch.AcceptanceRuleOut, "The acceptance rule"
)
def get_rule(config_id: PathId, db: DbSession, who: Viewer) -> Response:
    row = db.get(AcceptanceRule, config_id)
    if row is None:
        raise not_found("acceptance rule of configuration", config_id)
    return json_response(svc.rule_view(row))


@api.get(
    "/configurations/{config_id}/drift-flags",
    sch.DriftFlagList,
    "Drift flags: new calibrations that move the tool more than the threshold",
)
def list_flags(config_id: PathId, db: DbSession, who: Viewer) -> Response:
    rows = db.scalars(
        select(DriftFlag).where(DriftFlag.configuration_id == config_id).order_by(DriftFlag.id)
    )
    return json_response({"items": [svc.flag_view(f) for f in rows]})


@api.post("/drift-flags/{flag_id}/acknowledge", sch.DriftFlagOut, "Acknowledge a drift flag")
def ack_flag(flag_id: PathId, db: DbSession, who: Operator) -> Response:
    row = db.get(DriftFlag, flag_id)
    if row is None:
        raise not_found("drift flag", flag_id)
    row.acknowledged = True
    db.commit()
    return json_response(svc.flag_view(row))
