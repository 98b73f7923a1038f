"""SE(3) toolkit against pytransform3d and scipy as independent oracles, plus round trips.

pytransform3d orders exponential coordinates and adjoints as (w, v); ours are (v, w).
"""

from __future__ import annotations

import numpy as np
import pytest
import pytransform3d.transformations as pt
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.linalg import expm, logm
from scipy.spatial.transform import Rotation

from kinematics import se3

SETTINGS = settings(max_examples=60, deadline=None)  # derandomised in CI by the ci profile
finite = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)


def _to_pt(xi: np.ndarray) -> np.ndarray:
    """(v, w) -> pytransform3d's (w, v)."""
    return np.concatenate([xi[..., 3:], xi[..., :3]], axis=-1)


def _from_pt(s: np.ndarray) -> np.ndarray:
    return np.concatenate([s[..., 3:], s[..., :3]], axis=-1)


SWAP = np.block([[np.zeros((3, 3)), np.eye(3)], [np.eye(3), np.zeros((3, 3))]])


def _random_twists(rng: np.random.Generator, n: int, max_angle: float = 3.0) -> np.ndarray:
    w = rng.normal(size=(n, 3))
    w *= (rng.uniform(0, max_angle, n) / np.linalg.norm(w, axis=1))[:, None]
    v = rng.uniform(-500, 500, (n, 3))
    return np.concatenate([v, w], axis=1)


@st.composite
def twists(draw: st.DrawFn, max_angle: float = np.pi - 1e-3) -> np.ndarray:
    axis = np.array([draw(finite) for _ in range(3)])
    if np.linalg.norm(axis) < 1e-3:
        axis = np.array([0.0, 0.0, 1.0])
    angle = draw(st.floats(0.0, max_angle))
    v = np.array([draw(st.floats(-500, 500)) for _ in range(3)])
    return np.concatenate([v, axis / np.linalg.norm(axis) * angle])


# ----------------------------------------------------------------- hat / vee


def test_hat3_is_the_cross_product_and_vee3_inverts_it() -> None:
    rng = np.random.default_rng(0)
    w, x = rng.normal(size=(2, 50, 3))
    W = se3.hat3(w)
    np.testing.assert_allclose(W @ x[..., None], np.cross(w, x)[..., None], atol=1e-12)
    np.testing.assert_allclose(W, -np.swapaxes(W, -1, -2))
    np.testing.assert_array_equal(se3.vee3(W), w)


def test_hat_vee_round_trip_and_layout() -> None:
    rng = np.random.default_rng(1)
    xi = rng.normal(size=(4, 5, 6))
    S = se3.hat(xi)
    assert S.shape == (4, 5, 4, 4)
    np.testing.assert_array_equal(se3.vee(S), xi)
    np.testing.assert_array_equal(S[..., :3, 3], xi[..., :3])  # linear part first
    np.testing.assert_array_equal(S[..., 3, :], 0.0)
    np.testing.assert_array_equal(S[..., :3, :3], se3.hat3(xi[..., 3:]))


# ------------------------------------------------------------- exp and log


def test_exp_matches_pytransform3d_and_scipy_expm() -> None:
    rng = np.random.default_rng(2)
    xi = _random_twists(rng, 200)
    T = se3.exp(xi)
    for k in range(len(xi)):
        ref = pt.transform_from_exponential_coordinates(_to_pt(xi[k]))
        np.testing.assert_allclose(T[k], ref, atol=1e-9)
        np.testing.assert_allclose(T[k], expm(se3.hat(xi[k])), atol=1e-9)


def test_log_matches_pytransform3d() -> None:
    rng = np.random.default_rng(3)
    xi = _random_twists(rng, 200)
    T = se3.exp(xi)
    out = se3.log(T)
    for k in range(len(xi)):
        ref = _from_pt(pt.exponential_coordinates_from_transform(T[k]))
        np.testing.assert_allclose(out[k], ref, atol=1e-8)


