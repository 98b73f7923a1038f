"""The validation task (the bodies; :mod:`workers.app` wraps them as Celery tasks).

* :func:`validate_version` - metrics of a stored version on measurement sessions
  (:func:`calibration.metrics.evaluate`), recorded in the audit trail.
"""

from __future__ import annotations

import json
from typing import Any

from kinematics.robot import Robot
from service.audit.service import record
from service.auth.models import Role
from service.auth.service import Principal
from service.common.jsonutil import jsonable
from service.db import Database
from service.sessions.service import load_sessions
from service.versions.models import ModelVersion

SYSTEM = Principal(token_id=None, name="parcal-worker", role=Role.admin)  # type: ignore[arg-type]


def validate_version(db: Database, version_id: int, session_ids: list[int]) -> dict[str, Any]:
    """Evaluate version ``version_id`` on ``session_ids``; returns and audits the metrics."""
    from calibration.metrics import evaluate

    with db.transaction() as s:
        v = s.get(ModelVersion, version_id)
        if v is None:
            raise LookupError(f"version {version_id} does not exist")
        robot = Robot.from_dict(json.loads(v.robot_json))
        metrics = jsonable(evaluate(robot, load_sessions(s, session_ids, robot)))
        record(
            s,
            SYSTEM,
            "version.validate",
            f"versions/{version_id}",
            {"session_ids": session_ids, "metrics": metrics},
        )
    return dict(metrics)
