"""Integrated calibration against the information floor of its tool measurements (issue 14.2).

Run: ``.venv/bin/python -m bench.integrated_floor [--seeds 10]``. Two robots: the
section 6.1 robot with the Table 6.1-6.2 errors, and a 3-leg random robot of other
dimensions (:func:`calibration.families.random_robot`, seed 18: three RrR-family legs,
random errors of the same magnitudes on every parameter, platform points
independent). Per noise seed: 50 self-calibration poses (passive encoders uniform
+-0.002 rad), 50 end-effector poses (the same encoders, CMM uniform +-1 mm /
+-0.001 rad per component of eq. 6.1), 50 held-out poses. Printed per robot:

- ``integrated``: held-out tool-position error (mm, FK of the exact actuated
  commands by the calibrated robot, against the true tool position) of
  ``calibrate(nominal, [self, end-effector], "integrated")``;
- ``floor``: the same error of end-effector calibration given the EXACT platform
  poses T_{B,A} of the 50 end-effector poses and the same tool measurements, its
  held-out prediction with the true legs (the reference of issue 14, item 2);
- the linearised least-squares covariance of both estimators at the true robot
  (Gauss-Markov ``sigma^2 (J^T J)^+``; the Cramer-Rao bound for Gaussian noise of
  the same variance) propagated to the held-out tool positions:
  ``sqrt(mean_k trace(G_k Cov G_k^T))``, the predicted RMS error;
- the ratios: integrated / floor (measured), integrated / its own bound
  (measured: how close the estimator is to the best its data allow), and
  bound(integrated) / bound(floor) (the information the exact platform poses add).

Both errors are RMS over all held-out poses of all seeds (the bounds predict RMS;
means are printed too). ``--quick``: 3 seeds.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from calibration import uncertainty as un
from calibration.api import calibrate
from calibration.families import RANGES, random_robot
from calibration.session import Session
from calibration.simulation import (
    Noise,
    NoiseModel,
    PoseRanges,
    make_true_robot,
    random_true_errors,
    simulate_session,
    thesis_true_errors,
)
from kinematics import fk, se3
from kinematics.examples import thesis_robot
from kinematics.robot import Robot
from kinematics.se3 import Array

ENC = NoiseModel(passive=Noise("uniform", 0.002))
FULL = NoiseModel(
    passive=Noise("uniform", 0.002),
    cmm_position=Noise("uniform", 1.0),
    cmm_orientation=Noise("uniform", 0.001),
)
SIGMA_POS, SIGMA_ROT = 1.0 / np.sqrt(3.0), 0.001 / np.sqrt(3.0)


@dataclass(frozen=True)
class Scenario:
    """A nominal and a true robot, and how their poses are sampled."""

    name: str
    nominal: Robot
    true: Robot
    sampling: dict[str, Any]


def scenarios() -> list[Scenario]:
    """The section 6.1 robot (Tables 6.1-6.2) and a 3-leg random robot (seed 18)."""
    nom = thesis_robot()
    out = [Scenario("section 6.1 robot", nom, make_true_robot(nom, thesis_true_errors()), {})]
    rr = random_robot(18, n_legs=3)
    nom2 = rr.robot
    true2 = make_true_robot(nom2, random_true_errors(nom2, 18, common_platform_shift=False))
    box = {"home": rr.home, "ranges": PoseRanges(**RANGES), "max_cond": 1000.0}
    out.append(Scenario(f"random robot 18 ({nom2.name})", nom2, true2, box))
    return out


def tool_position_errors(robot: Robot, true: Robot, ho: Session) -> Array:
    """|p_E predicted - p_E true| (P,) mm at ``ho``'s poses, FK of the exact commands."""
    q = ho.meta["q_true"]
    act = robot.actuated_mask
    res = fk.forward(robot, q[:, act], q[:, ~act], tol=1e-12)
    T = robot.T_world_base @ res.T_base_platform @ robot.T_platform_tool
    Tt = true.T_world_base @ ho.meta["T_base_platform_true"] @ true.T_platform_tool
    e = np.linalg.norm(T[:, :3, 3] - Tt[:, :3, 3], axis=1)
    return np.where(res.converged, e, np.inf)


