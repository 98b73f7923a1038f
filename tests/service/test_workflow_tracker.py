"""The reconfiguration workflow with a noisy, lossy simulated tracker (issue 14 item 4).

With the laser-tracker preset the held-out tool error after calibration is at the
tracker's noise level. Lost poses come back from the simulated tracker as NaN; the
collect step leaves them out of the stored end-effector sessions, says which were
lost, and fails the step with a clear reason when fewer than 3 poses are left.
"""

from __future__ import annotations

import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from service.settings import Settings


@pytest.fixture
def wf_db(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    from service.app import create_app
    from service.db import upgrade
    from tests.service.test_workflows import ADMIN as WF_ADMIN

    settings = Settings(
        data_dir=tmp_path_factory.mktemp("wf-dropouts"),
        bootstrap_token=WF_ADMIN,
        log_level="WARNING",
    )
    upgrade(settings)
    app = create_app(settings)
    try:
        yield app.state.db
    finally:
        app.state.db.dispose()


def _run_with(db: Any, tracker: str) -> dict[str, Any]:
    from clients.api.demo import controller_sim
    from tests.service.test_workflows import _body, _new, _robot, _run, _view

    with tempfile.TemporaryDirectory(prefix="pct-") as d, controller_sim(Path(d) / "c.sock") as h:
        wid = _new(db, _body(_robot(db), h, tracker=tracker))
        _run(db, wid)
        view: dict[str, Any] = _view(db, wid)
    return view


def test_a_noisy_laser_tracker_calibrates_to_its_noise_level(wf_db: Any) -> None:
    v = _run_with(wf_db, "simulated:thesis:laser-tracker,dropout=0,seed=2")
    assert v["status"] == "succeeded", v
    acc = v["result"]["accuracy"]
    before = acc["before"]["tool_position_deviation_mm"]["rms"]
    after = acc["after"]["tool_position_deviation_mm"]["rms"]
    assert before > 1.0
    # the noise-free tracker gets below 1e-3 * before (test_workflows); with ~10 um and
    # ~1e-4 rad of tracker noise on 5 end-effector poses the held-out error is tens of um
    assert 1e-3 * before < after < 0.2
    collect = {st["name"]: st for st in v["steps"]}["collect"]["output"]
    assert collect["n_poses"]["end_effector"] == 5
    assert collect["tracker_dropouts"] == {"end_effector": [], "validation": []}


def test_lost_poses_are_left_out_and_listed(wf_db: Any) -> None:
    v = _run_with(wf_db, "simulated:thesis:laser-tracker,dropout=0.3,seed=4")
    steps = {st["name"]: st for st in v["steps"]}
    collect = steps["collect"]["output"]
    planned = {p: len(steps["plan"]["output"][p]) for p in ("end_effector", "validation")}
    lost = collect["tracker_dropouts"]
    assert sum(len(x) for x in lost.values()) > 0, "seed 4 at 30 % loses some pose"
    for part, n in planned.items():
        assert all(0 <= i < n for i in lost[part])
        assert collect["n_poses"][part] == n - len(lost[part])
    assert collect["n_poses"]["calibration"] == len(steps["plan"]["output"]["calibration"])
    assert v["status"] == "succeeded", v


def test_a_tracker_that_sees_too_few_poses_fails_the_collect_step(wf_db: Any) -> None:
    v = _run_with(wf_db, "simulated:thesis:laser-tracker,dropout=0.97,seed=1")
    steps = {st["name"]: st for st in v["steps"]}
    assert steps["collect"]["status"] == "failed"
    assert "the tracker saw" in steps["collect"]["error"]
    assert "at least 3 are needed" in steps["collect"]["error"]
