"""Validation and deployment tasks (the bodies; :mod:`workers.app` wraps them as Celery tasks).

* :func:`validate_version` - metrics of a stored version on measurement sessions
  (:func:`calibration.metrics.evaluate`), recorded in the audit trail.
* :func:`deploy` - push a deployment's version to the robot controller through
  :meth:`clients.powercube.gateway.Gateway.push_model`; the deployment id is the
  transfer id, so a re-delivered task re-pushes idempotently, and a finished
  deployment is never pushed again.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

from kinematics.robot import Robot
from service.audit.service import record
from service.auth.models import Role
from service.auth.service import Principal
from service.db import Database
from service.jobs.service import _jsonable, _load_sessions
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
        metrics = _jsonable(evaluate(robot, _load_sessions(s, session_ids, robot)))
        record(
            s,
            SYSTEM,
            "version.validate",
            f"versions/{version_id}",
            {"session_ids": session_ids, "metrics": metrics},
        )
    return dict(metrics)


def _default_gateway(controller: str, robot: Robot) -> Any:
    from clients.powercube.gateway import Gateway
    from clients.powercube.transport import open_bus

    return Gateway(open_bus(controller), robot)


def deploy(db: Database, deployment_id: int, gateway: GatewayFactory | None = None) -> str:
    """Push deployment ``deployment_id``; returns its final status.

    The body is :func:`service.deployments.service.run_deployment` (claim, push,
    outcome with attempts / NACK reason / active hash, tool check, ``deployed``
    alias, audit): ``deployed``, ``rejected`` or ``failed``, or the current
    status when another worker holds the record.
    """
    from service.deployments.service import open_gateway, plain_factory, run_deployment

    factory = open_gateway if gateway is None else plain_factory(gateway)
    return run_deployment(db.write, deployment_id, factory)
