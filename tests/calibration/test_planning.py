"""Tests of the pose planning (calibration/planning.py, issue 8 goal 3).

Goal 3 asks for 20 planned poses at least as good on held-out poses as 50
random ones. Protocol (docs/beyond-thesis.md section 3): each design is one
end-effector session, passive encoders + CMM tool pose at every pose; the
random poses are the scenario's (:func:`calibration.simulation.sample_poses`,
scenario box), the planned ones are chosen from candidates in a box twice as
wide, the held-out poses are scenario poses.

The goal is *not* reachable: the continuous relaxation of the I criterion
bounds the predicted held-out RMS of every 20-pose design from above, and that
bound is above the prediction for 50 random poses
(``test_goal3_relaxation_bound_above_random_50``). What planning does achieve
is asserted: planned 20 clearly beat random 20, predicted and in
re-calibrations, and stay within 20 % of random 50. The predicted RMS is the
covariance of calibration/uncertainty.py, validated by its Monte-Carlo test.
"""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest
from scipy.optimize import minimize

from calibration import integrated as ig
from calibration import planning as pl
from calibration import simulation as sim
from calibration.api import calibrate
from kinematics import fk
from kinematics.examples import thesis_robot
from kinematics.robot import Robot
from kinematics.singularity import flag_poses, platform_jacobian

N_CAND = 300
FULL = sim.NoiseModel(
    passive=sim.Noise("uniform", 0.002),
    cmm_position=sim.Noise("uniform", 1.0),
    cmm_orientation=sim.Noise("uniform", 0.001),
)


