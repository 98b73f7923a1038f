"""Pose planning: time of ``parcal plan`` and the worth of its poses, against random poses.

One run measures, for the section 6.1 robot and two random robots of
:mod:`calibration.families`:

- time: ``calibration.planning.candidates`` (400, seed 0) + ``plan`` (20 poses,
  I criterion), CPU and wall, with the work counted (leg solves, margin-robot
  closure checks); for the thesis robot also ``parcal plan`` itself (a
  subprocess: imports included);
- worth: per seed (20), a true robot (the thesis robot: the errors of Tables
  6.1-6.2; the others: those magnitudes with random signs,
  :func:`calibration.simulation.random_true_errors`), the thesis noise (uniform:
  encoders 0.002 rad, CMM 1 mm / 0.001 rad), one end-effector session of the 20
  planned poses (executed on the true robot, unreachable ones skipped) and one of
  40 random scenario-box poses, each calibrated by the integrated method; the
  held-out error is the mean tool-position error on 50 new scenario poses. The
  reference: the median over the seeds of the random-40 error.

Usage: ``.venv/bin/python bench/planning.py [--seeds 20] [--out bench/out/planning.json]``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from calibration import planning as pl  # noqa: E402
from calibration import simulation as sim  # noqa: E402
from calibration.api import CalibrationError, calibrate  # noqa: E402
from calibration.families import RANGES, random_robot  # noqa: E402
from kinematics import fk  # noqa: E402
from kinematics.io import load_robot  # noqa: E402
from kinematics.robot import Robot  # noqa: E402

THESIS_JSON = ROOT.parent / "shared" / "reference-robot" / "thesis_robot.json"
FULL = sim.NoiseModel(
    passive=sim.Noise("uniform", 0.002),
    cmm_position=sim.Noise("uniform", 1.0),
    cmm_orientation=sim.Noise("uniform", 0.001),
)
#: (seed, legs) of the two other robots (families.random_robot): a 3-leg revolute robot of other
#: dimensions and leg structures, and a 6-leg robot with prismatic actuators (U-P-S type legs).
#: Robots mixing prismatic and revolute actuators are not used: kinematics.singularity's
#: platform-Jacobian condition mixes mm and rad and flags all their poses (condition ~1e5).
#: The third number: largest conditioning of the scenario poses (sample_poses' max_cond); the
#: 6-leg robot needs 1000 (as calibration.families.ideal_case), the 3-leg one works with 30.
OTHERS = ((0, 3, 30.0), (6, None, 1000.0))


def _scaled(r: sim.PoseRanges, f: float) -> sim.PoseRanges:
    return sim.PoseRanges(
        tuple(f * x for x in r.position),  # type: ignore[arg-type]
        tuple(f * x for x in r.rotation),  # type: ignore[arg-type]
    )


def robots() -> list[dict[str, Any]]:
    """The three robots: nominal, home, scenario box, candidate box, true errors per seed."""
    thesis = load_robot(json.loads(THESIS_JSON.read_text()))
    out: list[dict[str, Any]] = [
        {
            "name": "section 6.1 robot",
            "robot": thesis,
            "home": sim.default_home(thesis),
            "box": sim.PoseRanges(),
            "max_cond": 30.0,
            "errors": lambda nom, s: sim.thesis_true_errors(),
        }
    ]
    for seed, legs, max_cond in OTHERS:
        rr = random_robot(seed, n_legs=legs)
        out.append(
            {
                "name": f"random robot {seed} ({len(rr.structures)} legs, "
                + "-".join(rr.structures)
                + ")",
                "robot": rr.robot,
                "home": rr.home,
                "box": sim.PoseRanges(**RANGES),
                "max_cond": max_cond,
                "errors": lambda nom, s: sim.random_true_errors(nom, seed=700 + s),
            }
        )
    return out


def heldout(robot: Robot, true: Robot, ho: Any) -> float:
    """Mean tool-position error (mm) of ``robot`` on the held-out session of ``true``."""
    T_true = true.T_world_base @ ho.meta["T_base_platform_true"] @ true.T_platform_tool
    act = robot.actuated_mask
    res = fk.forward(robot, ho.q[:, act], ho.q[:, ~act])
    T = robot.T_world_base @ res.T_base_platform @ robot.T_platform_tool
    err = np.linalg.norm(T[:, :3, 3] - T_true[:, :3, 3], axis=1)
    err[~res.converged] = np.inf
    return float(np.mean(err))


def calibrated_error(nom: Robot, session: Any, true: Robot, ho: Any) -> float:
    """Held-out error after an integrated calibration; ``inf`` if the calibration refuses."""
    try:
        return heldout(calibrate(nom, [session], "integrated").robot, true, ho)
    except CalibrationError as exc:
        print(f"  calibration refused: {exc}", flush=True)
        return float("inf")


def timed_plan(case: dict[str, Any]) -> tuple[pl.Candidates, pl.Plan, dict[str, Any]]:
    """Candidates (400, seed 0) and the 20-pose I plan, timed."""
    nom, box = case["robot"], case["box"]
    t0, c0 = time.perf_counter(), time.process_time()
    cands = pl.candidates(
        nom,
        400,
        0,
        ranges=_scaled(box, 2.0),
        reference_ranges=box,
        reference_max_cond=case["max_cond"],
        home=case["home"],
    )
    t1, c1 = time.perf_counter(), time.process_time()
    p = pl.plan(nom, cands, 20)
    t2, c2 = time.perf_counter(), time.process_time()
    info = {
        "candidates_wall_s": t1 - t0,
        "candidates_cpu_s": c1 - c0,
        "plan_wall_s": t2 - t1,
        "plan_cpu_s": c2 - c1,
        "work": cands.work,
        "predicted_rms_mm": p.predicted_rms_mm,
        "bound_rms_mm": p.bound_rms_mm,
        "efficiency": p.efficiency,
    }
    return cands, p, info


def worth(case: dict[str, Any], p: pl.Plan, seeds: int) -> dict[str, Any]:
    """Held-out errors of planned 20 and random 40 end-effector sessions, per seed."""
    nom, box, home = case["robot"], case["box"], case["home"]
    planned, random40, lost = [], [], []
    for s in range(seeds):
        true = sim.make_true_robot(nom, case["errors"](nom, s))
        kw: dict[str, Any] = {"kind": "end-effector", "noise": FULL, "home": home, "ranges": box}
        kw["max_cond"] = case["max_cond"]
        ho = sim.simulate_session(true, 50, 5000 + s, **kw)
        sp = pl.session_at(true, p.q, 500 + s, noise=FULL)
        sr = sim.simulate_session(true, 40, 600 + s, **kw)
        lost.append(len(sp.meta["unreachable"]))
        planned.append(calibrated_error(nom, sp, true, ho))
        random40.append(calibrated_error(nom, sr, true, ho))
        print(f"  seed {s}: planned {planned[-1]:.4g}, random 40 {random40[-1]:.4g}", flush=True)
    med_p, med_r = float(np.median(planned)), float(np.median(random40))
    both = np.isfinite(planned) & np.isfinite(random40)  # seeds where both calibrated
    return {
        "planned_20": planned,
        "random_40": random40,
        "median_planned_20": med_p,
        "median_random_40": med_r,
        "planned_wins": int(np.sum(np.array(planned) <= np.array(random40))),
        "refused": {
            "planned_20": int(np.isinf(planned).sum()),
            "random_40": int(np.isinf(random40).sum()),
        },
        "lost_poses": lost,
        "both_calibrated": int(both.sum()),
        "median_planned_20_both": float(np.median(np.asarray(planned)[both])),
        "median_random_40_both": float(np.median(np.asarray(random40)[both])),
        "goal_met": med_p <= med_r,
    }


def cli_time() -> dict[str, float]:
    """Wall and CPU time of ``parcal plan ROBOT.json --poses 20`` (a subprocess)."""
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "poses.json"
        cmd = [str(ROOT / ".venv/bin/parcal"), "plan", str(THESIS_JSON), "--poses", "20"]
        t0 = time.perf_counter()
        r0 = __import__("resource").getrusage(__import__("resource").RUSAGE_CHILDREN)
        subprocess.run([*cmd, "--out", str(out)], check=True, capture_output=True)
        r1 = __import__("resource").getrusage(__import__("resource").RUSAGE_CHILDREN)
        wall = time.perf_counter() - t0
        doc = json.loads(out.read_text())["plan"]
    cpu = (r1.ru_utime + r1.ru_stime) - (r0.ru_utime + r0.ru_stime)
    return {"wall_s": wall, "cpu_s": cpu, "predicted_rms_mm": doc["predicted_rms_mm"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--out", type=Path, default=Path("/tmp/parcal-bench-planning.json"))
    ap.add_argument("--robots", type=int, nargs="*", default=[0, 1, 2], help="0: thesis, 1, 2")
    args = ap.parse_args()
    report: dict[str, Any] = {"cli": cli_time() if 0 in args.robots else None, "robots": []}
    print(f"parcal plan: {report['cli']}", flush=True)
    for i, case in enumerate(robots()):
        if i not in args.robots:
            continue
        _, p, info = timed_plan(case)
        print(f"{case['name']}: {info}", flush=True)
        info.update(worth(case, p, args.seeds))
        info["name"] = case["name"]
        report["robots"].append(info)
        print(
            f"  median planned 20 {info['median_planned_20']:.4g} mm, "
            f"random 40 {info['median_random_40']:.4g} mm, lost {sum(info['lost_poses'])}, "
            f"planned better in {info['planned_wins']} of {args.seeds}, refused {info['refused']}",
            flush=True,
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
