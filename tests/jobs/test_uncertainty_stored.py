"""The job runner stores the per-parameter uncertainty with the version; the API sends it.

A real ``linear-distance`` job (simulated thesis robot, 30 noisy poses) through HTTP and
:func:`service.jobs.runner.execute`; the stored sigmas are compared with the independent
finite-difference + numpy computation of ``tests/calibration/test_uncertainty.py``.
"""

from __future__ import annotations

from calibration.session import Session
from kinematics.robot import Robot
from service.jobs.runner import execute
from tests.calibration.test_uncertainty import (
    distance_sigmas_by_finite_differences,
    linear_distance_case,
)
from tests.service.conftest import Backend, make_robot, sqlite_backend

__all__ = ["sqlite_backend"]  # the fixture, imported for this folder


def test_a_finished_job_stores_the_sigmas_and_the_version_read_sends_them(
    sqlite_backend: Backend,
) -> None:
    nominal, s, _ = linear_distance_case()  # 30 poses of the thesis robot, joint noise
    op = sqlite_backend.as_("operator")
    _, cid = make_robot(op)
    r = op.post(f"/configurations/{cid}/sessions", json=s.to_dict(nominal))
    assert r.status_code == 201, r.text
    body = {"configuration_id": cid, "session_ids": [r.json()["id"]], "method": "linear-distance"}
    jid = op.post("/jobs", json=body).json()["id"]
    assert execute(sqlite_backend.db, jid, "inline") == "succeeded"
    job = op.get(f"/jobs/{jid}").json()
    assert job["timings"]["uncertainty_s"] < 5.0
    v = op.get(f"/versions/{job['result_version_id']}").json()
    unc = v["uncertainty"]
    assert "uncertainty" not in v["diagnostics"]  # its own field, not twice
    assert unc["available"] and unc["rank"] == v["diagnostics"]["rank"] == 41
    assert unc["n_parameters"] == 66 and unc["sigma0_source"].startswith("a-posteriori")
    params = unc["parameters"]
    assert unc["n_identified"] + unc["n_not_identifiable"] == 66
    # the same numbers another way, from the stored model and the session read back, on
    # the poses the method kept
    doc = op.get(f"/sessions/{r.json()['id']}/document").json()
    q = Session.from_dict(doc, nominal).q
    keep = [k for k in range(q.shape[0]) if k not in set(unc["poses_left_out"])]
    std, moves, rank = distance_sigmas_by_finite_differences(Robot.from_dict(v["robot"]), q[keep])
    assert rank == unc["rank"]
    for k, p in enumerate(params):
        if p["status"] == "identified":
            assert not moves[k] and abs(p["std"] - std[k]) <= 0.03 * std[k], p
        else:
            assert p["std"] is None and p["status"] == "not identifiable"
    assert sum(p["status"] == "identified" for p in params) >= 6
    # a version list does not carry it (one version's read does)
    items = op.get(f"/configurations/{cid}/versions").json()["items"]
    assert "uncertainty" not in items[0]
