"""``POST /sessions/{id}/tracker``: a tracker export merged into a stored session's poses;
bad files are RFC 9457 problems naming line and column. And the workflow's simulated
tracker with noise."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest

from calibration.simulation import make_true_robot, simulate_session, thesis_true_errors
from calibration.tracker import TrackerFormat
from kinematics import se3
from kinematics.examples import thesis_robot
from service.settings import Settings
from tests.calibration.test_tracker_roundtrip import Convention, write_tracker
from tests.service.conftest import ADMIN, Api, Backend, _make_backend, make_robot

G = se3.exp(np.array([2000.0, 300.0, -100.0, 0.1, -0.2, 2.2]))  # T_{B0,K}


@pytest.fixture(scope="module")
def backend(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Backend]:
    """The app on its own SQLite file."""
    settings = Settings(
        data_dir=tmp_path_factory.mktemp("parcal-tracker"),
        bootstrap_token=ADMIN,
        log_level="WARNING",
    )
    b = _make_backend("sqlite", settings)
    yield b
    b.db.dispose()


@dataclass(frozen=True, eq=False)
class Stored:
    api: Api
    session_id: int
    T_world_tool: Any  # (P, 4, 4) the measured truth in B0
    T_tracker_tool: Any
    n_poses: int


@pytest.fixture(scope="module")
def stored(backend: Backend) -> Stored:
    op = backend.as_("operator")
    _rid, cid = make_robot(op)
    robot = thesis_robot()
    true = make_true_robot(robot, thesis_true_errors())
    sim = simulate_session(true, 8, 3, kind="end-effector")
    doc = sim.to_dict(robot)
    doc["kind"] = "self-calibration"
    del doc["T_world_tool"]
    doc.pop("robot")
    r = op.post(f"/configurations/{cid}/sessions", json=doc)
    assert r.status_code == 201, r.text
    assert sim.T_world_tool is not None
    T_k = se3.inv(G) @ sim.T_world_tool
    return Stored(op, r.json()["id"], sim.T_world_tool, T_k, sim.n_poses)


def _text(s: Stored, measured: Any, fmt: TrackerFormat | None = None) -> str:
    return write_tracker(s.T_tracker_tool, measured, Convention("api", fmt or TrackerFormat()))


def test_upload_stores_a_new_end_effector_session(stored: Stored) -> None:
    measured = np.ones(stored.n_poses, dtype=bool)
    measured[2] = False
    fmt = TrackerFormat(orientation="euler", euler="ZYX", units="m")
    body = {
        "tracker": _text(stored, measured, fmt),
        "format": {"orientation": "euler", "euler": "ZYX", "units": "m"},
        "registration": {"mode": "given", "T_world_tracker": G.tolist()},
        "provenance": {"device": "Leica AT960 #2", "operator": "jdoe"},
    }
    r = stored.api.post(f"/sessions/{stored.session_id}/tracker", json=body)
    assert r.status_code == 201, r.text
    out = r.json()
    new = out["session"]
    assert r.headers["location"] == f"/sessions/{new['id']}"
    assert new["kind"] == "end-effector" and new["n_poses"] == stored.n_poses - 1
    assert new["provenance"]["device"] == "Leica AT960 #2"
    assert f"session {stored.session_id}" in new["provenance"]["notes"]
    imp = out["tracker_import"]
    assert imp["missing_poses"] == [2] and imp["n_measured"] == stored.n_poses - 1
    assert imp["registration"]["source"] == "given"
    doc = stored.api.get(f"/sessions/{new['id']}/document").json()
    got = np.array(doc["T_world_tool"])
    np.testing.assert_allclose(got, stored.T_world_tool[measured], rtol=0, atol=1e-9)
    # the source session is unchanged (sessions are immutable)
    src = stored.api.get(f"/sessions/{stored.session_id}").json()
    assert src["kind"] == "self-calibration" and src["n_poses"] == stored.n_poses


def test_estimated_registration_and_idempotency(stored: Stored) -> None:
    body = {
        "tracker": _text(stored, np.ones(stored.n_poses, dtype=bool)),
        "registration": {"mode": "estimate"},
    }
    url = f"/sessions/{stored.session_id}/tracker"
    h = {"Idempotency-Key": "tracker-upload-1"}
    r1 = stored.api.post(url, json=body, headers=h)
    assert r1.status_code == 201, r1.text
    reg = r1.json()["tracker_import"]["registration"]
    assert reg["source"] == "estimated" and reg["n_poses"] == stored.n_poses
    T = np.array(reg["T_world_tracker"])
    assert np.linalg.norm(se3.log(G @ se3.inv(T))[3:]) < 0.1
    r2 = stored.api.post(url, json=body, headers=h)
    assert r2.status_code == 201 and r2.json()["session"]["id"] == r1.json()["session"]["id"]


BAD = [
    # (body changes, field, line, column)
    (
        {"tracker": "pose,x,y,z,qw,qx,qy,qz\n0,1,2,abc,1,0,0,0\n"},
        "tracker line 2, column 4 (z)",
        2,
        4,
    ),
    (
        {"tracker": "pose,x,y,z,qw,qx,qy,qz\n9,1,2,3,1,0,0,0\n"},
        "tracker line 2, column 1 (pose)",
        2,
        1,
    ),
    ({"tracker": "pose,x,y,qw,qx,qy,qz\n0,1,2,1,0,0,0\n"}, "tracker line 1 (header)", 1, None),
    ({"format": {"orientation": "euler"}}, "format.euler", None, None),
    ({"format": {"match": "time"}}, "pose_times", None, None),
    ({"registration": {"mode": "given"}}, "registration.T_world_tracker", None, None),
]


@pytest.mark.parametrize(("change", "fld", "line", "column"), BAD)
def test_bad_uploads_are_problems_naming_line_and_column(
    stored: Stored, change: dict[str, Any], fld: str, line: int | None, column: int | None
) -> None:
    body = {"tracker": _text(stored, np.ones(stored.n_poses, dtype=bool)), **change}
    r = stored.api.post(f"/sessions/{stored.session_id}/tracker", json=body)
    assert r.status_code == 422, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    p = r.json()
    assert p["errors"][0]["field"] == fld, p
    assert p["detail"].startswith(fld)
    assert p.get("line") == line and p.get("column") == column


def test_unknown_fields_missing_session_and_roles(stored: Stored, backend: Backend) -> None:
    url = f"/sessions/{stored.session_id}/tracker"
    r = stored.api.post(url, json={"tracker": "x", "colour": "red"})
    assert r.status_code == 422 and "colour" in r.text
    r = stored.api.post(url, json={"tracker": "x", "format": {"units": "cm"}})
    assert r.status_code == 422 and "units" in r.text
    r = stored.api.post("/sessions/999999/tracker", json={"tracker": "x"})
    assert r.status_code == 404
    r = backend.as_("viewer").post(url, json={"tracker": "x"})
    assert r.status_code == 403


def test_openapi_types_every_field_and_declares_the_codes(backend: Backend) -> None:
    from tests.service.test_openapi_codes import _untyped_bodies

    spec = backend.client.get("/openapi.json").json()
    op = spec["paths"]["/sessions/{session_id}/tracker"]["post"]
    for code in ("201", "401", "403", "404", "409", "422", "429", "503"):
        assert code in op["responses"], code
    bad = _untyped_bodies(spec)
    assert "POST /sessions/{session_id}/tracker" not in bad, bad


# ------------------------------------------------------------ workflow tracker
def test_workflow_simulated_tracker_default_and_noisy() -> None:
    from service.workflows.devices import simulated_tracker
    from service.workflows.engine import StepFailed

    robot = thesis_robot()
    true = make_true_robot(robot, thesis_true_errors())
    sim = simulate_session(true, 30, 5, kind="end-effector")
    exact = simulated_tracker("simulated:thesis", robot)(sim.q)
    assert sim.T_world_tool is not None
    np.testing.assert_allclose(exact, sim.T_world_tool, rtol=0, atol=1e-9)
    spec = "simulated:thesis:laser-tracker,dropout=0.2,seed=4"
    noisy = simulated_tracker(spec, robot)(sim.q)
    again = simulated_tracker(spec, robot)(sim.q)
    np.testing.assert_array_equal(noisy, again)  # seeded
    lost = ~np.all(np.isfinite(noisy), axis=(1, 2))
    assert 0 < lost.sum() < 30
    dev = np.linalg.norm(noisy[~lost, :3, 3] - exact[~lost, :3, 3], axis=1)
    assert 1e-4 < dev.max() < 0.2
    for bad in (
        "simulated:other",
        "simulated:thesis:sonar",
        "simulated:thesis:laser-tracker,seed=x",
    ):
        with pytest.raises(StepFailed, match="tracker"):
            simulated_tracker(bad, robot)
