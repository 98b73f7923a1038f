"""Validation and deployment tasks (the bodies; :mod:`workers.app` wraps them as Celery tasks).

* :func:`validate_version` - metrics of a stored version on measurement sessions
  (:func:`calibration.metrics.evaluate`), recorded in the audit trail.
* :func:`deploy` - push a deployment's version to the robot controller: the
  deployment task's body with its retries and backoff
  (:func:`workers.deploy_tasks.deploy_with_retries`); the deployment id is the
  transfer id, so a retry re-pushes idempotently, and a finished deployment is
  never pushed again.
"""

from __future__ import annotations

import json
from collections.abc import Callable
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
GatewayFactory = Callable[[str, Robot], Any]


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


def deploy(db: Database, deployment_id: int, gateway: GatewayFactory | None = None) -> str:
    """Push deployment ``deployment_id`` here, retrying transient failures; returns its status.

    The body is :func:`service.deployments.service.run_deployment` (claim, push,
    outcome with attempts / NACK reason / active hash, tool check, ``deployed``
    alias, audit), run by :func:`workers.deploy_tasks.deploy_with_retries`: a
    transient failure (controller silent, hub gone, push not verified by the
    deadline) is retried with backoff, up to 5 times. Returns ``deployed``,
    ``rejected`` or ``failed``, or the current status when another worker holds
    the record. ``gateway`` is a plain ``(controller, robot) -> Gateway`` maker.
    """
    from service.deployments.service import open_gateway, plain_factory
    from workers.deploy_tasks import deploy_with_retries

    factory = open_gateway if gateway is None else plain_factory(gateway)
    return deploy_with_retries(db, deployment_id, factory)
