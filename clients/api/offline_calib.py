"""``parcal simulate`` and ``parcal calibrate``: offline calibration commands.

``parcal simulate ROBOT.json --out DIR`` builds a virtual true robot (nominal +
errors), samples poses inside its workspace and writes the measurements as
``parcal.session/1`` files plus ``truth.json`` (``parcal.truth/1``: the true
robot, its errors, the true platform poses of every session).

``parcal calibrate ROBOT.json SESSION.json [...] --method M [--validate S.json]
--out RESULT.json`` runs :func:`calibration.api.calibrate` and writes a
``parcal.result/1`` document (``shared/formats/README.md``), with the metrics
of :func:`calibration.metrics.evaluate` before and after calibration on the
calibration data and on the held-out validation sessions.

Bad input ends the command with one line ``parcal: <file>: <field>: <reason>``
and exit code 2 (:func:`clients.api.cli_util.fail`).
"""

from __future__ import annotations

import re
import time
from pathlib import Path
from typing import Annotated, Any

import typer

from clients.api.cli_util import (
    fail,
    load_robot_file,
    load_session_file,
    parse_options,
    write_json,
)

KINDS = ("self-calibration", "end-effector")


# ------------------------------------------------------------------ parsing
def _noise(text: str, option: str) -> Any:
    from calibration.simulation import Noise

    try:
        return Noise.parse(text)
    except ValueError as exc:
        fail(f"{option}: {exc}")


def _cmm_noise(text: str) -> tuple[Any, Any]:
    """``none`` or ``KIND:POS_MM,ORIENT_RAD`` (one magnitude for both parts is refused)."""
    from calibration.simulation import Noise

    t = text.strip().lower()
    if t in ("", "none", "0"):
        return Noise(), Noise()
    kind, sep, mags = t.partition(":")
    parts = mags.split(",")
    if not sep or len(parts) != 2:
        fail(f"--cmm-noise: {text!r}: expected none or KIND:POSITION_MM,ORIENTATION_RAD")
    try:
        return Noise.parse(f"{kind}:{parts[0]}"), Noise.parse(f"{kind}:{parts[1]}")
    except ValueError as exc:
        fail(f"--cmm-noise: {exc}")


def _errors(spec: str, robot: Any, seed: int) -> Any:
    from calibration.simulation import TrueErrors, random_true_errors, thesis_true_errors

    s = spec.strip().lower()
    if s == "thesis":
        e = thesis_true_errors()
        try:
            e.check(robot)
        except ValueError as exc:
            fail(f"--errors thesis: the preset errors do not fit this robot ({exc})")
        return e
    if s == "none":
        return TrueErrors.zeros(robot)
    m = re.fullmatch(r"random(?::(.+))?", s)
    if m is None:
        fail(f"--errors: {spec!r}: expected thesis, none or random[:SCALE]")
    try:
        scale = float(m.group(1)) if m.group(1) is not None else 1.0
        return random_true_errors(robot, seed=seed, scale=scale)
    except ValueError as exc:
        fail(f"--errors: {spec!r}: {exc}")


def _noise_model(noise: str, actuated_noise: str, cmm_noise: str) -> Any:
    """The :class:`~calibration.simulation.NoiseModel` of ``simulate``'s noise options."""
    from calibration.simulation import NoiseModel

    return NoiseModel(
        passive=_noise(noise, "--noise"),
        actuated=_noise(actuated_noise, "--actuated-noise"),
        cmm_position=_cmm_noise(cmm_noise)[0],
        cmm_orientation=_cmm_noise(cmm_noise)[1],
    )


def _session_plan(
    poses: int, sessions: int, validation_poses: int, seed: int
) -> list[tuple[str, int, int]]:
    """``(file name, poses, seed)`` of each session ``simulate`` writes (counts checked)."""
    for name, v, lo in (("--poses", poses, 1), ("--sessions", sessions, 1)):
        if v < lo:
            fail(f"{name}: {v} must be >= {lo}")
    if validation_poses < 0:
        fail(f"--validation-poses: {validation_poses} must be >= 0")
    plan = [
        (f"session_{k + 1}.json" if sessions > 1 else "session.json", poses, seed + 1 + k)
        for k in range(sessions)
    ]
    if validation_poses:
        plan.append(("validation.json", validation_poses, seed + 1001))
    return plan


# ----------------------------------------------------------------- commands
_HELP = {
    "errors": "thesis (Tables 6.1-6.2), none, or random[:SCALE].",
    "noise": "Passive-encoder noise: none, uniform:A, gauss:SIGMA (rad).",
    "cmm_noise": "CMM noise (eq. 6.1): none or KIND:POS_MM,ORIENT_RAD.",
    "known_platform_poses": "Write the true T_base_platform (sec. 6.1.4).",
}


