"""Benchmark of the linear self-calibration models (calibration.linear).

Run: ``.venv/bin/python bench/bench_linear.py`` (about a minute).

Times the identification itself (``result.timings["identification_s"]``, wall
clock, and ``identification_cpu_s``, process CPU time, which is less sensitive
to other processes on the shared machine:
input checks, Gauss-Newton / Levenberg-Marquardt iterations to the stopping
rule, the robust pass; not the before/after metrics) on the section 6.1 robot
with the Table 6.1 preset errors and +-0.002 rad uniform passive-encoder
noise (calibration.simulation), against a straightforward implementation in
the same process: per-pose Python loops over :class:`kinematics.robot.Robot`,
finite-difference Jacobians (central, h = 1e-6, via
:func:`calibration.error_model.apply`), the pseudo-inverse of eq. 5.32 and
the same number of iterations. Both reach the same held-out accuracy, which
is printed as a check. Best of several repetitions (the machine is shared).
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from calibration import metrics
from calibration.api import calibrate
from calibration.error_model import ParameterLayout, apply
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


# --------------------------------------------------------- plain reference
def _plain_distance_residual(robot: Robot, q: np.ndarray) -> np.ndarray:
    """Per pose, per ring pair: a_k - |p_{k+1} - p_k| (Python loop over poses)."""
    N = robot.n_legs
    out = np.empty((q.shape[0], N))
    a = robot.distances
    for k in range(q.shape[0]):
        p = robot.leg_end_positions(q[k])
        for i in range(N):
            out[k, i] = a[i] - np.linalg.norm(p[(i + 1) % N] - p[i])
    return out


def _plain_passive(robot: Robot, q: np.ndarray) -> np.ndarray:
    """Per-pose Newton on the distance constraints with a finite-difference Jacobian."""
    pm = np.flatnonzero(robot.passive_mask)
    out = q.copy()
    for k in range(q.shape[0]):
        x = q[k].copy()
        for _ in range(30):
            g = -_plain_distance_residual(robot, x[None])[0]
            if np.abs(g).max() < 1e-11:
                break
            G = np.empty((len(g), len(pm)))
            for c, j in enumerate(pm):
                xp, xm = x.copy(), x.copy()
                xp[j] += 1e-7
                xm[j] -= 1e-7
                G[:, c] = (
                    -_plain_distance_residual(robot, xp[None])[0]
                    + _plain_distance_residual(robot, xm[None])[0]
                ) / 2e-7
            x[pm] -= np.linalg.lstsq(G, g, rcond=None)[0]
        out[k] = x
    return out


def plain_linear(robot: Robot, q: np.ndarray, method: str, iterations: int) -> Robot:
    """Eq. 5.32 / 5.47 with FD Jacobians and per-pose loops, ``iterations`` steps."""
    rob = robot.replace(leg_end_distances=np.asarray(robot.distances, dtype=float))
    lay = ParameterLayout.for_robot(rob, distances=True)
    pm = rob.passive_mask
    h = 1e-6

    def resid(r: Robot) -> np.ndarray:
        if method == "linear-distance":
            return _plain_distance_residual(r, q).ravel()
        return (q[:, pm] - _plain_passive(r, q)[:, pm]).ravel()

    for _ in range(iterations):
        y = resid(rob)
        J = np.empty((y.size, lay.n_params))
        for k in range(lay.n_params):
            dx = np.zeros(lay.n_params)
            dx[k] = h
            yp = resid(apply(rob, dx, lay))
            dx[k] = -h
            ym = resid(apply(rob, dx, lay))
            J[:, k] = -(yp - ym) / (2 * h)  # y(x + dx) ~ y - J dx
        # the scale gauge of calibration.linear as a heavily weighted row (sum da = 0),
        # else model (i) shrinks the robot; pseudo-inverse (eq. 5.32) with rcond above
        # the finite-difference noise floor
        C = np.zeros((1, lay.n_params))
        C[0, lay.distances_slice()] = 1e3 * np.abs(J).max()
        dx = np.linalg.pinv(np.vstack([J, C]), rcond=1e-7) @ np.concatenate([y, [0.0]])
        rob = apply(rob, dx, lay)
    return rob


# ------------------------------------------------------------------ timing
def best(f: Callable[[], float], n: int) -> float:
    return min(f() for _ in range(n))


def main() -> None:
    nominal = thesis_robot()
    true = make_true_robot(nominal, thesis_true_errors())
    noise = NoiseModel(passive=Noise("uniform", 0.002))
    held = simulate_session(true, 100, seed=99)
    # (method, poses, target ms, run the plain version to the end?)
    cases = [
        ("linear-distance", 50, 5.0, True),
        ("linear-distance", 1000, 40.0, False),
        ("linear-residue", 120, 20.0, False),
    ]
    print(
        f"{'method':16s} {'poses':>5s} {'iter':>4s} {'fast ms':>8s} {'cpu ms':>7s} {'target':>7s} "
        f"{'plain ms':>9s} {'ratio':>7s}  held-out passive rms (rad) fast / plain"
    )
    for method, n, target, full in cases:
        sess = simulate_session(true, n, seed=7, noise=noise)
        res = calibrate(nominal, [sess], method)  # warm-up

        def run(s: Session = sess, m: str = method) -> float:
            return float(calibrate(nominal, [s], m).timings["identification_s"])

        def run_cpu(s: Session = sess, m: str = method) -> float:
            return float(calibrate(nominal, [s], m).timings["identification_cpu_s"])

        t_fast = best(run, 15)
        c_fast = best(run_cpu, 15)
        iters = res.diagnostics["iterations"]
        d_fast, ok1 = metrics.passive_residue(res.robot, held.q)
        e_fast = float(np.sqrt(np.mean(d_fast[ok1] ** 2)))
        # the plain implementation, same number of steps; for the big cases one step is
        # timed and multiplied by the step count (a full run takes minutes)
        t0 = time.perf_counter()
        plain = plain_linear(nominal, sess.q, method, iters if full else 1)
        t_plain = (time.perf_counter() - t0) * (1 if full else iters)
        if full:
            d_plain, ok2 = metrics.passive_residue(plain, held.q)
            e_plain = f"{float(np.sqrt(np.mean(d_plain[ok2] ** 2))):.3e}"
        else:
            e_plain = "(1 step x iterations)"
        print(
            f"{method:16s} {n:5d} {iters:4d} {1e3 * t_fast:8.2f} {1e3 * c_fast:7.2f} "
            f"{target:7.1f} {1e3 * t_plain:9.0f} {t_plain / t_fast:7.0f}  "
            f"{e_fast:.3e} / {e_plain}"
        )


if __name__ == "__main__":
    main()
