"""Study: each self-calibration method on 30 random robots of the thesis's leg families.

Run: ``.venv/bin/python -m bench.random_robots [--robots 30]``. For every robot of
:func:`calibration.families.random_robot` (seeds 0..n-1: 3-6 legs, revolute and
prismatic actuators, random dimensions), random errors of Tables 6.1-6.2's
magnitudes on every parameter (platform points independent), 60 ideal calibration
poses and 20 held-out ones: the held-out loop-closure error (mm) and passive-joint
error (rad / mm) of each method's result, or its refusal, and its time; with 30 ideal
end-effector poses (tool poses) more, the held-out tool-position error (mm) of nonlinear
then end-effector calibration and of integrated calibration. Prints a
Markdown table and the counts (docs/beyond-thesis.md keeps a run).
"""

from __future__ import annotations

import argparse
import time
from typing import Any

from calibration.api import CalibrationError, calibrate
from calibration.families import held_out_errors, ideal_case, tool_errors
from calibration.nonlinear import has_scale_gauge

METHODS = ("nonlinear", "linear-distance", "linear-residue")
EXACT = 1e-9


TOOL_METHODS = ("nonlinear+end-effector", "integrated")


def _tool(m: str, nom: Any, true: Any, cal: Any, ee: Any, val: Any) -> str:
    """Held-out tool error of ``m`` ("exact" <= 1e-8 mm), or its refusal."""
    t0 = time.perf_counter()
    try:
        if m == "integrated":
            robot = calibrate(nom, [cal, ee], m).robot
        else:  # a known length where the angles cannot see the scale (all-revolute)
            opts: dict[str, Any] = {"max_rotation_rad": 3.0}
            if has_scale_gauge(nom):
                opts["known_length"] = {"legs": [1, 2], "mm": float(true.distances[0])}
            robot = calibrate(
                calibrate(nom, [cal], "nonlinear", opts).robot, [ee], "end-effector"
            ).robot
    except CalibrationError as exc:
        return f"refused ({exc.field}: {str(exc.reason)[:48]}...)"
    err = tool_errors(robot, true, val.meta["q_true"], val.meta["T_base_platform_true"])
    tag = "exact" if err <= 1e-8 else "NOT exact"
    return f"{tag} {err:.0e} mm ({time.perf_counter() - t0:.1f} s)"


def one(seed: int) -> tuple[str, dict[str, str]]:
    """The robot's name and, per method, ``"exact"``, the errors, or ``"refused: ..."``."""
    c = ideal_case(seed)
    nom, true, cal, val, ee, tool_val = (
        c.nominal, c.true, c.calibration, c.validation, c.end_effector, c.tool_validation
    )  # fmt: skip
    out: dict[str, str] = {m: _tool(m, nom, true, cal, ee, tool_val) for m in TOOL_METHODS}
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
    cols = (*METHODS, *TOOL_METHODS)
    print("| seed / robot | " + " | ".join(cols) + " |")
    print("|---|" + "---|" * len(cols))
    counts = {m: {"exact": 0, "refused": 0, "NOT": 0} for m in cols}
    for seed in range(n):
        name, out = one(seed)
        print(f"| {name} | " + " | ".join(out[m] for m in cols) + " |", flush=True)
        for m in cols:
            counts[m][out[m].split()[0]] += 1
    for m in cols:
        c = counts[m]
        print(f"{m}: {c['exact']} exact, {c['refused']} refused, {c['NOT']} not exact of {n}")


if __name__ == "__main__":
    main()