def test_exp_so3_and_log_so3_match_scipy_rotation() -> None:
    rng = np.random.default_rng(4)
    rv = Rotation.random(300, random_state=rng).as_rotvec()
    R = se3.exp_so3(rv)
    np.testing.assert_allclose(R, Rotation.from_rotvec(rv).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(se3.log_so3(R), rv, atol=1e-10)
    # Rodrigues (eq. 4.6) for unit axes: I + w^ sin q + w^2 (1 - cos q)
    w = rv / np.linalg.norm(rv, axis=1, keepdims=True)
    q = np.linalg.norm(rv, axis=1)[:, None, None]
    W = se3.hat3(w)
    np.testing.assert_allclose(R, np.eye(3) + W * np.sin(q) + W @ W * (1 - np.cos(q)), atol=1e-12)


def test_revolute_and_prismatic_unit_twists_follow_eq_4_5() -> None:
    q = 0.7
    rev = np.array([0.0, 0, 0, 0, 0, 1])
    T = se3.exp(rev * q)
    np.testing.assert_allclose(T[:3, :3], se3.rot_z(q), atol=1e-15)
    np.testing.assert_array_equal(T[:3, 3], 0.0)
    pri = np.array([0.0, 1, 0, 0, 0, 0])
    T = se3.exp(pri * 12.5)
    np.testing.assert_array_equal(T[:3, :3], np.eye(3))
    np.testing.assert_allclose(T[:3, 3], [0, 12.5, 0])


@SETTINGS
@given(twists())
def test_log_of_exp_is_identity_below_pi(xi: np.ndarray) -> None:
    np.testing.assert_allclose(se3.log(se3.exp(xi)), xi, atol=1e-7 * (1 + np.abs(xi).max()))


@SETTINGS
@given(twists(max_angle=10.0))
def test_exp_of_log_is_identity(xi: np.ndarray) -> None:
    T = se3.exp(xi)
    np.testing.assert_allclose(se3.exp(se3.log(T)), T, atol=1e-8)
    assert np.linalg.norm(se3.log(T)[3:]) <= np.pi + 1e-12


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-9, 1e-7, 1e-6, 2e-6, 1e-4])
def test_exp_and_log_near_zero_rotation(angle: float) -> None:
    rng = np.random.default_rng(5)
    for _ in range(10):
        axis = rng.normal(size=3)
        xi = np.concatenate([rng.uniform(-100, 100, 3), axis / np.linalg.norm(axis) * angle])
        T = se3.exp(xi)
        np.testing.assert_allclose(T, expm(se3.hat(xi)), atol=1e-12)
        np.testing.assert_allclose(se3.log(T), xi, atol=1e-10)


@pytest.mark.parametrize("eps", [1e-7, 1e-5, 1e-3])
def test_exp_and_log_near_pi(eps: float) -> None:
    rng = np.random.default_rng(6)
    for _ in range(10):
        axis = rng.normal(size=3)
        xi = np.concatenate(
            [rng.uniform(-100, 100, 3), axis / np.linalg.norm(axis) * (np.pi - eps)]
        )
        T = se3.exp(xi)
        np.testing.assert_allclose(
            T, pt.transform_from_exponential_coordinates(_to_pt(xi)), atol=1e-9
        )
        out = se3.log(T)
        np.testing.assert_allclose(se3.exp(out), T, atol=1e-8)
        np.testing.assert_allclose(out, xi, atol=1e-10)


def test_exp_log_batched_shapes() -> None:
    rng = np.random.default_rng(7)
    xi = _random_twists(rng, 24).reshape(2, 3, 4, 6)
    T = se3.exp(xi)
    assert T.shape == (2, 3, 4, 4, 4)
    np.testing.assert_allclose(T.reshape(-1, 4, 4), se3.exp(xi.reshape(-1, 6)))
    assert se3.log(T).shape == (2, 3, 4, 6)
    assert se3.exp_so3(xi[..., 3:]).shape == (2, 3, 4, 3, 3)
    assert se3.log_so3(T[..., :3, :3]).shape == (2, 3, 4, 3)
    assert se3.inv(T).shape == T.shape and se3.adjoint(T).shape == (2, 3, 4, 6, 6)
    np.testing.assert_allclose(se3.log(se3.exp(xi)), xi, atol=1e-8)


def test_log_matches_scipy_logm_for_generic_transforms() -> None:
    rng = np.random.default_rng(8)
    for xi in _random_twists(rng, 20, max_angle=2.5):
        np.testing.assert_allclose(se3.hat(se3.log(se3.exp(xi))), logm(se3.exp(xi)).real, atol=1e-8)


