"""SE(3) and se(3) toolkit, batched over any number of leading axes.

Conventions follow the thesis (chapter 4): a twist is ``xi = (v, w)`` (linear
part first), ``hat(xi)`` is the 4x4 matrix ``[[w^, v], [0, 0]]`` and
``T_B_A`` is the pose of frame A in frame B.

Written by hand rather than taken from pytransform3d because every function
here must work on a leading batch axis of 10^4..10^6 poses in a few
milliseconds; pytransform3d's batch API covers only part of these functions
and is used in the tests as the independent oracle. The logarithm of SO(3) is
delegated to :mod:`scipy.spatial.transform` (quaternion based, robust near 0
and pi).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

# Below this rotation angle the closed forms are replaced by Taylor series.
_SMALL = 1e-6


def hat3(w: ArrayLike) -> Array:
    """Cross-product matrix (eq. 4.4).

    Parameters
    ----------
    w : array-like, shape (..., 3)

    Returns
    -------
    W : array, shape (..., 3, 3) with ``W @ x == cross(w, x)``.
    """
    w = np.asarray(w, dtype=float)
    W = np.zeros((*w.shape[:-1], 3, 3))
    W[..., 0, 1] = -w[..., 2]
    W[..., 0, 2] = w[..., 1]
    W[..., 1, 0] = w[..., 2]
    W[..., 1, 2] = -w[..., 0]
    W[..., 2, 0] = -w[..., 1]
    W[..., 2, 1] = w[..., 0]
    return W


def vee3(W: ArrayLike) -> Array:
    """Inverse of :func:`hat3`: shape (..., 3, 3) -> (..., 3).

    Uses the antisymmetric part, so it is also the projection of a nearly
    skew matrix onto so(3).
    """
    W = np.asarray(W, dtype=float)
    return 0.5 * np.stack(
        [W[..., 2, 1] - W[..., 1, 2], W[..., 0, 2] - W[..., 2, 0], W[..., 1, 0] - W[..., 0, 1]],
        axis=-1,
    )


def hat(xi: ArrayLike) -> Array:
    """4x4 matrix form of a twist ``(v, w)`` (eq. 4.3): shape (..., 6) -> (..., 4, 4)."""
    xi = np.asarray(xi, dtype=float)
    S = np.zeros((*xi.shape[:-1], 4, 4))
    S[..., :3, :3] = hat3(xi[..., 3:])
    S[..., :3, 3] = xi[..., :3]
    return S


def vee(S: ArrayLike) -> Array:
    """Inverse of :func:`hat`: shape (..., 4, 4) -> (..., 6) as ``(v, w)``."""
    S = np.asarray(S, dtype=float)
    return np.concatenate([S[..., :3, 3], vee3(S[..., :3, :3])], axis=-1)


def _coeffs(theta: Array) -> tuple[Array, Array, Array]:
    """A = sin t / t, B = (1 - cos t) / t^2, C = (t - sin t) / t^3, robust at t -> 0."""
    small = theta < _SMALL
    t = np.where(small, 1.0, theta)
    t2 = t * t
    A = np.where(small, 1.0 - theta**2 / 6.0, np.sin(t) / t)
    # 1 - cos t = 2 sin^2(t/2): no cancellation at small angles (B multiplies w^ in the
    # translation, so its relative error would be amplified by 1/t there)
    B = np.where(small, 0.5 - theta**2 / 24.0, 2.0 * np.sin(0.5 * t) ** 2 / t2)
    # t - sin t cancels below ~0.05 rad: use the series there (truncation < 1e-18)
    th2 = theta * theta
    C_series = 1.0 / 6.0 - th2 / 120.0 + th2 * th2 / 5040.0 - th2 * th2 * th2 / 362880.0
    C = np.where(theta < 0.05, C_series, (t - np.sin(t)) / (t2 * t))
    return A, B, C


def exp_so3(w: ArrayLike) -> Array:
    """Rodrigues' formula (eq. 4.6) for a rotation vector ``w * q``: (..., 3) -> (..., 3, 3)."""
    w = np.asarray(w, dtype=float)
    theta = np.linalg.norm(w, axis=-1)
    A, B, _ = _coeffs(theta)
    W = hat3(w)
    return np.eye(3) + A[..., None, None] * W + B[..., None, None] * (W @ W)


def log_so3(R: ArrayLike) -> Array:
    """Rotation vector of R, angle in [0, pi]: (..., 3, 3) -> (..., 3).

    Robust near 0 and pi (quaternion route of scipy).
    """
    R = np.asarray(R, dtype=float)
    flat = R.reshape(-1, 3, 3)
    from scipy.spatial.transform import Rotation  # lazy: scipy.spatial is slow to import

    rv = Rotation.from_matrix(flat).as_rotvec()
    return rv.reshape(*R.shape[:-2], 3)


