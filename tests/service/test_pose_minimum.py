"""Too few poses for the method are refused at POST /jobs, with the calibration's own words.

docs/chaos.md finding 4: such a job was accepted (202), ran and failed. The count
(service.jobs.poses) must agree with what the calibration code says when it runs.
"""

from __future__ import annotations

import pytest

from calibration.api import CalibrationError, calibrate
from calibration.session import Session as MeasSession
from kinematics.examples import thesis_robot
from service.jobs.poses import minimum_poses, pose_shortfall
from tests.service.conftest import Backend, make_robot, session_doc


@pytest.mark.parametrize("method", ["nonlinear", "linear-distance", "linear-residue"])
def test_the_count_agrees_with_the_calibration_code(method: str) -> None:
    robot = thesis_robot()
    need = minimum_poses(robot, method)
    assert need is not None and need > 3
    doc = session_doc(need - 1)
    with pytest.raises(CalibrationError) as err:
        calibrate(robot, [MeasSession.from_dict(doc, robot)], method)
    assert err.value.field == "sessions"
    assert err.value.reason == pose_shortfall(robot, method, need - 1)
    assert pose_shortfall(robot, method, need) is None


def test_thesis_robot_nonlinear_needs_14_poses() -> None:
    # docs/chaos.md finding 4; 41 observable parameters with the leg-end distances identified
    assert minimum_poses(thesis_robot(), "nonlinear") == 14
    # the model of eq. 5.11 (nominal distances): 39 observable parameters, 13 poses
    assert minimum_poses(thesis_robot(), "nonlinear", {"distances": "nominal"}) == 13


def _upload(op: object, cid: int, n: int, seed: int = 0) -> int:
    r = op.post(f"/configurations/{cid}/sessions", json=session_doc(n, seed=seed))  # type: ignore[attr-defined]
    assert r.status_code == 201, r.text
    return int(r.json()["id"])


def test_post_job_with_too_few_poses_is_422_on_session_ids(backend: Backend) -> None:
    op = backend.as_("operator")
    _, cid = make_robot(op)
    s1, s2 = _upload(op, cid, 7, 1), _upload(op, cid, 5, 2)
    body = {"configuration_id": cid, "session_ids": [s1, s2], "method": "nonlinear"}
    r = op.post("/jobs", json=body)
    assert r.status_code == 422, r.text  # before: 202, then the job failed
    assert r.headers["content-type"].startswith("application/problem+json")
    assert r.json()["errors"] == [
        {
            "field": "session_ids",
            "reason": "12 poses give 36 distance equations for 41 observable parameters; "
            "at least 14 poses are needed (30 or more recommended)",
        }
    ]
    assert op.get(f"/jobs?configuration_id={cid}").json()["items"] == []
    s3 = _upload(op, cid, 2, 3)  # 14 poses across three sessions: enough
    r = op.post("/jobs", json={**body, "session_ids": [s1, s2, s3]})
    assert r.status_code == 202, r.text
