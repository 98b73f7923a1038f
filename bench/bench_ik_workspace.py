"""Benchmark: batched inverse kinematics and the sampled workspace (thesis robot).

Run: ``.venv/bin/python bench/bench_ik_workspace.py``

Targets (2-core machine): IK of 10,000 poses <= 20 ms (all 64 branches,
materialised as q (P, 64, 9)); workspace from 10^6 samples <= 2 s.

The plain implementation is a per-pose Python loop calling the same solver
one pose (one sample) at a time; it is timed on a subset and reported per
pose; the ratio uses per-item CPU times (robust on the shared machine).
Vectorised timings are the median of several repeats, wall and CPU.
"""

from __future__ import annotations

import os
import statistics
import time
from collections.abc import Callable

import numpy as np
import scipy.linalg
from scipy.spatial.transform import Rotation

from kinematics import ik, se3
from kinematics import workspace as ws_mod
from kinematics.examples import thesis_errors, thesis_robot
from kinematics.robot import Robot, with_T0

CPU: dict[float, float] = {}


def _median_time(f: Callable[[], object], repeat: int) -> float:
    """Median wall time (s); the median CPU time of the same runs goes to CPU[wall]."""
    f()  # warm up (caches, page faults)
    ts = []
    cs = []
    for _ in range(repeat):
        t = time.perf_counter()
        c = time.process_time()
        f()
        cs.append(time.process_time() - c)
        ts.append(time.perf_counter() - t)
    wall = statistics.median(ts)
    CPU[wall] = statistics.median(cs)
    return wall


def _poses(P: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    T = np.tile(np.array(thesis_errors()["home"]["T_base_platform"]), (P, 1, 1))
    T[:, :3, :3] = Rotation.from_rotvec(rng.uniform(-0.2, 0.2, (P, 3))).as_matrix()
    T[:, :3, 3] += rng.uniform(-50, 50, (P, 3))
    return T


def _calibrated() -> Robot:
    rob = thesis_robot()
    dt = thesis_errors()["dt"]
    T0s = [
        np.stack(
            [scipy.linalg.expm(se3.hat(np.array(dt[i][j]))) @ d.T0 for j, d in enumerate(leg.dyads)]
        )
        for i, leg in enumerate(rob.legs)
    ]
    return with_T0(rob, T0s)


def main() -> None:
    load0 = os.getloadavg()[0]
    rob = thesis_robot()
    rows: list[tuple[str, int, float, int, float]] = []

    # ---- IK, closed form, 10,000 poses
    P = 10_000
    T = _poses(P, 0)
    t_vec = _median_time(lambda: ik.inverse(rob, T), repeat=15)
    t_vec_q = _median_time(lambda: ik.inverse(rob, T).q, repeat=15)
    n_loop = 1_000
    t0 = time.perf_counter()
    c0 = time.process_time()
    for p in range(n_loop):
        ik.inverse(rob, T[p])
    t_loop = time.perf_counter() - t0
    CPU[t_loop] = time.process_time() - c0
    t0 = time.perf_counter()
    c0 = time.process_time()
    for p in range(n_loop):
        _ = ik.inverse(rob, T[p]).q
    t_loop_q = time.perf_counter() - t0
    CPU[t_loop_q] = time.process_time() - c0
    rows.append(("IK closed form: branches + validity of 64 combos", P, t_vec, n_loop, t_loop))
    rows.append(("IK closed form: ... + q (P, 64, 9) assembled", P, t_vec_q, n_loop, t_loop_q))
    res = ik.inverse(rob, T)
    assert res.valid.all()

    # legs only (no materialisation of the 64 combinations), for information
    targets = np.transpose(T[:, :3, :3] @ rob.platform_points.T, (2, 0, 1)) + T[:, :3, 3]

    def legs_only() -> None:
        for k in range(3):
            ik.leg_ik(rob, k, targets[k])

    t_legs = _median_time(legs_only, repeat=15)

    # ---- IK, numerical fallback (calibrated robot), 200 poses
    cal = _calibrated()
    Pn = 200
    Tn = T[:Pn]
    t_num = _median_time(lambda: ik.inverse(cal, Tn), repeat=3)
    n_loop_num = 20
    t0 = time.perf_counter()
    c0 = time.process_time()
    for p in range(n_loop_num):
        ik.inverse(cal, Tn[p])
    t_num_loop = time.perf_counter() - t0
    CPU[t_num_loop] = time.process_time() - c0
    rows.append(("IK numerical (calibrated robot)", Pn, t_num, n_loop_num, t_num_loop))

    # ---- workspace, 10^6 samples
    N = 1_000_000
    t_ws = _median_time(lambda: ws_mod.positioning_workspace(rob, n_samples=N), repeat=5)
    ws = ws_mod.positioning_workspace(rob, n_samples=N)
    lo, hi = ws.lo, ws.hi
    n_loop_ws = 2_000
    X = lo + (hi - lo) * np.random.default_rng(1).random((n_loop_ws, 3))
    t0 = time.perf_counter()
    c0 = time.process_time()
    plain_inside = np.empty(n_loop_ws, dtype=bool)
    for k in range(n_loop_ws):
        plain_inside[k] = bool(ik.inverse(rob, se3.make_transform(None, X[k])).valid.any())
    t_ws_loop = time.perf_counter() - t0
    CPU[t_ws_loop] = time.process_time() - c0
    vec_inside, _ = ws_mod.inside_mask(rob, X)
    assert (vec_inside == plain_inside).all()
    rows.append(("workspace membership (10^6 samples)", N, t_ws, n_loop_ws, t_ws_loop))

    print(f"load average before/after: {load0:.2f} / {os.getloadavg()[0]:.2f} (2 cores)")
    print(
        "| case | batch | wall ms (CPU ms) | CPU us/item | plain loop: items, CPU us/item "
        "| ratio (CPU) |"
    )
    print("|---|---:|---:|---:|---:|---:|")
    for name, n, tv, nl, tl in rows:
        per_v = CPU[tv] / n * 1e6
        per_l = CPU[tl] / nl * 1e6
        print(
            f"| {name} | {n} | {tv * 1e3:.1f} ({CPU[tv] * 1e3:.1f}) | {per_v:.3f} "
            f"| {nl}, {per_l:.1f} | {per_l / per_v:.0f}x |"
        )
    print()
    print(
        f"IK legs only (3 x 10,000 leg solves, no 64-branch array): {t_legs * 1e3:.1f} ms "
        f"(CPU {CPU[t_legs] * 1e3:.1f} ms)"
    )
    print(
        f"workspace volume {ws.volume / 1e9:.4f} m^3 +- {ws.volume_stderr / 1e9:.4f} "
        f"(fraction {ws.fraction:.4f})"
        if ws.volume_stderr is not None
        else ""
    )
    print(
        f"targets (wall): IK 10,000 poses <= 20 ms: {'met' if t_vec <= 0.020 else 'NOT met'} "
        f"(with q assembled: {'met' if t_vec_q <= 0.020 else 'NOT met'}); "
        f"workspace 10^6 <= 2 s: {'met' if t_ws <= 2.0 else 'NOT met'}"
    )


if __name__ == "__main__":
    main()