@cache
def _setup() -> tuple[Robot, pl.Candidates, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Candidates, and 300 scenario-box poses (the random designs), in one reduced basis."""
    nom = thesis_robot()
    c = pl.candidates(nom, N_CAND, 5, n_reference=100)
    T_box, q_box = sim.sample_poses(nom, 300, 11)
    both = pl.Candidates(
        np.concatenate([c.T_base_platform, T_box]),
        np.concatenate([c.q, q_box]),
        np.zeros(N_CAND + 300),
        0,
        c.reference_q,
    )
    Jr, info, W, _, _ = pl.design_matrices(nom, both)
    return nom, c, Jr[:N_CAND], info[:N_CAND], info[N_CAND:], W


@cache
def _plan(criterion: str, k: int) -> pl.Plan:
    nom, c, *_ = _setup()
    return pl.plan(nom, c, k, criterion=criterion)  # type: ignore[arg-type]


def _random(info: np.ndarray, W: np.ndarray, k: int, n: int = 40) -> float:
    rng = np.random.default_rng(0)
    draws = [rng.choice(len(info), k, replace=False) for _ in range(n)]
    return float(np.mean([pl.predicted_rms(info, W, idx) for idx in draws]))


def test_candidates_inside_workspace_away_from_singularities() -> None:
    nom, c, *_ = _setup()
    assert c.n == N_CAND and c.dropped > 0
    assert c.reference_q is not None and c.reference_q.shape == (100, nom.n_joints)
    assert np.all(c.condition < 100)
    flag, _ = flag_poses(nom, c.q)
    assert not flag.any()
    np.testing.assert_allclose(platform_jacobian(nom, c.q).condition, c.condition, rtol=1e-9)
    # closed configurations of the nominal robot, within the joint limits and the wide box
    cl = ig.closure(nom, c.q)
    assert cl.ok.all()
    np.testing.assert_allclose(cl.T_base_platform, c.T_base_platform, atol=1e-6)
    assert np.all((c.q >= nom.limits[:, 0]) & (c.q <= nom.limits[:, 1]))
    # wider than the scenario box: the planner may use the extremes
    z = c.T_base_platform[:, 2, 3]
    assert z.max() - z.min() > 2 * 60.0


def test_design_matrices_match_the_planning_information() -> None:
    nom, c, _, info, _, W = _setup()
    Jr2, B = pl.information(nom, c.q)
    # same information up to the choice of basis: compare the invariant predicted RMS
    _, info2, W2, _, _ = pl.design_matrices(nom, c)
    idx = np.arange(0, N_CAND, 7)
    assert pl.predicted_rms(info, W, idx) == pytest.approx(
        pl.predicted_rms(info2, W2, idx), rel=1e-6
    )
    assert Jr2.shape[-1] == B.shape[1] == info.shape[-1]


@pytest.mark.parametrize("criterion", ["I", "D"])
def test_relaxation_matches_scipy(criterion: str) -> None:
    """The multiplicative algorithm reaches the optimum scipy's SLSQP finds on 25 candidates."""
    _, _, _, info, _, W = _setup()
    sub = info[:25]
    k = 20
    Wc = W if criterion == "I" else None
    w, bound, gap = pl.relaxation(sub, k, criterion, Wc, tol=1e-6, max_iter=20_000)  # type: ignore[arg-type]
    assert gap < 1 + 1e-5 and abs(w.sum() - 1) < 1e-12 and np.all(w >= 0)

    def f(x: np.ndarray) -> float:
        return -pl._score(k * np.einsum("m,mkl->kl", x, sub), criterion, Wc)  # type: ignore[arg-type]

    res = minimize(
        f,
        np.full(25, 1 / 25),
        method="SLSQP",
        bounds=[(0, 1)] * 25,
        constraints=[{"type": "eq", "fun": lambda x: x.sum() - 1}],
        options={"maxiter": 500, "ftol": 1e-12},
    )
    assert -res.fun <= bound + 1e-9 * abs(bound)  # the bound bounds scipy's optimum
    assert bound == pytest.approx(-res.fun, rel=1e-4)


@pytest.mark.parametrize("criterion", ["I", "D"])
def test_plans_respect_the_relaxation_bound(criterion: str) -> None:
    _, _, _, info, _, W = _setup()
    p = _plan(criterion, 20)
    Wc = W if criterion == "I" else None
    score = pl._score(info[p.indices].sum(axis=0), criterion, Wc)  # type: ignore[arg-type]
    assert score <= p.bound + 1e-9 * abs(p.bound)
    assert score == pytest.approx(p.value, rel=1e-6)
    rng = np.random.default_rng(2)
    for _ in range(20):
        idx = rng.choice(N_CAND, 20, replace=False)
        assert pl._score(info[idx].sum(axis=0), criterion, Wc) <= p.bound  # type: ignore[arg-type]
    # the exact design is close to the bound (within 10 % in RMS for I)
    if criterion == "I":
        assert np.sqrt(-score) <= 1.1 * np.sqrt(-p.bound)


@pytest.mark.parametrize("criterion", ["I", "D"])
def test_planned_20_beat_random_20(criterion: str) -> None:
    _, _, _, info, info_box, W = _setup()
    p = _plan(criterion, 20)
    assert len(set(p.indices.tolist())) == 20
    rms = pl.predicted_rms(info, W, p.indices)
    assert rms == pytest.approx(p.predicted_rms_mm, rel=1e-6)
    assert rms < 0.85 * _random(info_box, W, 20)  # the scenario's random poses
    assert rms < 0.9 * _random(info, W, 20)  # random from the same candidates


def test_planned_20_within_20_percent_of_random_50() -> None:
    _, _, _, info, info_box, W = _setup()
    rms = pl.predicted_rms(info, W, _plan("I", 20).indices)
    r50 = _random(info_box, W, 50)
    assert r50 < rms <= 1.2 * r50


def test_goal3_relaxation_bound_above_random_50() -> None:
    """No 20 poses of the candidates reach 50 random scenario poses (predicted held-out RMS)."""
    _, _, _, info, info_box, W = _setup()
    _, bound, _ = pl.relaxation(info, 20, "I", W)
    floor = np.sqrt(-bound)  # lower bound of the predicted RMS of every 20-pose design
    assert floor > _random(info_box, W, 50)
    # the offset floor of one location parameter, 3 sigma^2 / 20, is weaker
    assert floor > np.sqrt(3 * (1 / 3) / 20)
    # and the bound falls with k as it must: 50 planned poses beat 50 random ones
    _, b50, _ = pl.relaxation(info, 50, "I", W)
    assert np.sqrt(-b50) < _random(info_box, W, 50)


def test_greedy_gains_are_the_rank_one_updates() -> None:
    _, _, Jr, info, _, W = _setup()
    M = info[:40].sum(axis=0)
    Minv = np.linalg.inv(M)
    for criterion, Wc in (("D", None), ("I", W), ("A", None)):
        g = pl._gains(Minv, Jr[40:45], criterion, Wc)  # type: ignore[arg-type]
        direct = [
            pl._score(M + info[40 + j], criterion, Wc) - pl._score(M, criterion, Wc)  # type: ignore[arg-type]
            for j in range(5)
        ]
        np.testing.assert_allclose(g, direct, rtol=1e-6)


def test_exchange_optimality_d() -> None:
    _, _, _, info, _, _ = _setup()
    p = _plan("D", 20)
    ld = np.linalg.slogdet(info[p.indices].sum(axis=0))[1]
    rng = np.random.default_rng(1)
    for _ in range(30):
        t = p.indices.copy()
        t[rng.integers(20)] = rng.integers(N_CAND)
        if len(set(t.tolist())) == 20:
            assert np.linalg.slogdet(info[t].sum(axis=0))[1] <= ld + 1e-9


def _heldout(robot: Robot, true: Robot, ho: object) -> float:
    T_true = true.T_world_base @ ho.meta["T_base_platform_true"] @ true.T_platform_tool  # type: ignore[attr-defined]
    act = robot.actuated_mask
    q = ho.q  # type: ignore[attr-defined]
    res = fk.forward(robot, q[:, act], q[:, ~act])
    T = robot.T_world_base @ res.T_base_platform @ robot.T_platform_tool
    return float(np.mean(np.linalg.norm(T[:, :3, 3] - T_true[:, :3, 3], axis=1)))


@pytest.mark.extended  # a paired study (bench/beyond_thesis.py runs 40 draws)
def test_recalibration_planned_20_beat_random_20() -> None:
    """Integrated re-calibrations on the true robot (6 paired noise draws and held-out sets).

    bench/beyond_thesis.py (40 draws, docs/beyond-thesis.md section 3): planned 20 (I)
    0.33 mm, random 20 0.45 mm, random 50 0.27 mm; the per-draw difference planned -
    random 20 is about -0.12 +- 0.1 mm, so 6 draws give a margin of about 3 standard errors.
    """
    nom, *_ = _setup()
    true = sim.make_true_robot(nom, sim.thesis_true_errors())
    p = _plan("I", 20)
    diffs = []
    for r in range(6):
        ho = sim.simulate_session(true, 40, 5000 + r, kind="end-effector", noise=FULL)
        sp = pl.session_at(true, p.q, 500 + r, noise=FULL)
        # the true robot reaches most planned poses (3 % of the candidates are out of its
        # reach although 16 robots with 3 x the table errors reach them; skipped)
        assert sp.n_poses >= 17
        sr = sim.simulate_session(true, 20, 600 + r, kind="end-effector", noise=FULL)
        e_p = _heldout(calibrate(nom, [sp], "integrated").robot, true, ho)
        e_r = _heldout(calibrate(nom, [sr], "integrated").robot, true, ho)
        diffs.append(e_p - e_r)
    assert np.mean(diffs) < 0


def test_session_at_planned_poses() -> None:
    nom, c, *_ = _setup()
    true = sim.make_true_robot(nom, sim.thesis_true_errors())
    s = pl.session_at(true, c.q[:10], seed=3)
    assert s.kind == "end-effector" and s.T_world_tool is not None
    reached = [i for i in range(10) if i not in s.meta["unreachable"]]
    assert s.n_poses == len(reached) >= 8
    act = nom.actuated_mask
    np.testing.assert_array_equal(s.q[:, act], c.q[reached][:, act])  # commands as planned
    cl = ig.closure(true, s.meta["q_true"])
    np.testing.assert_allclose(cl.T_base_platform, s.meta["T_base_platform_true"], atol=1e-8)
    doc = _plan("I", 20).to_document(nom)
    assert doc["format"] == "parcal.poses/1" and len(doc["T_base_platform"]) == 20
    assert doc["plan"]["criterion"] == "I" and doc["plan"]["predicted_rms_mm"] > 0


def test_bad_input() -> None:
    nom, c, *_ = _setup()
    with pytest.raises(ValueError, match="poses"):
        pl.plan(nom, c, 0)
    with pytest.raises(ValueError, match="poses"):
        pl.plan(nom, c, c.n + 1)
    with pytest.raises(ValueError, match="criterion"):
        pl.plan(nom, c, 5, criterion="Z")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="candidates"):
        pl.candidates(nom, 0, 1)
    with pytest.raises(ValueError, match="n_reference"):
        pl.candidates(nom, 5, 1, n_reference=0)
    with pytest.raises(ValueError, match="candidates"):
        # a box far outside the workspace: nothing reachable
        pl.candidates(
            nom,
            5,
            1,
            ranges=sim.PoseRanges((5000.0, 5000.0, 5000.0), (0.1, 0.1, 0.1)),
            max_rounds=2,
        )


def test_candidates_and_plan_report_their_progress() -> None:
    """``parcal plan``'s progress bar: every stage reported, counts rising to their totals."""
    nom = thesis_robot()
    seen: list[tuple[str, int, int]] = []

    def tell(stage: str, done: int, total: int) -> None:
        seen.append((stage, done, total))

    c = pl.candidates(nom, 30, 5, n_reference=20, margin_models=2, progress=tell)
    p = pl.plan(nom, c, 6, progress=tell)
    assert p.indices.shape == (6,)
    found = [(d, t) for s, d, t in seen if s == "candidates"]
    assert seen[0][0] == "candidates" and found[-1] == (30, 30)
    for stage in ("information", "greedy", "relaxation", "exchange"):
        rows = [(d, t) for s, d, t in seen if s == stage]
        assert rows, stage
        assert [d for d, _ in rows] == sorted(d for d, _ in rows)  # never goes back
        assert rows[-1][0] == rows[-1][1] or stage == "information"
    assert [d for s, d, _ in seen if s == "greedy"] == list(range(1, 7))
