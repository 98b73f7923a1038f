"""Units of the singularity analysis on robots with prismatic actuators (kinematics/singularity.py).

The random robots of :mod:`calibration.families` mix revolute (rad) and prismatic (mm)
actuators; their ideal poses lie in a small box around a well-conditioned home, so they are
not near a singularity and must not be flagged, while walking a platform until a leg is
stretched must make the condition grow without bound and be flagged.
"""

from __future__ import annotations

import numpy as np
import pytest

from calibration.families import ideal_case, random_robot
from calibration.simulation import simulate_session, solve_legs
from kinematics import fk, se3
from kinematics import singularity as sg
from kinematics.examples import thesis_errors, thesis_robot


def _ideal_flags(seed: int) -> tuple[np.ndarray, sg.PlatformJacobian]:
    """Flags of the 90 ideal poses (closed on the true robot), its home as the reference."""
    case = ideal_case(seed)
    q = np.concatenate([case.calibration.q, case.end_effector.q])
    return sg.flag_poses(case.true, q, q_ref=random_robot(seed).home[1])


def test_condition_formula_with_prismatic_actuators() -> None:
    """Oracle: finite differences of kinematics.fk.forward, then
    kappa = cond(diag(I, L I) J diag(s)), s = 1 (revolute), L (prismatic)."""
    rr = random_robot(0)  # RRr-rPr-Rrr-rPr-rrP: revolute and prismatic actuators
    rob, q = rr.robot, rr.home[1]
    act = np.asarray(rob.actuated_mask)
    prismatic = ~np.asarray(rob.revolute_mask)[act]
    assert prismatic.any() and (~prismatic).any()
    pj = sg.platform_jacobian(rob, q)
    h = 1e-6
    n_a = int(act.sum())
    Jfd = np.zeros((6, n_a))
    c = rob.leg_end_positions(q).mean(axis=0)
    for k in range(n_a):
        qa = q[act].copy()
        qa[k] += h
        Tp = fk.forward(rob, qa[None], q[~act][None]).T_base_platform[0]
        qa[k] -= 2 * h
        Tm = fk.forward(rob, qa[None], q[~act][None]).T_base_platform[0]
        xi = se3.log(Tp @ se3.inv(Tm)) / (2 * h)
        Jfd[:3, k] = xi[:3] + np.cross(xi[3:], c)
        Jfd[3:, k] = xi[3:]
    np.testing.assert_allclose(pj.J[0], Jfd, atol=1e-5 * np.abs(Jfd).max())
    L = pj.length
    s = np.where(prismatic, L, 1.0)
    expected = np.linalg.cond(np.diag([1, 1, 1, L, L, L]) @ Jfd @ np.diag(s))
    assert pj.condition[0] == pytest.approx(expected, rel=1e-4)
    assert pj.condition[0] < 100  # a well-conditioned home (was ~4e5 with the columns / L)


@pytest.mark.parametrize("seed", [0, 24])
def test_ideal_box_poses_are_not_flagged(seed: int) -> None:
    """Seed 0 had every ideal pose flagged (kappa ~4e5 at the home); seed 24 has a
    home at kappa ~ 76, so the absolute threshold alone flags a third of its poses."""
    rr = random_robot(seed)
    flag, pj = _ideal_flags(seed)
    assert flag.mean() <= 0.05
    assert not sg.flag_poses(rr.robot, rr.home[1], q_ref=rr.home[1])[0][0]
    assert np.median(pj.condition) < 100


@pytest.mark.extended
def test_ideal_box_poses_of_every_random_robot() -> None:
    """Random robots 0-29: at most a few ideal poses per robot flagged (those where kappa
    passes ten times its home value: a singular surface close to the box)."""
    shares = []
    for seed in range(30):
        flag, _ = _ideal_flags(seed)
        shares.append(flag.mean())
    assert max(shares) <= 0.1
    assert np.mean(shares) <= 0.03


@pytest.mark.parametrize("seed", [0, 24])
def test_stretching_a_leg_is_flagged(seed: int) -> None:
    """Raise the platform from the home until the legs can no longer follow (a leg
    stretched: inverse singularity at the workspace boundary); kappa grows without bound."""
    rr = random_robot(seed)
    rob, (T0, q) = rr.robot, (rr.home[0], rr.home[1].copy())
    z, dz, conds, qs = 0.0, 5.0, [], []
    while dz > 1e-3 and z < 500.0:
        T = T0.copy()
        T[2, 3] += z + dz
        qn, ok = solve_legs(rob, T[None], q[None])
        if not ok[0]:
            dz /= 4  # bisect towards the boundary
            continue
        z, q = z + dz, qn[0]
        qs.append(q)
        conds.append(float(sg.platform_jacobian(rob, q).condition[0]))
    assert z < 500.0  # the boundary was found
    home_kappa = float(sg.platform_jacobian(rob, rr.home[1]).condition[0])
    assert conds[-1] > 100 * home_kappa
    assert np.all(np.diff(conds[-6:]) > 0)  # growing towards the boundary
    flag, _ = sg.flag_poses(rob, np.stack([rr.home[1], qs[-1]]), q_ref=rr.home[1])
    assert list(flag) == [False, True]


def test_thesis_robot_flags_unchanged_with_its_home() -> None:
    rob = thesis_robot()
    home = rob.flatten_q(thesis_errors()["home"]["joint_values"])
    q = simulate_session(rob, 90, 0).q
    absolute, _ = sg.flag_poses(rob, q)
    relative, _ = sg.flag_poses(rob, q, q_ref=home)
    assert not absolute.any() and not relative.any()


def test_bad_reference() -> None:
    rob = thesis_robot()
    home = rob.flatten_q(thesis_errors()["home"]["joint_values"])
    with pytest.raises(ValueError, match="max_ratio"):
        sg.flag_poses(rob, home, q_ref=home, max_ratio=0.5)
    with pytest.raises(ValueError, match="q_ref: shape"):
        sg.flag_poses(rob, home, q_ref=home[:4])
    T = se3.make_transform(np.eye(3), [0.0, 0.0, 260.0])  # shoulders level: singular
    q_sing, ok = solve_legs(rob, T[None], home[None])
    assert ok[0]
    with pytest.raises(ValueError, match="q_ref: singular"):
        sg.flag_poses(rob, home, q_ref=q_sing[0])
