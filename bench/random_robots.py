"""Study: each self-calibration method on 30 random robots of the thesis's leg families.

Run: ``.venv/bin/python -m bench.random_robots [--robots 30]``. For every robot of
:func:`calibration.families.random_robot` (seeds 0..n-1: 3-6 legs, revolute and
prismatic actuators, random dimensions), random errors of Tables 6.1-6.2's
magnitudes on every parameter (platform points independent), 60 ideal calibration
poses and 20 held-out ones: the held-out loop-closure error (mm) and passive-joint
error (rad / mm) of each method's result, or its refusal, and its time. Prints a
Markdown table and the counts (docs/beyond-thesis.md keeps a run).
"""

from __future__ import annotations

import argparse
import time

from calibration import families
from calibration.api import CalibrationError, calibrate
from calibration.families import held_out_errors, random_robot
from calibration.simulation import PoseRanges, make_true_robot, random_true_errors, simulate_session

METHODS = ("nonlinear", "linear-distance", "linear-residue")
RANGES = PoseRanges(**families.RANGES)
EXACT = 1e-9


def one(seed: int) -> tuple[str, dict[str, str]]:
    """The robot's name and, per method, ``"exact"``, the errors, or ``"refused: ..."``."""
    rr = random_robot(seed)
    nom = rr.robot
    true = make_true_robot(nom, random_true_errors(nom, seed, common_platform_shift=False))
    cal = simulate_session(true, 60, seed, home=rr.home, ranges=RANGES, max_cond=1000.0)
    val = simulate_session(true, 20, seed + 1000, home=rr.home, ranges=RANGES, max_cond=1000.0)
    out: dict[str, str] = {}
    for m in METHODS:
        t0 = time.perf_counter()
        try:
            res = calibrate(nom, [cal], m)
        except CalibrationError as exc:
            out[m] = f"refused ({exc.field}: {str(exc.reason)[:48]}...)"
            continue
        closure, passive = held_out_errors(res.robot, val.meta["q_true"])
        dt = time.perf_counter() - t0
        tag = "exact" if max(closure, passive) <= EXACT else "NOT exact"
        out[m] = f"{tag} {closure:.0e} mm / {passive:.0e} ({dt:.1f} s)"
    return nom.name.removeprefix("random-"), out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--robots", type=int, default=30)
    n = ap.parse_args().robots
    print("| seed / robot | " + " | ".join(METHODS) + " |")
    print("|---|" + "---|" * len(METHODS))
    counts = {m: {"exact": 0, "refused": 0, "NOT": 0} for m in METHODS}
    for seed in range(n):
        name, out = one(seed)
        print(f"| {name} | " + " | ".join(out[m] for m in METHODS) + " |", flush=True)
        for m in METHODS:
            counts[m][out[m].split()[0]] += 1
    for m in METHODS:
        c = counts[m]
        print(f"{m}: {c['exact']} exact, {c['refused']} refused, {c['NOT']} not exact of {n}")


if __name__ == "__main__":
    main()
