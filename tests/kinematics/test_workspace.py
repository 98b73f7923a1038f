"""Positioning workspace: membership against full IK, volume convergence, sections, PNG."""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kinematics import ik, se3
from kinematics import workspace as ws_mod
from kinematics.examples import thesis_robot
from kinematics.robot import Dyad, Leg, Robot

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@cache
def nominal() -> Robot:
    return thesis_robot()


@cache
def limited() -> Robot:
    """Thesis robot with joint limits (yaw +-90 deg, shoulder [-30, 80] deg, elbow +-120 deg)."""
    rob = thesis_robot()
    lims: list[tuple[float, float]] = [
        (-np.pi / 2, np.pi / 2),
        (np.deg2rad(-30.0), np.deg2rad(80.0)),
        (np.deg2rad(-120.0), np.deg2rad(120.0)),
    ]
    legs = tuple(
        Leg(
            dyads=tuple(
                Dyad(d.T0, d.twist, d.actuated, (float(lims[j][0]), float(lims[j][1])))
                for j, d in enumerate(leg.dyads)
            ),
            leg_end=leg.leg_end,
            name=leg.name,
        )
        for leg in rob.legs
    )
    return rob.replace(legs=legs)


def ik_inside(robot: Robot, X: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Oracle: full IK of the pose (R, x) has at least one valid branch."""
    T = se3.make_transform(np.broadcast_to(R, (X.shape[0], 3, 3)), X)
    return np.asarray(ik.inverse(robot, T).valid.any(axis=1))


def test_home_inside_far_outside() -> None:
    X = np.array([[0.0, 0.0, 650.0], [0.0, 0.0, 3000.0], [5000.0, 0.0, 0.0], [0, 0, -2000.0]])
    inside, legs = ws_mod.inside_mask(nominal(), X, short_circuit=False)
    assert inside.tolist() == [True, False, False, False]
    assert legs[0].all() and not legs[1].any()


@pytest.mark.parametrize("robot_name", ["nominal", "limited"])
def test_membership_matches_full_ik(robot_name: str) -> None:
    robot = nominal() if robot_name == "nominal" else limited()
    rng = np.random.default_rng(7)
    R = Rotation.from_rotvec([0.1, -0.2, 0.15]).as_matrix()
    lo, hi = ws_mod.default_bounds(robot, R)
    X = lo + (hi - lo) * rng.random((20_000, 3))
    inside, _ = ws_mod.inside_mask(robot, X, R)
    ref = ik_inside(robot, X, R)
    assert 0.05 < ref.mean() < 0.95  # both classes present
    assert (inside == ref).all()


def test_limits_shrink_workspace_and_default_box_contains_it() -> None:
    a = ws_mod.positioning_workspace(nominal(), n_samples=100_000, seed=1)
    b = ws_mod.positioning_workspace(limited(), n_samples=100_000, seed=1)
    assert 0 < b.volume < a.volume
    # sampling a 40 % larger box finds nothing outside the default box
    lo, hi = ws_mod.default_bounds(nominal())
    c = lo - 0.2 * (hi - lo)
    big = ws_mod.positioning_workspace(
        nominal(), n_samples=100_000, bounds=[c, hi + 0.2 * (hi - lo)], seed=2
    )
    pts = big.inside_points
    assert pts.shape[0] > 0
    assert ((pts >= lo) & (pts <= hi)).all()
    assert big.volume_stderr is not None and a.volume_stderr is not None
    assert abs(big.volume - a.volume) < 4 * np.hypot(big.volume_stderr, a.volume_stderr)


def test_volume_converges_between_seeds_and_grid() -> None:
    a = ws_mod.positioning_workspace(nominal(), n_samples=200_000, seed=10)
    b = ws_mod.positioning_workspace(nominal(), n_samples=200_000, seed=11)
    assert a.volume_stderr is not None and b.volume_stderr is not None
    se = float(np.hypot(a.volume_stderr, b.volume_stderr))
    assert a.volume != b.volume
    assert abs(a.volume - b.volume) < 4 * se
    assert se / a.volume < 0.01
    g = ws_mod.positioning_workspace(nominal(), sampling="grid", n_samples=200_000)
    assert g.volume_stderr is None
    # cell-centred grid (midpoint rule): agrees to the discretisation error of the boundary
    assert abs(g.volume - a.volume) / a.volume < 0.01


def test_sections_consistent_with_3d_grid() -> None:
    rob = limited()
    lo, hi = ws_mod.default_bounds(rob)
    ws = ws_mod.positioning_workspace(rob, sampling="grid", grid_shape=(41, 37, 25), per_leg=True)
    assert (ws.inside == ws.leg_inside.all(axis=1)).all()
    grid = ws.points.reshape(41, 37, 25, 3)
    inside = ws.inside.reshape(41, 37, 25)
    for k in (5, 12, 18):
        z = float(grid[0, 0, k, 2])
        sec = ws_mod.section(rob, z, n_xy=(41, 37))
        assert np.allclose(sec.x, grid[:, 0, k, 0]) and np.allclose(sec.y, grid[0, :, k, 1])
        assert (sec.inside == inside[:, :, k]).all()
        xy = ws.section(z)
        assert xy.shape[0] == int(inside[:, :, k].sum())
        for i in range(3):
            leg_xy = ws.leg_section(i, z)
            assert leg_xy.shape[0] == int(sec.leg_inside[:, :, i].sum()) >= xy.shape[0]
        expected = grid[:, :, k, :2][inside[:, :, k]]
        assert np.allclose(np.sort(xy, axis=0), np.sort(expected, axis=0))
    assert sec.area == pytest.approx(
        inside[:, :, 18].sum() * (hi[0] - lo[0]) / 41 * (hi[1] - lo[1]) / 37
    )


def test_per_leg_workspace_contains_intersection() -> None:
    fast = ws_mod.positioning_workspace(nominal(), n_samples=50_000)
    with pytest.raises(ValueError, match=r"^per_leg:"):
        fast.leg_section(0, 300.0)
    ws = ws_mod.positioning_workspace(nominal(), n_samples=50_000, per_leg=True)
    assert (ws.inside == fast.inside).all()
    for i in range(3):
        assert ws.leg_inside[:, i].sum() > ws.inside.sum()
    assert (ws.inside == ws.leg_inside.all(axis=1)).all()


def test_numerical_legs_workspace_small() -> None:
    # a calibrated-like robot without closed form: shift leg 0's second frame by 1 mm
    rob = nominal()
    leg = rob.legs[0]
    d1 = leg.dyads[1]
    T = d1.T0.copy()
    T[0, 3] += 1.0
    legs = (
        Leg((leg.dyads[0], Dyad(T, d1.twist, d1.actuated), leg.dyads[2]), leg.leg_end),
        *rob.legs[1:],
    )
    cal = rob.replace(legs=legs)
    assert ik.leg_method(cal, 0)[0] == "numerical"
    X = np.array([[0.0, 0.0, 650.0], [0.0, 0.0, 3000.0], [100.0, -50.0, 500.0]])
    inside, _ = ws_mod.inside_mask(cal, X)
    assert inside.tolist() == [True, False, True]


def test_render_png_signature() -> None:
    ws = ws_mod.positioning_workspace(nominal(), n_samples=20_000)
    png = ws_mod.render_png(ws, section_z=[200.0, 500.0], max_points=2000, dpi=50)
    assert png.startswith(PNG_SIGNATURE)
    assert len(png) > 1000
    assert ws_mod.render_png(ws, dpi=40).startswith(PNG_SIGNATURE)
    legs = ws_mod.positioning_workspace(limited(), n_samples=20_000, per_leg=True)
    assert ws_mod.render_png(legs, dpi=40).startswith(PNG_SIGNATURE)
    with pytest.raises(ValueError, match=r"^section_z:"):
        ws_mod.render_png(ws, section_z=[np.nan])


def test_bad_inputs_name_argument() -> None:
    rob = nominal()
    with pytest.raises(ValueError, match=r"^R_base_platform: not a rotation"):
        ws_mod.positioning_workspace(rob, np.diag([1.0, 1.0, 2.0]))
    with pytest.raises(ValueError, match=r"^R_base_platform: shape"):
        ws_mod.positioning_workspace(rob, np.eye(4))
    with pytest.raises(ValueError, match=r"^bounds: shape"):
        ws_mod.positioning_workspace(rob, bounds=[0, 1])
    with pytest.raises(ValueError, match=r"^bounds: empty box"):
        ws_mod.positioning_workspace(rob, bounds=[[0, 0, 0], [1, -1, 1]])
    with pytest.raises(ValueError, match=r"^sampling:"):
        ws_mod.positioning_workspace(rob, sampling="sobol")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"^n_samples:"):
        ws_mod.positioning_workspace(rob, n_samples=0)
    with pytest.raises(ValueError, match=r"^positions: shape"):
        ws_mod.inside_mask(rob, np.zeros((3, 2)))
    with pytest.raises(ValueError, match=r"^robot:"):
        ws_mod.positioning_workspace("robot")  # type: ignore[arg-type]


def test_default_bounds_contain_prismatic_workspace() -> None:
    from tests.kinematics.test_ik import prismatic  # the R-R-P-S test robot

    rob = prismatic()
    lo, hi = ws_mod.default_bounds(rob)
    span = hi - lo
    big = ws_mod.positioning_workspace(
        rob, n_samples=600, bounds=[lo - 0.3 * span, hi + 0.3 * span], seed=3
    )
    pts = big.inside_points
    assert pts.shape[0] > 5
    assert ((pts >= lo) & (pts <= hi)).all()