def simulate(
    robot_path: Annotated[Path, typer.Argument(metavar="ROBOT.json", help="Nominal robot.")],
    out: Annotated[Path, typer.Option("--out", help="Output directory.")],
    poses: Annotated[int, typer.Option("--poses", help="Poses per session.")] = 50,
    sessions: Annotated[int, typer.Option("--sessions", help="Calibration sessions.")] = 1,
    validation_poses: Annotated[
        int,
        typer.Option("--validation-poses", help="Poses of a held-out validation.json (0: none)."),
    ] = 0,
    kind: Annotated[
        str, typer.Option("--kind", help="self-calibration or end-effector.")
    ] = "self-calibration",
    errors: Annotated[str, typer.Option("--errors", help=_HELP["errors"])] = "thesis",
    noise: Annotated[str, typer.Option("--noise", help=_HELP["noise"])] = "none",
    actuated_noise: Annotated[
        str, typer.Option("--actuated-noise", help="Noise on the actuated commands (rad).")
    ] = "none",
    cmm_noise: Annotated[str, typer.Option("--cmm-noise", help=_HELP["cmm_noise"])] = "none",
    known_platform_poses: Annotated[
        bool, typer.Option("--known-platform-poses", help=_HELP["known_platform_poses"])
    ] = False,
    seed: Annotated[int, typer.Option("--seed", help="Seed of errors, poses and noise.")] = 0,
) -> None:
    """Simulate measurement sessions on a virtual robot with kinematic errors."""
    from calibration.simulation import (
        default_home,
        make_true_robot,
        simulate_session,
        truth_document,
    )

    if kind not in KINDS:
        fail(f"--kind: {kind!r} must be one of {', '.join(KINDS)}")
    plan = _session_plan(poses, sessions, validation_poses, seed)
    nominal = load_robot_file(robot_path)
    model = _noise_model(noise, actuated_noise, cmm_noise)
    err = _errors(errors, nominal, seed)
    true = make_true_robot(nominal, err)
    try:
        home = default_home(true)
    except ValueError as exc:
        fail(f"{robot_path}: {exc}")
    truth = truth_document(nominal, true, err)
    truth["seed"] = seed
    truth["errors_spec"] = errors
    truth["noise"] = model.to_dict()
    truth["sessions"] = {}
    for name, n, s in plan:
        try:
            sess = simulate_session(
                true,
                n,
                s,
                kind=kind,  # type: ignore[arg-type]
                noise=model,
                home=home,
                known_platform_poses=known_platform_poses,
                robot_name=nominal.name,
            )
        except ValueError as exc:
            fail(f"{robot_path}: {exc}")
        write_json(out / name, sess.to_dict(nominal))
        truth["sessions"][name] = {
            "seed": s,
            "n_poses": n,
            "T_base_platform": sess.meta["T_base_platform_true"].tolist(),
            "joint_values": nominal.nest_q(sess.meta["q_true"]),
        }
    write_json(out / "truth.json", truth)
    print(f"wrote {len(plan)} session file(s) and truth.json to {out}")


def field_to_file(field: str, robot_path: Path, session_paths: list[Path]) -> str:
    """``sessions[k].x`` -> ``<file k>: x``; ``sessions`` (all of them: too few poses, ...)
    -> the session files; other fields are reported against ROBOT.json."""
    m = re.match(r"sessions\[(\d+)\]\.?(.*)", field)
    if m and int(m.group(1)) < len(session_paths):
        rest = m.group(2) or "(document)"
        return f"{session_paths[int(m.group(1))]}: {rest}"
    if field == "sessions" and session_paths:
        return ", ".join(str(p) for p in session_paths)
    if field.startswith("method"):
        return "--method"
    if field.startswith("options"):
        return f"--option: {field}"
    return f"{robot_path}: {field}" if field else str(robot_path)


