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
from scipy.spatial.transform import Rotation

from kinematics import ik, se3
from kinematics import workspace as ws_mod
from kinematics.examples import thesis_errors, thesis_robot, thesis_robot_with_frame_errors

Timing = tuple[float, float]  # (wall s, CPU s)


def _median_time(f: Callable[[], object], repeat: int) -> Timing:
    """Median wall and median CPU time (s) of ``repeat`` runs after one warm-up."""
    f()  # warm up (caches, page faults)
    ts = []
    cs = []
    for _ in range(repeat):
        t = time.perf_counter()
        c = time.process_time()
        f()
        cs.append(time.process_time() - c)
        ts.append(time.perf_counter() - t)
    return statistics.median(ts), statistics.median(cs)


def _loop_time(f: Callable[[int], object], n: int) -> Timing:
    """Wall and CPU time (s) of the plain loop ``for k in range(n): f(k)``."""
    t = time.perf_counter()
    c = time.process_time()
    for k in range(n):
        f(k)
    return time.perf_counter() - t, time.process_time() - c


def _poses(P: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    T = np.tile(np.array(thesis_errors()["home"]["T_base_platform"]), (P, 1, 1))
    T[:, :3, :3] = Rotation.from_rotvec(rng.uniform(-0.2, 0.2, (P, 3))).as_matrix()
    T[:, :3, 3] += rng.uniform(-50, 50, (P, 3))
    return T


def main() -> None:
    load0 = os.getloadavg()[0]
    rob = thesis_robot()
    rows: list[tuple[str, int, Timing, int, Timing]] = []

    # ---- IK, closed form, 10,000 poses
    P = 10_000
    T = _poses(P, 0)
    assert ik.inverse(rob, T).valid.all()
    n_loop = 1_000
    rows.append(
        (
            "IK closed form: branches + validity of 64 combos",
            P,
            _median_time(lambda: ik.inverse(rob, T), repeat=15),
            n_loop,
            _loop_time(lambda p: ik.inverse(rob, T[p]), n_loop),
        )
    )
    rows.append(
        (
            "IK closed form: ... + q (P, 64, 9) assembled",
            P,
            _median_time(lambda: ik.inverse(rob, T).q, repeat=15),
            n_loop,
            _loop_time(lambda p: ik.inverse(rob, T[p]).q, n_loop),
        )
    )

    # legs only (no 64-branch combination), for information
    targets = np.transpose(T[:, :3, :3] @ rob.platform_points.T, (2, 0, 1)) + T[:, :3, 3]

    def legs_only() -> None:
        for k in range(3):
            ik.leg_ik(rob, k, targets[k])

    t_legs = _median_time(legs_only, repeat=15)

    # ---- IK, numerical fallback (calibrated robot), 200 poses
    cal = thesis_robot_with_frame_errors()
    Tn = T[:200]
    rows.append(
        (
            "IK numerical (calibrated robot, 16 starts/leg)",
            200,
            _median_time(lambda: ik.inverse(cal, Tn), repeat=3),
            20,
            _loop_time(lambda p: ik.inverse(cal, Tn[p]), 20),
        )
    )

    # ---- workspace, 10^6 samples
    N = 1_000_000
    t_ws = _median_time(lambda: ws_mod.positioning_workspace(rob, n_samples=N), repeat=5)
    ws = ws_mod.positioning_workspace(rob, n_samples=N)
    n_loop_ws = 2_000
    X = ws.lo + (ws.hi - ws.lo) * np.random.default_rng(1).random((n_loop_ws, 3))
    plain_inside = np.empty(n_loop_ws, dtype=bool)

    def one(k: int) -> None:
        plain_inside[k] = bool(ik.inverse(rob, se3.make_transform(None, X[k])).valid.any())

    t_ws_loop = _loop_time(one, n_loop_ws)
    vec_inside, _ = ws_mod.inside_mask(rob, X)
    assert (vec_inside == plain_inside).all()
    rows.append(("workspace membership (10^6 samples)", N, t_ws, n_loop_ws, t_ws_loop))

    print(f"load average before/after: {load0:.2f} / {os.getloadavg()[0]:.2f} (2 cores)")
    print(
        "| case | batch | wall ms (CPU ms) | CPU us/item | plain loop: items, CPU us/item "
        "| ratio (CPU) |"
    )
    print("|---|---:|---:|---:|---:|---:|")
    for name, n, (wv, cv), nl, (_, cl) in rows:
        per_v = cv / n * 1e6
        per_l = cl / nl * 1e6
        print(
            f"| {name} | {n} | {wv * 1e3:.1f} ({cv * 1e3:.1f}) | {per_v:.3f} "
            f"| {nl}, {per_l:.1f} | {per_l / per_v:.0f}x |"
        )
    print()
    print(
        f"IK legs only (3 x 10,000 leg solves, no 64-branch array): {t_legs[0] * 1e3:.1f} ms "
        f"(CPU {t_legs[1] * 1e3:.1f} ms)"
    )
    if ws.volume_stderr is not None:
        print(
            f"workspace volume {ws.volume / 1e9:.4f} m^3 +- {ws.volume_stderr / 1e9:.4f} "
            f"(fraction {ws.fraction:.4f})"
        )
    t_vec, t_vec_q = rows[0][2], rows[1][2]
    print(
        "targets (wall; CPU): IK 10,000 poses <= 20 ms: "
        f"{'met' if t_vec[0] <= 0.020 else 'NOT met'}; {'met' if t_vec[1] <= 0.020 else 'NOT met'}"
        f" (with q assembled: {'met' if t_vec_q[0] <= 0.020 else 'NOT met'}; "
        f"{'met' if t_vec_q[1] <= 0.020 else 'NOT met'}); workspace 10^6 <= 2 s: "
        f"{'met' if t_ws[0] <= 2.0 else 'NOT met'}; {'met' if t_ws[1] <= 2.0 else 'NOT met'}"
    )


if __name__ == "__main__":
    main()