def integrated_bound(true: Robot, sc: Session, ee: Session, ho: Session) -> float:
    """Predicted RMS held-out tool error (mm) of integrated calibration: its linearised
    covariance at the true robot (exact readings and tool poses) through the FK."""
    T_ee = true.T_world_base @ ee.meta["T_base_platform_true"] @ true.T_platform_tool
    sessions = [Session(sc.kind, sc.meta["q_true"]), Session(ee.kind, ee.meta["q_true"], T_ee)]
    cov = un.covariance(true, sessions)
    pred = un.tool_prediction(cov, ho.meta["q_true"])
    return float(np.sqrt(np.mean(np.trace(pred.cov, axis1=1, axis2=2))))


def _frame_rows(true: Robot, T_ba: Array) -> Array:
    """Eq. 5.55 per pose, ``[I, Ad(T_{B0,A})]`` (P, 6, 12)."""
    J = np.zeros((T_ba.shape[0], 6, 12))
    J[:, :, :6] = np.eye(6)
    J[:, :, 6:] = se3.adjoint(true.T_world_base @ T_ba)
    return J


def floor_bounds(true: Robot, ee: Session, ho: Session) -> tuple[float, float]:
    """Predicted RMS held-out tool errors (mm) of end-effector calibration with exact T_{B,A}.

    12 parameters (dt_{B0,B}, dt_{A,E}); per pose ``Y = [I, Ad(T_{B0,A})] x`` (eq. 5.55),
    noise ``Sigma = diag(sigma_pos^2 I, sigma_rot^2 I)`` per pose. Returns (weighted least
    squares: ``(J^T Sigma^-1 J)^-1``, the Cramer-Rao bound of the floor; unweighted as
    eq. 5.57: the sandwich ``(J^T J)^-1 J^T Sigma J (J^T J)^-1``). Held out
    ``dp_E = v - p_E x w`` of the tool twist.
    """
    J = _frame_rows(true, ee.meta["T_base_platform_true"]).reshape(-1, 12)
    var = np.tile([SIGMA_POS**2] * 3 + [SIGMA_ROT**2] * 3, ee.q.shape[0])
    weighted = np.linalg.inv(J.T @ (J / var[:, None]))
    H = np.linalg.inv(J.T @ J)
    unweighted = H @ (J.T @ (J * var[:, None])) @ H
    T_ba = ho.meta["T_base_platform_true"]
    Jh = _frame_rows(true, T_ba)
    pE = (true.T_world_base @ T_ba @ true.T_platform_tool)[:, :3, 3]
    G = Jh[:, :3] - se3.hat3(pE) @ Jh[:, 3:]
    out = []
    for cov in (weighted, unweighted):
        C = G @ cov @ np.swapaxes(G, 1, 2)
        out.append(float(np.sqrt(np.mean(np.trace(C, axis1=1, axis2=2)))))
    return out[0], out[1]


