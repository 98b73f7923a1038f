"""The simulated tracker's noise: per axis of the line of sight, growing with the distance;
orientation noise; dropouts; the simulator's default unchanged."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from calibration.simulation import NoiseModel, make_true_robot, simulate_session, thesis_true_errors
from calibration.tracker import PRESETS, TrackerNoise
from kinematics import se3
from kinematics.examples import thesis_robot


def _poses_at(distance_mm: float, n: int, head: np.ndarray) -> np.ndarray:
    """n identical tool poses ``distance_mm`` from the head along +x of B0, turned."""
    T = np.broadcast_to(se3.exp(np.array([0.0, 0.0, 0.0, 0.3, -0.2, 1.0])), (n, 4, 4)).copy()
    T[:, :3, 3] = head + np.array([distance_mm, 0.0, 0.0])
    return T


def test_an_exact_tracker_draws_nothing_and_changes_nothing() -> None:
    T = _poses_at(2000.0, 5, np.zeros(3))
    rng = np.random.default_rng(1)
    out = TrackerNoise().measure(T, rng)
    np.testing.assert_array_equal(out, T)
    assert rng.uniform() == np.random.default_rng(1).uniform()
    assert str(TrackerNoise()) == "none" and TrackerNoise.parse("none").exact


@pytest.mark.parametrize("distance_m", [2.0, 10.0])
def test_noise_along_and_across_the_beam_grows_with_the_distance(distance_m: float) -> None:
    noise = replace(PRESETS["laser-tracker"], dropout=0.0)
    head = np.asarray(noise.position)
    n = 40_000
    T = _poses_at(distance_m * 1000.0, n, head)
    out = noise.measure(T, np.random.default_rng(7))
    d = out[:, :3, 3] - T[:, :3, 3]  # the beam is along x here
    sr = noise.radial[0] + noise.radial[1] * distance_m
    st = noise.transverse[0] + noise.transverse[1] * distance_m
    # the sample standard deviations of 40,000 draws are within 2 % of sigma
    np.testing.assert_allclose(d.std(axis=0), [sr, st, st], rtol=0.02)
    assert abs(np.corrcoef(d[:, 1], d[:, 2])[0, 1]) < 0.03
    # orientation noise about the tool axes, sigma per axis
    from scipy.spatial.transform import Rotation

    dR = np.einsum("pji,pjk->pik", T[:, :3, :3], out[:, :3, :3])  # R^T R_measured
    w = Rotation.from_matrix(dR).as_rotvec()
    np.testing.assert_allclose(w.std(axis=0), noise.orientation, rtol=0.02)


def test_transverse_spec_is_15_um_plus_6_um_per_m_as_mpe() -> None:
    lt = PRESETS["laser-tracker"]
    for d_m in (1.0, 5.0, 20.0):
        mpe = 0.015 + 0.006 * d_m
        assert 2.0 * (lt.transverse[0] + lt.transverse[1] * d_m) == pytest.approx(mpe)


def test_dropouts_and_range() -> None:
    noise = TrackerNoise(dropout=0.2, max_range_mm=5000.0, position=(0.0, 0.0, 0.0))
    T = np.concatenate([_poses_at(1000.0, 5000, np.zeros(3)), _poses_at(6000.0, 10, np.zeros(3))])
    out = noise.measure(T, np.random.default_rng(3))
    lost = ~np.all(np.isfinite(out), axis=(1, 2))
    assert lost[-10:].all()  # out of range
    assert abs(lost[:5000].mean() - 0.2) < 0.02
    np.testing.assert_array_equal(out[~lost], T[~lost])  # no other noise in this model


def test_parse_and_text() -> None:
    lt = TrackerNoise.parse("laser-tracker,dropout=0.05,at=1000:-500:300")
    assert lt.dropout == 0.05 and lt.position == (1000.0, -500.0, 300.0)
    assert lt.transverse == PRESETS["laser-tracker"].transverse
    custom = TrackerNoise.parse("radial=0.005+0.0003,transverse=0.01,orientation=1e-4:2e-4:3e-4")
    assert custom.radial == (0.005, 0.0003) and custom.transverse == (0.01, 0.0)
    assert custom.orientation == (1e-4, 2e-4, 3e-4)
    for t in (lt, custom, PRESETS["cmm"], PRESETS["optical-tracker"]):
        assert TrackerNoise.parse(str(t)) == t
    for bad, words in [
        ("sonar", "unknown preset"),
        ("laser-tracker,dropout=2", "dropout"),
        ("radial=-1", ">= 0"),
        ("radial=a+b", "not a number"),
        ("laser-tracker,colour=red", "unknown key"),
        ("laser-tracker,0.1", "KEY=VALUE"),
        ("at=1:2", "expected"),
    ]:
        with pytest.raises(ValueError, match=words):
            TrackerNoise.parse(bad)


@pytest.fixture(scope="module")
def true_robot() -> object:
    return make_true_robot(thesis_robot(), thesis_true_errors())


def test_simulate_session_default_is_unchanged_and_tracker_drops_poses(true_robot: object) -> None:
    plain = simulate_session(true_robot, 20, 4, kind="end-effector")  # type: ignore[arg-type]
    none = simulate_session(
        true_robot,  # type: ignore[arg-type]
        20,
        4,
        kind="end-effector",
        noise=NoiseModel(tracker=None),
    )
    np.testing.assert_array_equal(plain.T_world_tool, none.T_world_tool)
    assert (
        "tracker_dropouts" not in plain.meta and "tracker" not in plain.meta["simulated"]["noise"]
    )
    noisy = simulate_session(
        true_robot,  # type: ignore[arg-type]
        20,
        4,
        kind="end-effector",
        noise=NoiseModel(tracker=TrackerNoise.parse("laser-tracker,dropout=0.3")),
    )
    lost = noisy.meta["tracker_dropouts"]
    assert 0 < len(lost) < 20 and noisy.n_poses == 20 - len(lost)
    keep = np.setdiff1d(np.arange(20), lost)
    assert noisy.T_world_tool is not None and plain.T_world_tool is not None
    np.testing.assert_array_equal(noisy.q, plain.q[keep])  # same poses, same readings
    np.testing.assert_array_equal(noisy.meta["q_true"], plain.meta["q_true"][keep])
    dev = np.linalg.norm(noisy.T_world_tool[:, :3, 3] - plain.T_world_tool[keep, :3, 3], axis=1)
    assert 1e-4 < dev.max() < 0.2  # micrometres to a tenth of a millimetre, not zero
    assert noisy.meta["simulated"]["noise"]["tracker"].startswith("radial=0.005")
