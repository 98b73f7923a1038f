"""Tests of the pose planning (calibration/planning.py, issue 8 goal 3).

Goal 3 asks for 20 planned poses at least as good as 50 random ones on
held-out poses. That is *not* reached (docs/beyond-thesis.md): every CMM pose
measures the tool-position offset (T_{B0,B} translation) with the same noise,
so no choice of 20 poses pins it better than sigma / sqrt(20). These tests
assert what planning does achieve, measured by the predicted held-out RMS
tool-position error (the covariance of calibration/uncertainty.py, which the
Monte-Carlo test validates): planned 20 clearly beat random 20, and planned 40
match random 50. A regression of the planner makes them fail.
"""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest

from calibration import integrated as ig
from calibration import planning as pl
from calibration.simulation import make_true_robot, sample_poses, thesis_true_errors
from calibration.uncertainty import tool_jacobian
from kinematics.examples import thesis_robot
from kinematics.robot import Robot
from kinematics.singularity import platform_jacobian


@cache
def _setup() -> tuple[Robot, pl.Candidates, np.ndarray, np.ndarray, np.ndarray]:
    nom = thesis_robot()
    c = pl.candidates(nom, 300, 5)
    Jr, B = pl.information(nom, c.q)
    info = np.einsum("mrk,mrl->mkl", Jr, Jr)
    _, qh = sample_poses(nom, 100, 1001)
    _, G, _ = tool_jacobian(nom, ig.layout_for(nom), qh)
    GB = G @ B
    W = np.einsum("mck,mcl->kl", GB, GB) / len(qh)
    return nom, c, info, W, B


def _rms(idx: np.ndarray) -> float:
    """Predicted RMS held-out tool-position error (mm) of a design."""
    _, _, info, W, _ = _setup()
    return float(np.sqrt(np.trace(W @ np.linalg.inv(info[idx].sum(axis=0)))))


def _random(k: int, n: int = 20) -> float:
    _, c, _, _, _ = _setup()
    rng = np.random.default_rng(0)
    return float(np.mean([_rms(rng.choice(c.n, k, replace=False)) for _ in range(n)]))


def test_candidates_avoid_singularities() -> None:
    nom, c, _, _, _ = _setup()
    assert c.n == 300
    assert np.all(c.condition < 100)
    np.testing.assert_allclose(platform_jacobian(nom, c.q).condition, c.condition, rtol=1e-9)


@pytest.mark.parametrize("criterion", ["D", "I"])
def test_planned_20_beat_random_20(criterion: str) -> None:
    nom, c, _, _, _ = _setup()
    p = pl.plan(nom, c, 20, criterion=criterion)  # type: ignore[arg-type]
    assert len(set(p.indices.tolist())) == 20
    assert _rms(p.indices) < 0.85 * _random(20)


def test_planned_40_match_random_50() -> None:
    nom, c, _, _, _ = _setup()
    p = pl.plan(nom, c, 40, criterion="D")
    assert _rms(p.indices) <= _random(50)


def test_d_criterion_value_is_the_log_determinant() -> None:
    nom, c, info, _, _ = _setup()
    p = pl.plan(nom, c, 20, criterion="D")
    sign, ld = np.linalg.slogdet(info[p.indices].sum(axis=0))
    assert sign > 0 and p.value == pytest.approx(ld, rel=1e-6)
    # exchange optimality: no single swap improves it
    rng = np.random.default_rng(1)
    for _ in range(30):
        t = p.indices.copy()
        t[rng.integers(20)] = rng.integers(c.n)
        if len(set(t.tolist())) == 20:
            assert np.linalg.slogdet(info[t].sum(axis=0))[1] <= ld + 1e-9
    # the greedy gain formula is the determinant lemma
    Minv = np.linalg.inv(info[p.indices[:10]].sum(axis=0))
    Jr, _ = pl.information(nom, c.q)
    Jr = Jr[:5]
    g = pl._gains(Minv, Jr, "D", None)
    M = info[p.indices[:10]].sum(axis=0)
    direct = [np.linalg.slogdet(M + Jr[k].T @ Jr[k])[1] - np.linalg.slogdet(M)[1] for k in range(5)]
    np.testing.assert_allclose(g, direct, rtol=1e-6)


def test_session_at_planned_poses() -> None:
    nom, c, _, _, _ = _setup()
    true = make_true_robot(nom, thesis_true_errors())
    s = pl.session_at(true, c.q[:10], seed=3)
    assert s.kind == "end-effector" and s.T_world_tool is not None
    assert s.meta["unreachable"] == [] and s.n_poses == 10
    act = nom.actuated_mask
    np.testing.assert_array_equal(s.q[:, act], c.q[:10][:, act])  # commands executed as planned
    cl = ig.closure(true, s.meta["q_true"])
    np.testing.assert_allclose(cl.T_base_platform, s.meta["T_base_platform_true"], atol=1e-8)
    doc = pl.plan(nom, c, 5).to_document(nom)
    assert doc["format"] == "parcal.poses/1" and len(doc["T_base_platform"]) == 5


def test_bad_input() -> None:
    nom, c, _, _, _ = _setup()
    with pytest.raises(ValueError, match="poses"):
        pl.plan(nom, c, 0)
    with pytest.raises(ValueError, match="poses"):
        pl.plan(nom, c, c.n + 1)
    with pytest.raises(ValueError, match="criterion"):
        pl.plan(nom, c, 5, criterion="Z")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="candidates"):
        pl.candidates(nom, 0, 1)