def calibrate(
    robot_path: Annotated[Path, typer.Argument(metavar="ROBOT.json", help="Nominal robot.")],
    session_paths: Annotated[
        list[Path], typer.Argument(metavar="SESSION.json...", help="Calibration sessions.")
    ],
    method: Annotated[str, typer.Option("--method", help="Identification method.")],
    out: Annotated[Path, typer.Option("--out", help="RESULT.json to write.")],
    validate: Annotated[
        list[Path] | None,
        typer.Option("--validate", help="Held-out session(s) for validation metrics."),
    ] = None,
    option: Annotated[
        list[str] | None, typer.Option("--option", help="Method option KEY=VALUE (JSON value).")
    ] = None,
    full: Annotated[
        bool, typer.Option("--full", help="Also write identified errors, diagnostics, residuals.")
    ] = False,
) -> None:
    """Identify the kinematic errors from measurement sessions."""
    from calibration.api import CalibrationError, Cancelled, methods
    from calibration.api import calibrate as run
    from calibration.metrics import evaluate
    from calibration.result import jsonable, to_result_document

    t_start = time.perf_counter()
    known = methods()
    if method not in known:
        fail(f"--method: unknown method {method!r}; known: {', '.join(known) or '(none)'}")
    robot = load_robot_file(robot_path)
    sessions = [load_session_file(p, robot) for p in session_paths]
    val_paths = list(validate or [])
    val = [load_session_file(p, robot) for p in val_paths]
    opts = parse_options(list(option or []))
    t0 = time.perf_counter()
    try:
        res = run(robot, sessions, method=method, options=opts)
    except CalibrationError as exc:
        fail(f"{field_to_file(exc.field, robot_path, list(session_paths))}: {exc.reason}")
    except Cancelled as exc:
        fail(f"{method}: {exc}")
    except (ValueError, ArithmeticError) as exc:
        fail(f"{method}: calibration failed: {exc}")
    wall = time.perf_counter() - t0
    res.timings.setdefault("identification_s", wall)
    try:
        cal_m = res.metrics.setdefault("calibration", {})
        ev = {"before": evaluate(robot, sessions), "after": evaluate(res.robot, sessions)}
        cal_m.setdefault("evaluation", ev)
        if val:
            val_m = res.metrics.setdefault("validation", {})
            val_m.setdefault(
                "evaluation", {"before": evaluate(robot, val), "after": evaluate(res.robot, val)}
            )
    except ValueError as exc:
        fail(f"{val_paths[0] if val_paths else robot_path}: {exc}")
    try:
        doc = to_result_document(res, full=full)
    except ValueError as exc:
        fail(f"{method}: result: {exc}")
    write_json(out, jsonable(doc))
    val_ev = res.metrics.get("validation", {}).get("evaluation")
    print(accuracy_table(cal_m["evaluation"], val_ev))
    ident = float(res.timings.get("identification_s", wall))
    print(
        f"{method}: identification {ident:.3g} s, {time.perf_counter() - t_start:.3g} s in all "
        f"(reading, identification, evaluation); wrote {out}"
    )


#: The rows of ``calibrate``'s accuracy table: metric of calibration.metrics.evaluate, label.
TABLE_ROWS = (
    ("leg_end_distance_error_mm", "leg-end distance error (mm)"),
    ("tool_position_deviation_mm", "tool position deviation (mm)"),
    ("tool_orientation_deviation_rad", "tool orientation deviation (rad)"),
    ("passive_residue", "passive-joint residue (rad)"),
)


def accuracy_table(cal: dict[str, Any], val: dict[str, Any] | None) -> str:
    """The before/after table that ``calibrate`` prints: mean and max of each metric of
    :func:`calibration.metrics.evaluate` on the calibration poses and (``val``) the held-out
    ones. ``cal`` and ``val`` are ``{"before": ..., "after": ...}`` evaluations."""
    parts = [("calibration", cal)] + ([("held-out", val)] if val else [])
    head = ["", ""] + [f"{name} ({ev['after'].get('n_poses', '?')} poses)" for name, ev in parts]
    rows = [
        ["", ""] + [x for _ in parts for x in ("before", "after")],
    ]
    for key, label in TABLE_ROWS:
        if not all(
            isinstance(ev[w].get(key), dict) for _, ev in parts for w in ("before", "after")
        ):
            continue
        for stat in ("mean", "max"):
            cells = [f"{ev[w][key][stat]:.4g}" for _, ev in parts for w in ("before", "after")]
            rows.append([label if stat == "mean" else "", stat, *cells])
    lw = max(len(r[0]) for r in rows)
    cw = max(10, *(len(c) for r in rows for c in r[2:]))
    group = 2 * cw + 2
    lines = [f"{'':<{lw}}  {'':<4}  " + "  ".join(f"{h:>{group}}" for h in head[2:])]
    lines += [f"{r[0]:<{lw}}  {r[1]:<4}  " + "  ".join(f"{c:>{cw}}" for c in r[2:]) for r in rows]
    return "\n".join(line.rstrip() for line in lines)


def register(app: typer.Typer) -> None:
    """Add ``simulate`` and ``calibrate`` to the ``parcal`` command."""
    app.command("simulate")(simulate)
    app.command("calibrate")(calibrate)