def exp(xi: ArrayLike) -> Array:
    """Exponential of a general twist ``xi = (v, w)`` (already multiplied by q).

    Closed form: ``R = exp(w^)``, ``p = (I + B w^ + C w^2) v``. For the unit
    twists of the local POE formula this reduces to eq. 4.5 (revolute, v = 0:
    p = 0; prismatic, w = 0: p = v q).

    Parameters
    ----------
    xi : array-like, shape (..., 6)

    Returns
    -------
    T : array, shape (..., 4, 4)
    """
    xi = np.asarray(xi, dtype=float)
    v, w = xi[..., :3], xi[..., 3:]
    theta = np.linalg.norm(w, axis=-1)
    A, B, C = _coeffs(theta)
    W = hat3(w)
    W2 = W @ W
    R = np.eye(3) + A[..., None, None] * W + B[..., None, None] * W2
    V = np.eye(3) + B[..., None, None] * W + C[..., None, None] * W2
    T = np.zeros((*xi.shape[:-1], 4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = np.einsum("...ij,...j->...i", V, v)
    T[..., 3, 3] = 1.0
    return T


def log(T: ArrayLike) -> Array:
    """Logarithm of SE(3): (..., 4, 4) -> twist coordinates (..., 6) ``(v, w)``, |w| <= pi.

    ``exp(log(T)) == T``; robust near the identity and near a half turn.
    """
    T = np.asarray(T, dtype=float)
    w = log_so3(T[..., :3, :3])
    theta = np.linalg.norm(w, axis=-1)
    small = theta < _SMALL
    t = np.where(small, 1.0, theta)
    half = 0.5 * t
    # V^-1 = I - W/2 + D W^2, D = (1 - (t/2) cot(t/2)) / t^2  (-> 1/12 at 0)
    D = np.where(small, 1.0 / 12.0 + theta**2 / 720.0, (1.0 - half / np.tan(half)) / (t * t))
    W = hat3(w)
    Vinv = np.eye(3) - 0.5 * W + D[..., None, None] * (W @ W)
    v = np.einsum("...ij,...j->...i", Vinv, T[..., :3, 3])
    return np.concatenate([v, w], axis=-1)


def inv(T: ArrayLike) -> Array:
    """Inverse of a rigid transform, using R^T: (..., 4, 4) -> (..., 4, 4)."""
    T = np.asarray(T, dtype=float)
    Ti = np.zeros_like(T)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    Ti[..., :3, :3] = Rt
    Ti[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    Ti[..., 3, 3] = 1.0
    return Ti


def adjoint(T: ArrayLike) -> Array:
    """Adjoint matrix of T for twists ordered ``(v, w)``: (..., 4, 4) -> (..., 6, 6).

    ``hat(Ad(T) xi) == T hat(xi) T^-1``; Ad(T) = [[R, p^ R], [0, R]].
    """
    T = np.asarray(T, dtype=float)
    R = T[..., :3, :3]
    P = hat3(T[..., :3, 3])
    Ad = np.zeros((*T.shape[:-2], 6, 6))
    Ad[..., :3, :3] = R
    Ad[..., :3, 3:] = P @ R
    Ad[..., 3:, 3:] = R
    return Ad


def make_transform(R: ArrayLike | None = None, p: ArrayLike | None = None) -> Array:
    """Build T from a rotation (..., 3, 3) and a translation (..., 3)."""
    Rm = np.eye(3) if R is None else np.asarray(R, dtype=float)
    pv = np.zeros(3) if p is None else np.asarray(p, dtype=float)
    shape = np.broadcast_shapes(Rm.shape[:-2], pv.shape[:-1])
    T = np.zeros((*shape, 4, 4))
    T[..., :3, :3] = Rm
    T[..., :3, 3] = pv
    T[..., 3, 3] = 1.0
    return T


def transform_points(T: ArrayLike, p: ArrayLike) -> Array:
    """Apply T (..., 4, 4) to points p (..., 3), broadcasting."""
    T = np.asarray(T, dtype=float)
    p = np.asarray(p, dtype=float)
    return np.einsum("...ij,...j->...i", T[..., :3, :3], p) + T[..., :3, 3]


def rot_x(a: float) -> Array:
    """Rotation matrix about x by ``a`` rad."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a: float) -> Array:
    """Rotation matrix about y by ``a`` rad."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


def rot_z(a: float) -> Array:
    """Rotation matrix about z by ``a`` rad."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def rotation_error(R: ArrayLike) -> tuple[Array, Array]:
    """Orthonormality defects of R: returns (|R^T R - I|_max, det R) per matrix."""
    R = np.asarray(R, dtype=float)
    RtR = np.swapaxes(R, -1, -2) @ R
    return np.abs(RtR - np.eye(3)).max(axis=(-1, -2)), np.linalg.det(R)


def check_transform(T: ArrayLike, tol: float = 1e-6) -> str | None:
    """Return None if T (4, 4) is a rigid transform, else the reason in words."""
    A = np.asarray(T, dtype=float)
    if A.shape != (4, 4):
        return f"shape {A.shape}, must be (4, 4)"
    if not np.all(np.isfinite(A)):
        return "contains NaN or inf"
    if np.abs(A[3] - np.array([0.0, 0.0, 0.0, 1.0])).max() > tol:
        return f"last row {A[3].tolist()}, must be [0, 0, 0, 1]"
    ortho, det = rotation_error(A[:3, :3])
    if not (np.isfinite(ortho) and np.isfinite(det)):
        return "entries too large to check the rotation"
    if ortho > tol:
        return f"rotation is not orthonormal (|R^T R - I| = {float(ortho):.3g})"
    if det < 0:
        return f"rotation has det {float(det):.6g}, must be +1"
    return None