# ------------------------------------------------------- inverse, adjoint


def test_inverse_is_the_matrix_inverse() -> None:
    rng = np.random.default_rng(9)
    T = se3.exp(_random_twists(rng, 100))
    Ti = se3.inv(T)
    np.testing.assert_allclose(Ti @ T, np.broadcast_to(np.eye(4), T.shape), atol=1e-12)
    np.testing.assert_allclose(Ti, np.linalg.inv(T), atol=1e-10)
    np.testing.assert_allclose(Ti, [pt.invert_transform(t) for t in T], atol=1e-10)


def test_adjoint_matches_pytransform3d_and_conjugation() -> None:
    rng = np.random.default_rng(10)
    T = se3.exp(_random_twists(rng, 100))
    Ad = se3.adjoint(T)
    xi = rng.normal(size=(100, 6))
    for k in range(100):
        ref = SWAP @ pt.adjoint_from_transform(T[k]) @ SWAP  # (w, v) -> (v, w)
        np.testing.assert_allclose(Ad[k], ref, atol=1e-10)
    lhs = se3.hat(np.einsum("nij,nj->ni", Ad, xi))
    rhs = T @ se3.hat(xi) @ se3.inv(T)
    np.testing.assert_allclose(lhs, rhs, atol=1e-9)
    # exp(Ad(T) xi) = T exp(xi) T^-1
    np.testing.assert_allclose(
        se3.exp(np.einsum("nij,nj->ni", Ad, xi)), T @ se3.exp(xi) @ se3.inv(T), atol=1e-8
    )


def test_make_transform_transform_points_and_rotations() -> None:
    rng = np.random.default_rng(11)
    R = Rotation.random(10, random_state=rng).as_matrix()
    p = rng.normal(size=(10, 3))
    T = se3.make_transform(R, p)
    x = rng.normal(size=(10, 3))
    np.testing.assert_allclose(se3.transform_points(T, x), np.einsum("nij,nj->ni", R, x) + p)
    np.testing.assert_array_equal(se3.make_transform(), np.eye(4))
    for f, ax in ((se3.rot_x, "x"), (se3.rot_y, "y"), (se3.rot_z, "z")):
        np.testing.assert_allclose(f(0.3), Rotation.from_euler(ax, 0.3).as_matrix(), atol=1e-15)


# ------------------------------------------------------------ check_transform


def test_check_transform_reasons() -> None:
    T = se3.exp(np.array([1.0, 2, 3, 0.1, 0.2, 0.3]))
    assert se3.check_transform(T) is None
    assert "shape (3, 3)" in str(se3.check_transform(np.eye(3)))
    bad = T.copy()
    bad[0, 0] = np.nan
    assert se3.check_transform(bad) == "contains NaN or inf"
    bad = T.copy()
    bad[3, 0] = 0.5
    assert "last row" in str(se3.check_transform(bad))
    bad = T.copy()
    bad[:3, :3] *= 1.01
    assert "not orthonormal" in str(se3.check_transform(bad))
    bad = T.copy()
    bad[:3, 0] *= -1
    assert "det -1" in str(se3.check_transform(bad))
    # tolerance is honoured
    nearly = T.copy()
    nearly[:3, :3] *= 1 + 1e-9
    assert se3.check_transform(nearly) is None
    assert se3.check_transform(nearly, tol=1e-12) is not None


@pytest.mark.parametrize("angle", [1e-8, 1e-7, 1e-6, 3e-6, 1e-5, 1e-4, 1e-3, 0.049, 0.051])
def test_exp_translation_accurate_at_small_angles(angle: float) -> None:
    """The translation of exp must not lose digits to 1 - cos t or t - sin t cancellation
    (the error was ~eps |v| / t before the half-angle form), oracle scipy.linalg.expm."""
    from scipy.linalg import expm

    rng = np.random.default_rng(7)
    axis = rng.normal(size=3)
    xi = np.concatenate([rng.uniform(-500, 500, 3), axis / np.linalg.norm(axis) * angle])
    np.testing.assert_allclose(se3.exp(xi), expm(se3.hat(xi)), rtol=0, atol=1e-12)
