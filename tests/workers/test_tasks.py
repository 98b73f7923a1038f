"""The validation task body (workers.tasks_extra.validate_version), in-process.

(Deployments are the gateway issue's: service.deployments, workers.deploy_tasks.)
"""

from __future__ import annotations

import json

import pytest
from sqlalchemy import select

from service.audit.models import AuditEvent
from service.jobs.runner import execute
from tests.workers.conftest import World
from workers.settings import WorkerSettings
from workers.tasks_extra import validate_version

CFG = WorkerSettings(lease_seconds=5.0, test_hooks=True)


def _version(w: World) -> tuple[int, int]:
    cid = w.add_configuration()
    job_id = w.create_job(cid)
    assert execute(w.db, job_id, "w", CFG) == "succeeded"
    vid = w.job(job_id).result_version_id
    assert vid is not None
    return cid, vid


def test_validate_version_matches_metrics_evaluate(sqlite_world: World) -> None:
    from calibration.metrics import evaluate
    from calibration.session import Session
    from kinematics.robot import Robot
    from service.sessions.models import MeasurementSession
    from service.versions.models import ModelVersion

    w = sqlite_world
    cid, vid = _version(w)
    sid = w.sessions[cid]
    got = validate_version(w.db, vid, [sid])
    with w.db.read() as s:
        v = s.get(ModelVersion, vid)
        row = s.get(MeasurementSession, sid)
        assert v is not None and row is not None
        robot = Robot.from_dict(json.loads(v.robot_json))
        ref = evaluate(robot, [Session.from_dict(json.loads(row.document_json), robot)])
        ev = s.scalar(select(AuditEvent).where(AuditEvent.action == "version.validate"))
        assert ev is not None and json.loads(ev.details_json)["session_ids"] == [sid]
    assert got["n_poses"] == 50
    assert got["leg_end_distance_error_mm"]["mean"] == pytest.approx(
        ref["leg_end_distance_error_mm"]["mean"], rel=1e-12, abs=1e-15
    )
    with pytest.raises(LookupError):
        validate_version(w.db, 99999, [sid])
