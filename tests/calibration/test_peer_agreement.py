"""parcal and the vectorised peers of ``bench/peers`` reach the same calibration.

``bench/speed_vs_peers.py`` times :func:`calibration.api.calibrate` against the
peers and claims the same results; this checks the claim on small cases: the
held-out predictions (passive joints from the actuated ones, tool poses from the
platform poses) of the two calibrated models agree to round-off, and both beat
the nominal model by orders of magnitude (so that agreeing is not trivial).
"""

from __future__ import annotations

from functools import cache
from typing import Any

import numpy as np
import pytest

from bench.peers.end_effector import end_effector
from bench.peers.linear import linear_distance, linear_residue
from bench.peers.nonlinear import nonlinear, nonlinear_least_squares
from bench.speed_vs_peers import held_out_passive
from calibration.api import calibrate
from calibration.session import Session
from calibration.simulation import (
    Noise,
    NoiseModel,
    make_true_robot,
    simulate_session,
    thesis_true_errors,
)
from kinematics.examples import thesis_robot
from kinematics.robot import Robot

ENCODERS = NoiseModel(passive=Noise("uniform", 0.002))


@cache
def _robots() -> tuple[Robot, Robot, Session]:
    nominal = thesis_robot()
    true = make_true_robot(nominal, thesis_true_errors())
    return nominal, true, simulate_session(true, 40, seed=99)


def _agree(res: Any, peer: Robot, held: Session, nominal: Robot) -> float:
    truth = held.meta["q_true"][:, nominal.passive_mask]
    a, b = held_out_passive(res.robot, held.q), held_out_passive(peer, held.q)
    before = float(np.abs(held_out_passive(nominal, held.q) - truth).max())
    after = float(np.abs(a - truth).max())
    assert after < 0.1 * before, (before, after)
    return float(np.abs(a - b).max())


@pytest.mark.parametrize(
    ("method", "peer", "poses"),
    [("linear-distance", linear_distance, 30), ("linear-residue", linear_residue, 40)],
)
def test_linear_models_agree_with_the_peer_when_converged(
    method: str, peer: Any, poses: int
) -> None:
    nominal, true, held = _robots()
    sess = simulate_session(true, poses, seed=7, noise=ENCODERS)
    opt = {"ftol": 1e-12, "max_iterations": 60}
    res = calibrate(nominal, [sess], method, opt)
    assert _agree(res, peer(nominal, sess.q, **opt).robot, held, nominal) <= 1e-8


@pytest.mark.parametrize("peer", [nonlinear, nonlinear_least_squares])
def test_nonlinear_agrees_with_the_peers_on_ideal_data(peer: Any) -> None:
    nominal, true, held = _robots()
    sess = simulate_session(true, 30, seed=7)
    res = calibrate(nominal, [sess], "nonlinear")
    assert _agree(res, peer(nominal, sess.q).robot, held, nominal) <= 1e-9


def test_nonlinear_is_the_plain_gauss_newton_solution_on_noisy_data() -> None:
    """Issue 14, item 2: on noisy data the nonlinear model gives the plain Gauss-Newton
    solution of its own model (the cost minimised among the models of the nominal
    leg-end perimeter). Minimising off the scale direction and scaling afterwards, as
    parcal did, ended 8.8e-4 rad away in its predictions and 10 % worse held out."""
    nominal, true, held = _robots()
    sess = simulate_session(true, 40, seed=7, noise=ENCODERS)
    res = calibrate(nominal, [sess], "nonlinear")
    peer = nonlinear(nominal, sess.q).robot
    truth = held.meta["q_true"][:, nominal.passive_mask]
    a, b = held_out_passive(res.robot, held.q), held_out_passive(peer, held.q)
    ours, theirs = (float(np.sqrt(np.mean((m - truth) ** 2))) for m in (a, b))
    assert ours <= 1.1 * theirs, (ours, theirs)
    # the same point: predictions within the solvers' stopping tolerance (ftol 1e-12)
    assert np.abs(a - b).max() <= 1e-3 * theirs, (np.abs(a - b).max(), theirs)
    assert abs(res.robot.distances.sum() - peer.distances.sum()) < 1e-9
    assert res.diagnostics["status"] == "converged"


def test_end_effector_agrees_with_the_peer_on_noisy_tool_poses() -> None:
    nominal, true, _ = _robots()
    noise = NoiseModel(cmm_position=Noise("uniform", 0.05), cmm_orientation=Noise("uniform", 1e-4))
    sess = simulate_session(
        true, 20, seed=7, kind="end-effector", noise=noise, known_platform_poses=True
    )
    held = simulate_session(true, 30, seed=99, kind="end-effector", known_platform_poses=True)
    assert sess.T_base_platform is not None and sess.T_world_tool is not None
    assert held.T_base_platform is not None and held.T_world_tool is not None
    res = calibrate(nominal, [sess], "end-effector")
    Twb, Tae, _ = end_effector(
        nominal.T_world_base, nominal.T_platform_tool, sess.T_base_platform, sess.T_world_tool
    )
    a = res.robot.T_world_base @ held.T_base_platform @ res.robot.T_platform_tool
    b = Twb @ held.T_base_platform @ Tae
    nom = nominal.T_world_base @ held.T_base_platform @ nominal.T_platform_tool
    err = np.abs(a - held.T_world_tool).max()
    assert err < 0.1 * np.abs(nom - held.T_world_tool).max()
    assert np.abs(a - b).max() <= 1e-9
