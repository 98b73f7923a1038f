"""Benchmark: parcal's calibration methods against straightforward vectorised peers.

Run: ``.venv/bin/python bench/speed_vs_peers.py [--repeat N] [--json PATH]``.

In one process and on the same simulated data (thesis robot of section 6.1,
Tables 6.1-6.2 errors), every case times the whole public call
:func:`calibration.api.calibrate` (input checks, identification, outlier test,
metrics, geometry checks) and the peer of :mod:`bench.peers` (the same model,
batched over poses, analytic Jacobian, plain Gauss-Newton with
``numpy.linalg.lstsq``), interleaved, best of ``--repeat`` runs, wall clock and
thread CPU time, BLAS limited to one thread (``threadpoolctl``) for both. The ratio
is peer time / parcal time (> 1: parcal is faster).

"Same result": both models predict 200 held-out noise-free poses: the passive
joints from the actuated ones (self-calibration; Gauss-Newton from the readings
moved by 0.05 rad, :func:`calibration.metrics.predict_passive`) or the tool poses
from the platform poses (end-effector). The largest difference between the two
predictions is printed beside the held-out error of each, and their ratio (issue
14, item 2: within 1.1x of the plain solve of the same model on noisy data). The
linear methods stop by default when their metric changes by less than 1e-3
relatively (about 4 steps), before the two iterations meet; they are also run
converged (``ftol`` 1e-12 on both
sides), where the predictions must agree to 1e-8 rad.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.peers.end_effector import end_effector as peer_end_effector
from bench.peers.linear import linear_distance as peer_linear_distance
from bench.peers.linear import linear_residue as peer_linear_residue
from bench.peers.nonlinear import nonlinear as peer_nonlinear
from bench.peers.nonlinear import nonlinear_least_squares as peer_nonlinear_least_squares
from calibration import metrics
from calibration.api import calibrate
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


@dataclass
class Row:
    """One case: timings (ms, best of the repeats), ratios and the agreement check."""

    case: str
    poses: int
    parcal_wall_ms: float
    parcal_cpu_ms: float
    peer_wall_ms: float
    peer_cpu_ms: float
    ratio_wall: float
    ratio_cpu: float
    steps_parcal: int
    steps_peer: int
    held_out_parcal: float
    held_out_peer: float
    max_difference: float
    unit: str
    goal: float | None


def _row(
    case: str,
    poses: int,
    t: list[float],
    steps: tuple[int, int],
    held: tuple[float, float],
    diff: float,
    unit: str,
    goal: float | None,
) -> Row:
    """A :class:`Row` from best times ``t`` (s: parcal wall, CPU, peer wall, CPU)."""
    ms = [1e3 * x for x in t]
    return Row(
        case, poses, ms[0], ms[1], ms[2], ms[3], t[2] / t[0], t[3] / t[1],
        steps[0], steps[1], held[0], held[1], diff, unit, goal,
    )  # fmt: skip


def held_out_passive(robot: Robot, q: np.ndarray) -> np.ndarray:
    """Passive joints predicted from the actuated ones of ``q`` (start: readings + 0.05)."""
    start = q.copy()
    start[:, robot.passive_mask] += 0.05
    pred, ok = metrics.predict_passive(robot, start, tol=1e-12)
    if not ok.all():
        raise RuntimeError(f"held-out prediction failed at {int((~ok).sum())} poses")
    return np.asarray(pred[:, robot.passive_mask])


def _best(fn: Callable[[], Any]) -> tuple[float, float, Any]:
    t0, c0 = time.perf_counter(), time.thread_time()
    out = fn()
    return time.perf_counter() - t0, time.thread_time() - c0, out


def time_pair(
    ours: Callable[[], Any], peer: Callable[[], Any], repeat: int
) -> tuple[list[float], Any, Any]:
    """Best wall / CPU seconds of ``ours`` and ``peer`` (interleaved), and their last outputs."""
    ours(), peer()  # warm-up
    best = [np.inf] * 4
    a = b = None
    for _ in range(repeat):
        w, c, a = _best(ours)
        best[0], best[1] = min(best[0], w), min(best[1], c)
        w, c, b = _best(peer)
        best[2], best[3] = min(best[2], w), min(best[3], c)
    return best, a, b


def self_calibration_row(
    case: str,
    method: str,
    nominal: Robot,
    sess: Session,
    held: Session,
    peer: Callable[..., Any],
    repeat: int,
    goal: float | None,
    converged: bool = False,
) -> Row:
    """Time ``calibrate(method)`` against ``peer`` and compare their held-out predictions."""
    opt: dict[str, Any] = {"ftol": 1e-12, "max_iterations": 60} if converged else {}
    t, res, pr = time_pair(
        lambda: calibrate(nominal, [sess], method, opt),
        lambda: peer(nominal, sess.q, **opt),
        repeat,
    )
    truth = held.meta["q_true"][:, nominal.passive_mask]
    a, b = held_out_passive(res.robot, held.q), held_out_passive(pr.robot, held.q)
    return _row(
        case, sess.q.shape[0], t, (int(res.diagnostics["iterations"]), int(pr.iterations)),
        (float(np.sqrt(np.mean((a - truth) ** 2))), float(np.sqrt(np.mean((b - truth) ** 2)))),
        float(np.abs(a - b).max()), "rad", goal,
    )  # fmt: skip


def end_effector_row(nominal: Robot, true: Robot, repeat: int) -> Row:
    """End-effector calibration (given platform poses, CMM noise of section 6.1.4)."""
    noise = NoiseModel(cmm_position=Noise("uniform", 0.05), cmm_orientation=Noise("uniform", 1e-4))
    sess = simulate_session(
        true, 50, seed=7, kind="end-effector", noise=noise, known_platform_poses=True
    )
    held = simulate_session(true, 200, seed=99, kind="end-effector", known_platform_poses=True)
    assert sess.T_base_platform is not None and sess.T_world_tool is not None
    args = (nominal.T_world_base, nominal.T_platform_tool, sess.T_base_platform, sess.T_world_tool)
    t, res, pr = time_pair(
        lambda: calibrate(nominal, [sess], "end-effector"), lambda: peer_end_effector(*args), repeat
    )
    T_ba = held.T_base_platform
    assert T_ba is not None and held.T_world_tool is not None
    a = res.robot.T_world_base @ T_ba @ res.robot.T_platform_tool
    b = pr[0] @ T_ba @ pr[1]
    truth = held.T_world_tool
    err = [float(np.mean(np.linalg.norm(m[:, :3, 3] - truth[:, :3, 3], axis=1))) for m in (a, b)]
    return _row(
        "end-effector (CMM noise)", 50, t, (int(res.diagnostics["iterations"]), int(pr[2])),
        (err[0], err[1]), float(np.abs(a - b).max()), "mm", 5.0,
    )  # fmt: skip


def run(repeat: int) -> list[Row]:
    """Every case of the benchmark (see the module docstring)."""
    nominal = thesis_robot()
    true = make_true_robot(nominal, thesis_true_errors())
    noise = NoiseModel(passive=Noise("uniform", 0.002))
    held = simulate_session(true, 200, seed=99)
    s50 = simulate_session(true, 50, seed=7, noise=noise)
    s120 = simulate_session(true, 120, seed=7, noise=noise)
    ideal60 = simulate_session(true, 60, seed=7)
    noisy60 = simulate_session(true, 60, seed=7, noise=noise)
    ld, lr, nl = peer_linear_distance, peer_linear_residue, peer_nonlinear

    def lm(robot: Robot, q: np.ndarray) -> Any:
        return peer_nonlinear_least_squares(robot, q, method="lm")

    cases: list[tuple[str, str, Session, Callable[..., Any], float | None, bool]] = [
        ("linear-distance", "linear-distance", s50, ld, 4.0, False),
        ("linear-distance, converged", "linear-distance", s50, ld, None, True),
        ("linear-residue", "linear-residue", s120, lr, 4.0, False),
        ("linear-residue, converged", "linear-residue", s120, lr, None, True),
        ("nonlinear, ideal (peer: Gauss-Newton)", "nonlinear", ideal60, nl, 10.0, False),
        ("nonlinear, ideal (peer: least_squares lm)", "nonlinear", ideal60, lm, 10.0, False),
        ("nonlinear, noisy (peer: Gauss-Newton)", "nonlinear", noisy60, nl, None, False),
        (
            "nonlinear, noisy (peer: least_squares lm)",
            "nonlinear",
            noisy60,
            lm,
            None,
            False,
        ),
    ]
    rows = [
        self_calibration_row(case, method, nominal, sess, held, peer, repeat, goal, conv)
        for case, method, sess, peer, goal, conv in cases
    ]
    return [*rows, end_effector_row(nominal, true, repeat)]


def table(rows: list[Row]) -> str:
    """The rows as a markdown table."""
    out = [
        "| case | poses | parcal wall / CPU ms | peer wall / CPU ms | ratio wall / CPU | goal "
        "| steps parcal / peer | held-out error parcal / peer | held-out ratio (goal ≤ 1.1×) "
        "| max difference |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        goal = f"≥ {r.goal:g}×" if r.goal else "–"
        # issue 14 item 2: within 1.1x of the plain solve held out (meaningful on noisy data)
        held = r.held_out_parcal / r.held_out_peer if r.held_out_peer > 0 else float("nan")
        out.append(
            f"| {r.case} | {r.poses} | {r.parcal_wall_ms:.2f} / {r.parcal_cpu_ms:.2f} "
            f"| {r.peer_wall_ms:.2f} / {r.peer_cpu_ms:.2f} | {r.ratio_wall:.2f}× / "
            f"{r.ratio_cpu:.2f}× | {goal} | {r.steps_parcal} / {r.steps_peer} "
            f"| {r.held_out_parcal:.3g} / {r.held_out_peer:.3g} {r.unit} | {held:.4f}× "
            f"| {r.max_difference:.2g} {r.unit} |"
        )
    return "\n".join(out)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=15, help="timed runs per side (best kept)")
    ap.add_argument("--json", type=Path, help="also write the rows to this file")
    args = ap.parse_args(argv)
    load = os.getloadavg()
    with threadpool_limits(limits=1, user_api="blas"):
        rows = run(args.repeat)
    print(
        f"# {time.strftime('%Y-%m-%d %H:%M')} UTC, Python {platform.python_version()}, "
        f"numpy {np.__version__}, {os.cpu_count()} cores, load {load[0]:.1f} before / "
        f"{os.getloadavg()[0]:.1f} after, best of {args.repeat}, BLAS 1 thread"
    )
    print(table(rows))
    if args.json:
        args.json.write_text(json.dumps([asdict(r) for r in rows], indent=1))


if __name__ == "__main__":
    main()
