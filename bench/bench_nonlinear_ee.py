"""Benchmark: nonlinear self-calibration (60 poses) and end-effector calibration (50 poses).

Run: ``.venv/bin/python bench/bench_nonlinear_ee.py``. Compares, in the same
process and on the same simulated data (thesis robot, Tables 6.1-6.2 errors,
no noise):

- ``nonlinear``: the method (analytic Jacobian, vectorised over poses) against a
  straightforward implementation of the same gauge-fixed problem: residuals by a
  per-pose Python loop over the calibrated robot, Jacobian by finite differences
  (scipy's ``2-point``);
- ``end-effector``: :func:`calibration.end_effector.identify` against the same
  Fig. 5.7 loop written per pose with ``scipy.linalg.logm`` / ``expm``.

Times are the identification itself (the thesis: 17 h 5 min for the nonlinear
model with the Complex method), medians of repeated runs. BLAS is limited to one
thread (``threadpoolctl``, when installed): the matrices are small and, on a
shared 2-core machine, OpenBLAS threads only add oversubscription spikes.
"""

from __future__ import annotations

import platform
import statistics
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import scipy.linalg
from scipy.optimize import least_squares

from calibration import end_effector as ee
from calibration import nonlinear as nl
from calibration.api import calibrate
from calibration.error_model import apply
from calibration.simulation import make_true_robot, simulate_session, thesis_true_errors
from kinematics import se3
from kinematics.examples import thesis_robot
from kinematics.robot import Robot


def _time(fn: Callable[[], Any], repeat: int) -> tuple[float, Any]:
    out = None
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts), out


# ------------------------------------------------------------- nonlinear
def plain_nonlinear(robot: Robot, q: np.ndarray) -> np.ndarray:
    """Same problem, per-pose loop residuals and finite-difference Jacobian."""
    ii, jj, aa = nl.leg_pairs(robot)
    lay = nl.layout_for(robot)
    _, J0 = nl.distance_residuals(robot, np.zeros(lay.n_params), q, jacobian=True)
    assert J0 is not None
    B = np.linalg.svd(J0)[2][: lay.n_params - nl.expected_gauge_dim(robot)].T

    def fun(z: np.ndarray) -> np.ndarray:
        cal = apply(robot, B @ z, lay)
        out = []
        for k in range(q.shape[0]):
            p = cal.leg_end_positions(q[k])
            out.extend(np.linalg.norm(p[ii] - p[jj], axis=1) - aa)
        return np.array(out)

    res = least_squares(
        fun, np.zeros(B.shape[1]), jac="2-point", ftol=1e-12, xtol=1e-12, gtol=1e-12
    )
    return np.asarray(B @ res.x)


# ---------------------------------------------------------- end-effector
def plain_end_effector(
    Twb: np.ndarray, Tae: np.ndarray, T_ba: np.ndarray, T_meas: np.ndarray, iters: int
) -> tuple[np.ndarray, np.ndarray]:
    """Fig. 5.7 written per pose with scipy's matrix log / exp."""
    Twb, Tae = Twb.copy(), Tae.copy()
    for _ in range(iters):
        Ys, Js = [], []
        for k in range(T_ba.shape[0]):
            Twa = Twb @ T_ba[k]
            L = scipy.linalg.logm(T_meas[k] @ np.linalg.inv(Twa @ Tae)).real
            Ys.append(se3.vee(L))
            Js.append(np.hstack([np.eye(6), se3.adjoint(Twa)]))
        X = np.linalg.lstsq(np.vstack(Js), np.concatenate(Ys), rcond=None)[0]
        Twb = scipy.linalg.expm(se3.hat(X[:6])) @ Twb
        Tae = scipy.linalg.expm(se3.hat(X[6:])) @ Tae
        if np.linalg.norm(X) < 1e-12:
            break
    return Twb, Tae


def main() -> None:
    nom = thesis_robot()
    true = make_true_robot(nom, thesis_true_errors())
    rows: list[tuple[str, int, float, float, str]] = []

    # nonlinear, 60 poses
    s60 = simulate_session(true, 60, seed=11)
    calibrate(nom, [s60], "nonlinear")  # warm-up
    runs = [calibrate(nom, [s60], "nonlinear") for _ in range(7)]
    res = runs[-1]
    t_id = statistics.median(r.timings["identification_s"] for r in runs)
    t_ours, _ = _time(lambda: calibrate(nom, [s60], "nonlinear"), 3)
    t_plain, x_plain = _time(lambda: plain_nonlinear(nom, s60.q), 1)
    err_ours = nl.mean_distance_error(res.robot, s60.q)
    err_plain = nl.mean_distance_error(apply(nom, x_plain), s60.q)
    rows.append(
        (
            "nonlinear (63 params)",
            60,
            t_id,
            t_plain,
            f"eq. 5.34 after: {err_ours:.1e} vs {err_plain:.1e} mm; "
            f"calibrate() {t_ours * 1e3:.1f} ms",
        )
    )

    # end-effector, 50 poses
    s50 = simulate_session(true, 50, seed=41, kind="end-effector", known_platform_poses=True)
    assert s50.T_base_platform is not None and s50.T_world_tool is not None
    T_ba, T_m = s50.T_base_platform, s50.T_world_tool

    def ours() -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
        return ee.identify(nom.T_world_base, nom.T_platform_tool, T_ba, T_m)

    ours()
    t_ee, (Twb, _, diag) = _time(ours, 50)
    t_ee_m, _ = _time(lambda: calibrate(nom, [s50], "end-effector"), 20)
    t_ee_plain, (Twb_p, _) = _time(
        lambda: plain_end_effector(nom.T_world_base, nom.T_platform_tool, T_ba, T_m, 30), 1
    )
    rows.append(
        (
            "end-effector (12 params)",
            50,
            t_ee,
            t_ee_plain,
            f"{diag['iterations']} iterations; |dT| vs plain {np.abs(Twb - Twb_p).max():.1e}; "
            f"calibrate() {t_ee_m * 1e3:.2f} ms",
        )
    )

    print(
        f"machine: {platform.processor() or platform.machine()}, python {platform.python_version()}"
    )
    print(f"{'case':<26}{'poses':>6}{'ours ms':>10}{'plain ms':>11}{'ratio':>8}  note")
    for name, n, a, b, note in rows:
        print(f"{name:<26}{n:>6}{a * 1e3:>10.2f}{b * 1e3:>11.1f}{b / a:>8.0f}  {note}")


if __name__ == "__main__":
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - optional
        main()
    else:
        with threadpool_limits(limits=1):
            main()
