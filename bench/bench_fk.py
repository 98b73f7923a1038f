"""Benchmark: forward kinematics of the thesis robot, vectorised vs a plain per-pose loop.

Run: ``.venv/bin/python bench/bench_fk.py [--poses 10000] [--loop-poses 300]``

- numerical FK (:func:`kinematics.fk.forward`) of P poses: actuated joints sampled
  uniformly within +-0.1 rad of the home configuration, initial guess = home passive
  joints; against a per-pose loop of ``scipy.optimize.root`` (hybr, analytic-free) on
  the same distance equations followed by ``scipy.spatial.transform.Rotation.align_vectors``;
- sensor FK (:func:`kinematics.fk.forward_sensor`) of the P configurations found,
  against a per-pose loop of ``robot.leg_end_positions`` + ``align_vectors``.

The loops run on a subset (``--loop-poses``) and are scaled to P per pose (the cost is
linear in P); both implementations' answers are compared. Vectorised times are the best
of ``--repeat`` runs, wall clock and CPU (process) time: on a shared machine the CPU
time is the stable measure of the code's own cost.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from collections.abc import Callable

import numpy as np
from scipy.optimize import root
from scipy.spatial.transform import Rotation

from kinematics import fk
from kinematics.examples import thesis_errors, thesis_robot


def best_of(f: Callable[[], object], repeat: int) -> tuple[float, float]:
    """Best wall-clock and best CPU (process) time of ``repeat`` runs, s."""
    wall, cpu = [], []
    for _ in range(repeat):
        t, c = time.perf_counter(), time.process_time()
        f()
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return min(wall), min(cpu)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--poses", type=int, default=10_000)
    ap.add_argument("--loop-poses", type=int, default=300)
    ap.add_argument("--repeat", type=int, default=15)
    args = ap.parse_args()

    robot = thesis_robot()
    q_home = robot.flatten_q(thesis_errors()["home"]["joint_values"])
    act, pas = robot.actuated_mask, robot.passive_mask
    rng = np.random.default_rng(0)
    P = args.poses
    qa = q_home[act] + rng.uniform(-0.1, 0.1, (P, int(act.sum())))
    q0 = q_home[pas]
    pairs, a = fk.constraint_pairs(robot)
    X = robot.platform_points

    res = fk.forward(robot, qa, q0)  # warm-up (and the reference answer)
    assert res.converged.all(), np.unique(res.status, return_counts=True)
    t_fwd = best_of(lambda: fk.forward(robot, qa, q0), args.repeat)
    t_gen = best_of(lambda: fk.forward(robot, qa, q0, method="general"), 3)
    q_all = res.q
    t_sen = best_of(lambda: fk.forward_sensor(robot, q_all), args.repeat)

    # --- plain per-pose loops on a subset
    L = min(args.loop_poses, P)

    def loop_numerical() -> tuple[np.ndarray, np.ndarray]:
        qs, Ts = np.empty((L, robot.n_joints)), np.empty((L, 4, 4))
        for k in range(L):
            q = np.empty(robot.n_joints)
            q[act] = qa[k]

            def eqs(x: np.ndarray, q: np.ndarray = q) -> np.ndarray:
                q[pas] = x
                p = robot.leg_end_positions(q)
                return np.linalg.norm(p[pairs[:, 0]] - p[pairs[:, 1]], axis=1) - a

            sol = root(eqs, q0, method="hybr", tol=1e-13)
            q[pas] = sol.x
            p = robot.leg_end_positions(q)
            R, _ = Rotation.align_vectors(p - p.mean(0), X - X.mean(0))
            T = np.eye(4)
            T[:3, :3] = R.as_matrix()
            T[:3, 3] = p.mean(0) - R.apply(X.mean(0))
            qs[k], Ts[k] = q, T
        return qs, Ts

    def loop_sensor() -> np.ndarray:
        Ts = np.empty((L, 4, 4))
        for k in range(L):
            p = robot.leg_end_positions(q_all[k])
            R, _ = Rotation.align_vectors(p - p.mean(0), X - X.mean(0))
            Ts[k, :3, :3] = R.as_matrix()
            Ts[k, :3, 3] = p.mean(0) - R.apply(X.mean(0))
            Ts[k, 3] = [0, 0, 0, 1]
        return Ts

    t, c = time.perf_counter(), time.process_time()
    q_loop, T_loop = loop_numerical()
    t_loop = ((time.perf_counter() - t) / L * P, (time.process_time() - c) / L * P)
    t, c = time.perf_counter(), time.process_time()
    T_sloop = loop_sensor()
    t_sloop = ((time.perf_counter() - t) / L * P, (time.process_time() - c) / L * P)

    dq = np.abs(q_loop - res.q[:L]).max()
    dT = np.abs(T_loop - res.T_base_platform[:L]).max()
    dS = np.abs(T_sloop - fk.forward_sensor(robot, q_all[:L]).T_base_platform).max()
    its = np.bincount(res.iterations)

    py = platform.python_version()
    print(f"FK benchmark, thesis robot, {P} poses, {os.cpu_count()} cores, Python {py}")
    print(f"Newton iterations per pose (count by n): {dict(enumerate(its.tolist()))}")
    print()
    cols = f"{'wall ms':>9} | {'CPU ms':>9} | {'us/pose':>8} | {'ratio':>7}"
    head = f"| {'implementation':<56} | {cols} |"
    print(head)
    print("|" + "|".join("-" * len(c) for c in head.split("|")[1:-1]) + "|")

    def row(name: str, sec: tuple[float, float], ref: tuple[float, float]) -> None:
        w, c = sec
        print(
            f"| {name:<56} | {w * 1e3:>9.2f} | {c * 1e3:>9.2f} | {c / P * 1e6:>8.3f} "
            f"| {ref[1] / c:>6.0f}x |"
        )

    row("numerical FK, fk.forward (vectorised)", t_fwd, t_loop)
    row("numerical FK, fk.forward(method='general')", t_gen, t_loop)
    row(f"numerical FK, per-pose scipy root loop (from {L})", t_loop, t_loop)
    row("sensor FK, fk.forward_sensor (vectorised)", t_sen, t_sloop)
    row(f"sensor FK, per-pose leg ends + align_vectors (from {L})", t_sloop, t_sloop)
    print()
    print(f"max |q - q_loop| = {dq:.2e} rad, max |T - T_loop| = {dT:.2e}, sensor {dS:.2e}")
    print("ratio = CPU time of the per-pose loop / CPU time of the row (same run)")
    print(f"target numerical FK <= 20 ms (CPU): {'met' if t_fwd[1] <= 0.020 else 'NOT met'}")


if __name__ == "__main__":
    main()