def run(sc_: Scenario, seeds: list[int]) -> dict[str, Any]:
    """Errors and bounds of ``sc_`` over ``seeds`` (one row per seed)."""
    nom, true, kw = sc_.nominal, sc_.true, sc_.sampling
    legs_true = true.replace(T_world_base=nom.T_world_base, T_platform_tool=nom.T_platform_tool)
    e_int, e_floor, e_w, rows = [], [], [], []
    for s in seeds:
        sc = simulate_session(true, 50, s, noise=ENC, **kw)
        ee = simulate_session(true, 50, s + 100, kind="end-effector", noise=FULL, **kw)
        ho = simulate_session(true, 50, s + 1000, kind="end-effector", **kw)
        t0 = time.perf_counter()
        res = calibrate(nom, [sc, ee], "integrated")
        dt = time.perf_counter() - t0
        ei = tool_position_errors(res.robot, true, ho)
        known = Session(
            "end-effector", ee.q, ee.T_world_tool, T_base_platform=ee.meta["T_base_platform_true"]
        )
        ef = tool_position_errors(calibrate(legs_true, [known], "end-effector").robot, true, ho)
        weighted = {"sigma_position_mm": SIGMA_POS, "sigma_orientation_rad": SIGMA_ROT}
        rw = calibrate(legs_true, [known], "end-effector", weighted)
        ew = tool_position_errors(rw.robot, true, ho)
        e_int.append(ei)
        e_floor.append(ef)
        e_w.append(ew)
        d = res.diagnostics
        b_w, b_u = floor_bounds(true, ee, ho)
        rows.append(
            {
                "seed": s,
                "integrated_rms": float(np.sqrt(np.mean(ei**2))),
                "floor_rms": float(np.sqrt(np.mean(ef**2))),
                "weighted_floor_rms": float(np.sqrt(np.mean(ew**2))),
                "bound_integrated": integrated_bound(true, sc, ee, ho),
                "bound_floor": b_u,
                "bound_weighted_floor": b_w,
                "status": d["status"],
                "iterations": d["iterations"],
                "sigma0": d["sigma0"],
                "seconds": dt,
            }
        )
    out: dict[str, Any] = {"rows": rows}
    for key, e in (("integrated", e_int), ("floor", e_floor), ("weighted_floor", e_w)):
        a = np.concatenate(e)
        out[f"{key}_rms"] = float(np.sqrt(np.mean(a**2)))
        out[f"{key}_mean"] = float(np.mean(a))
    for key in ("bound_integrated", "bound_floor", "bound_weighted_floor"):
        out[key] = float(np.sqrt(np.mean([r[key] ** 2 for r in rows])))
    return out


def report(name: str, r: dict[str, Any]) -> list[str]:
    """Markdown: per-seed table, then the pooled errors, bounds and ratios."""
    L = [f"## {name}", ""]
    L.append(
        "| seed | integrated | floor (eq. 5.57) | floor (weighted) | bound integrated "
        "| bound floor (eq. 5.57) | bound floor (weighted) | status | it | sigma0 | s |"
    )
    L.append("|---|---|---|---|---|---|---|---|---|---|---|")
    for w in r["rows"]:
        L.append(
            f"| {w['seed']} | {w['integrated_rms']:.4f} | {w['floor_rms']:.4f} | "
            f"{w['weighted_floor_rms']:.4f} | {w['bound_integrated']:.4f} | "
            f"{w['bound_floor']:.4f} | {w['bound_weighted_floor']:.4f} | {w['status']} | "
            f"{w['iterations']} | {w['sigma0']:.3f} | {w['seconds']:.2f} |"
        )
    ri, rf, rw = r["integrated_rms"], r["floor_rms"], r["weighted_floor_rms"]
    L += [
        "",
        "Held-out tool-position error, RMS (mean) over all poses and seeds, mm: "
        f"integrated {ri:.4f} ({r['integrated_mean']:.4f}); floor, thesis end-effector "
        f"calibration (eq. 5.57, unweighted) {rf:.4f} ({r['floor_mean']:.4f}); floor, "
        f"weighted end-effector calibration {rw:.4f} ({r['weighted_floor_mean']:.4f}).",
        "",
        "| ratio | measured | predicted (bounds) |",
        "|---|---|---|",
        f"| integrated / floor (eq. 5.57) | {ri / rf:.3f} | "
        f"{r['bound_integrated'] / r['bound_floor']:.3f} |",
        f"| integrated / floor (weighted) | {ri / rw:.3f} | "
        f"{r['bound_integrated'] / r['bound_weighted_floor']:.3f} |",
        f"| integrated / its bound | {ri / r['bound_integrated']:.3f} | 1 |",
        f"| floor (eq. 5.57) / its bound | {rf / r['bound_floor']:.3f} | 1 |",
        f"| floor (weighted) / its bound | {rw / r['bound_weighted_floor']:.3f} | 1 |",
        "",
    ]
    return L


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args(argv)
    seeds = list(range(1, 1 + (3 if a.quick else a.seeds)))
    t0 = time.perf_counter()
    load = Path("/proc/loadavg").read_text().split()[:3] if os.path.exists("/proc/loadavg") else []
    out = [f"seeds {seeds}; load {' '.join(load)}", ""]
    for sc_ in scenarios():
        out += report(sc_.name, run(sc_, seeds))
        print("\n".join(out[-12:]), flush=True)
    out.append(f"wall {time.perf_counter() - t0:.0f} s")
    print("\n".join(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
