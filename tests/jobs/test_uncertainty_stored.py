"""The job runner stores the per-parameter uncertainty with the version; the API sends it.

A real ``linear-distance`` job (simulated thesis robot, 30 noisy poses) through HTTP and
:func:`service.jobs.runner.execute`; the stored sigmas are compared with the independent
finite-difference + numpy computation of ``tests/calibration/test_uncertainty.py``.
"""

from __future__ import annotations

import numpy as np

from calibration.session import Session
from kinematics.robot import Robot
from service.jobs.runner import execute
from tests.calibration.test_uncertainty import (
    EE_SIGMA,
    _noisy,
    distance_sigmas_by_finite_differences,
    end_effector_case,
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


def test_an_end_effector_job_stores_the_frame_sigmas_and_the_page_has_their_rows(
    sqlite_backend: Backend,
) -> None:
    """An ``end-effector`` job with the noise levels given (weighted least squares): the 12
    stored sigmas of T_{B0,B} and T_{A,E} are ``sqrt(diag((J^T W J)^-1))`` of eq. 5.55
    recomputed here from the stored model, and the version page's table has their rows."""
    from kinematics import se3
    from service.console.ops_service import uncertainty_rows

    nominal, s, T_ba, T_true = end_effector_case()  # 20 poses, true T_{B,A} given
    sess = _noisy(s, T_ba, T_true, np.random.default_rng(11))
    op = sqlite_backend.as_("operator")
    _, cid = make_robot(op)
    r = op.post(f"/configurations/{cid}/sessions", json=sess.to_dict(nominal))
    assert r.status_code == 201, r.text
    opt = {"sigma_position_mm": EE_SIGMA[0], "sigma_orientation_rad": EE_SIGMA[1]}
    body = {
        "configuration_id": cid,
        "session_ids": [r.json()["id"]],
        "method": "end-effector",
        "options": opt,
    }
    jid = op.post("/jobs", json=body).json()["id"]
    assert execute(sqlite_backend.db, jid, "inline") == "succeeded"
    job = op.get(f"/jobs/{jid}").json()
    unc = op.get(f"/versions/{job['result_version_id']}").json()["uncertainty"]
    assert unc["available"] and (unc["n_parameters"], unc["n_identified"], unc["rank"]) == (12,) * 3
    assert unc["sigma0"] == 1.0 and unc["dof"] == 6 * 20 - 12
    # independently: the Gauss-Markov covariance of the weighted eq. 5.56 at the stored model
    cal = Robot.from_dict(op.get(f"/versions/{job['result_version_id']}").json()["robot"])
    T_wa = cal.T_world_base @ T_ba
    J = np.concatenate([np.broadcast_to(np.eye(6), (20, 6, 6)), se3.adjoint(T_wa)], axis=2)
    w = np.array([1 / EE_SIGMA[0]] * 3 + [1 / EE_SIGMA[1]] * 3)
    Jw = (J * w[None, :, None]).reshape(-1, 12)
    std = np.sqrt(np.diag(np.linalg.inv(Jw.T @ Jw)))
    got = np.array([p["std"] for p in unc["parameters"]])
    np.testing.assert_allclose(got, std, rtol=1e-6)
    rows = {row["label"]: row for row in uncertainty_rows(unc)}
    assert set(rows) == {"T_B0,B (base frame)", "T_A,E (tool)"}
    for row in rows.values():
        assert row["kind"] == "twist"
        assert [c["status"] for c in row["cells"]] == ["identified"] * 6
        assert all(c["std"] > 0 for c in row["cells"])
