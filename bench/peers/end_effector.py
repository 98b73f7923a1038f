"""Peer of the end-effector calibration (section 5.6, Fig. 5.7): plain Gauss-Newton.

Tool pose ``T_{B0,E} = T_{B0,B} T_{B,A} T_{A,E}``; residual per pose
``Y = log(T^a_{B0,E} T_{B0,E}^-1)`` (eq. 5.54, batched SE(3) log of
:mod:`kinematics.se3`), Jacobian ``[I, Ad(T_{B0,A})]`` (eq. 5.55), stacked over the
poses and solved by ``numpy.linalg.lstsq`` (eq. 5.57); ``T <- exp(hat(dt)) T``
(eq. 5.58) until the step is below :data:`TOL` (at most :data:`MAX_ITERATIONS` steps;
the method's defaults).
"""

from __future__ import annotations

import numpy as np

from kinematics import se3
from kinematics.se3 import Array

MAX_ITERATIONS = 30
TOL = 1e-12  # |X|, mm and rad mixed as eq. 5.57


def end_effector(
    T_world_base: Array,
    T_platform_tool: Array,
    T_base_platform: Array,
    T_world_tool: Array,
) -> tuple[Array, Array, int]:
    """Identify ``T_{B0,B}`` and ``T_{A,E}`` from platform poses and measured tool poses.

    Parameters
    ----------
    T_world_base, T_platform_tool : array, shape (4, 4)
        Starting (nominal) transforms.
    T_base_platform, T_world_tool : array, shape (P, 4, 4)
        Platform poses ``T_{B,A}`` and measured tool poses ``T^a_{B0,E}``.

    Returns
    -------
    T_world_base, T_platform_tool : (4, 4) arrays; iterations : int
    """
    Twb, Tae = np.array(T_world_base, dtype=float), np.array(T_platform_tool, dtype=float)
    P = T_base_platform.shape[0]
    J = np.zeros((P, 6, 12))
    J[:, :, :6] = np.eye(6)
    it = 0
    for k in range(1, MAX_ITERATIONS + 1):
        it = k
        T_wa = Twb @ T_base_platform
        Y = se3.log(T_world_tool @ se3.inv(T_wa @ Tae))
        J[:, :, 6:] = se3.adjoint(T_wa)
        X = np.linalg.lstsq(J.reshape(6 * P, 12), Y.ravel(), rcond=None)[0]
        Twb = se3.exp(X[:6]) @ Twb
        Tae = se3.exp(X[6:]) @ Tae
        if float(np.linalg.norm(X)) < TOL:
            break
    return Twb, Tae, it
