"""Offline commands beyond the thesis: identifiability, pose planning, uncertainty, singularity.

- ``parcal identifiability ROBOT.json SESSION.json... [--model integrated|nonlinear]
  [--option K=V] [--out REPORT.json]``: base parameters, gauge, singular values
  (:mod:`calibration.identifiability`).
- ``parcal plan ROBOT.json --poses K --candidates M --seed S --out POSES.json
  [--criterion i|d|a]``: k poses out of M candidates (:mod:`calibration.planning`),
  written as ``parcal.poses/1`` with the nominal joints and the plan's indices.
  Default ``i`` (I-optimal: least mean predicted tool-position variance over the
  working region; as good as or better than ``d`` on held-out poses,
  docs/beyond-thesis.md section 3).
- ``parcal uncertainty ROBOT.json RESULT.json SESSION.json... [--at SESSION.json]
  [--level 0.95] [--option K=V] --out UNC.json``: parameter standard deviations
  of an integrated calibration and the predicted tool positions / leg-end
  distances with bounds at the poses of ``--at`` (default: the calibration
  poses) (:mod:`calibration.uncertainty`).
- ``parcal singularity ROBOT.json --png OUT.png [--z Z ...] [--extent MM]
  [--grid N] [--session SESSION.json] [--out REPORT.json]``: platform-Jacobian
  condition maps and flagged poses (:mod:`kinematics.singularity`).

Bad input ends with one line ``parcal: <file or option>: <field>: <reason>``
and exit code 2.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any

import typer

from clients.api.cli_util import (
    fail,
    load_robot_file,
    load_session_file,
    parse_options,
    read_json,
    write_bytes,
    write_json,
)
from clients.api.offline_calib import field_to_file


def identifiability(
    robot_path: Annotated[Path, typer.Argument(metavar="ROBOT.json", help="Nominal robot.")],
    session_paths: Annotated[
        list[Path], typer.Argument(metavar="SESSION.json...", help="Measurement sessions.")
    ],
    model: Annotated[
        str | None,
        typer.Option(
            "--method",
            "--model",
            help="nonlinear (the self-calibration model, 63 parameters) or integrated (84, "
            "needs measured tool poses). Default: nonlinear when every session is a "
            "self-calibration, else integrated.",
        ),
    ] = None,
    option: Annotated[
        list[str] | None, typer.Option("--option", help="Integrated-method option KEY=VALUE.")
    ] = None,
    out: Annotated[Path | None, typer.Option("--out", help="REPORT.json to write.")] = None,
) -> None:
    """Which parameters (combinations) the poses of the sessions can identify."""
    from calibration.api import CalibrationError
    from calibration.identifiability import for_sessions

    if model is not None and model not in ("integrated", "nonlinear"):
        fail(f"--method/--model: {model!r} must be nonlinear or integrated")
    robot = load_robot_file(robot_path)
    sessions = [load_session_file(p, robot) for p in session_paths]
    if model is None:
        self_cal = all(s.kind == "self-calibration" for s in sessions)
        model = "nonlinear" if self_cal else "integrated"
    opts = parse_options(list(option or []))
    try:
        rep = for_sessions(robot, sessions, model, opts)  # type: ignore[arg-type]
    except CalibrationError as exc:
        fail(f"{field_to_file(exc.field, robot_path, list(session_paths))}: {exc.reason}")
    except ValueError as exc:
        fail(f"{robot_path}: {exc}")
    doc = {"format": "parcal.identifiability/1", "model": model, **rep.to_dict()}
    if out is not None:
        write_json(out, doc)
    hint = ""
    if (
        not rep.consistent
        and model == "integrated"
        and all(s.kind == "self-calibration" for s in sessions)
    ):
        hint = (
            " (self-calibration sessions only: the integrated model needs measured tool "
            "poses; --method nonlinear analyses the self-calibration model)"
        )
    print(
        f"{model}: {rep.rank} of {rep.n_parameters} parameters identifiable "
        f"(expected {rep.expected_rank}, gauge {rep.n_parameters - rep.rank}); "
        f"condition {rep.indices['condition']:.3g}; "
        + ("consistent with the gauge" if rep.consistent else "POSES TOO POOR")
        + hint
    )


def plan(
    robot_path: Annotated[Path, typer.Argument(metavar="ROBOT.json", help="Nominal robot.")],
    poses: Annotated[int, typer.Option("--poses", help="Poses to choose (k).")],
    out: Annotated[Path, typer.Option("--out", help="POSES.json to write.")],
    candidates: Annotated[int, typer.Option("--candidates", help="Candidates (M).")] = 400,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the candidates.")] = 0,
    criterion: Annotated[
        str,
        typer.Option(
            "--criterion",
            help="i: I-optimal (mean predicted tool-position variance, default), "
            "d: D-optimal (log det), a: A-optimal.",
        ),
    ] = "i",
    max_condition: Annotated[
        float, typer.Option("--max-condition", help="Drop candidates above this condition.")
    ] = 100.0,
) -> None:
    """Plan measurement poses maximising an observability criterion."""
    import numpy as np

    from calibration.planning import candidates as make_candidates
    from calibration.planning import plan as make_plan

    crit = criterion.upper()
    if crit not in ("D", "A", "I"):
        fail(f"--criterion: {criterion!r} must be i, d or a")
    if candidates < 1:
        fail(f"--candidates: {candidates} must be a positive integer")
    if not 1 <= poses <= candidates:
        fail(f"--poses: {poses} must be between 1 and --candidates ({candidates})")
    if not np.isfinite(max_condition) or max_condition < 1:
        fail(f"--max-condition: {max_condition} must be a number >= 1")
    robot = load_robot_file(robot_path)
    try:
        with _plan_progress() as tell:
            c = make_candidates(robot, candidates, seed, max_condition=max_condition, progress=tell)
            p = make_plan(robot, c, poses, criterion=crit, progress=tell)  # type: ignore[arg-type]
    except ValueError as exc:
        fail(f"{robot_path}: {exc}")
    doc = p.to_document(robot)
    doc["plan"]["candidates"] = c.n
    doc["plan"]["dropped_near_singular"] = c.dropped
    doc["plan"]["seed"] = seed
    write_json(out, doc)
    ob = p.indices_observability
    print(
        f"plan: {poses} of {c.n} candidates ({crit}-optimal, {p.swaps} exchanges); "
        f"predicted RMS tool error {p.predicted_rms_mm:.3g} mm (the best {poses} of the "
        f"candidates: {p.bound_rms_mm:.3g} mm at least, efficiency {p.efficiency:.2f}); "
        f"O1 {ob['o1']:.4g}, condition {ob['condition']:.4g}; wrote {out}"
    )


@contextmanager
def _plan_progress() -> Iterator[Callable[[str, int, int], None]]:
    """A progress bar on stderr, one row per stage of the planning (candidates, plan)."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    columns = (TextColumn("{task.description:<11}"), BarColumn(), MofNCompleteColumn())
    with Progress(*columns, TimeElapsedColumn(), console=Console(file=sys.stderr)) as bar:
        tasks: dict[str, Any] = {}
        totals: dict[str, int] = {}

        def finish() -> None:
            for name, task in tasks.items():
                bar.update(task, completed=totals[name])

        def tell(stage: str, done: int, total: int) -> None:
            if stage not in tasks:
                finish()  # a stage is over when the next one starts
                tasks[stage] = bar.add_task(stage, total=total)
            totals[stage] = total
            bar.update(tasks[stage], completed=done, total=total)

        yield tell
        finish()  # the planning is done: so is every stage


def uncertainty(
    robot_path: Annotated[Path, typer.Argument(metavar="ROBOT.json", help="Nominal robot.")],
    result_path: Annotated[
        Path, typer.Argument(metavar="RESULT.json", help="Result of --method integrated.")
    ],
    session_paths: Annotated[
        list[Path], typer.Argument(metavar="SESSION.json...", help="The calibration sessions.")
    ],
    out: Annotated[Path, typer.Option("--out", help="UNCERTAINTY.json to write.")],
    at: Annotated[
        Path | None, typer.Option("--at", help="Session whose poses to predict (default: all).")
    ] = None,
    level: Annotated[float, typer.Option("--level", help="Confidence level.")] = 0.95,
    posterior: Annotated[
        bool, typer.Option("--posterior", help="Scale by the a-posteriori variance factor.")
    ] = False,
    option: Annotated[
        list[str] | None, typer.Option("--option", help="Integrated option KEY=VALUE (sigmas).")
    ] = None,
) -> None:
    """Parameter covariance and predicted accuracy of an integrated calibration."""
    import numpy as np

    from calibration.api import CalibrationError
    from calibration.result import from_result_document, jsonable
    from calibration.uncertainty import covariance, distance_prediction, tool_prediction

    if not 0.0 < level < 1.0:
        fail(f"--level: {level} must be in (0, 1)")
    robot = load_robot_file(robot_path)
    doc = read_json(result_path)
    try:
        cal = from_result_document(doc)
    except ValueError as exc:
        fail(f"{result_path}: {exc}")
    if isinstance(doc, dict) and doc.get("method") != "integrated":
        fail(f"{result_path}: method: {doc.get('method')!r}, must be 'integrated'")
    if tuple(cal.leg_sizes) != tuple(robot.leg_sizes):
        fail(f"{result_path}: calibrated_robot: legs do not match {robot_path}")
    sessions = [load_session_file(p, robot) for p in session_paths]
    targets = [load_session_file(at, robot)] if at is not None else sessions
    opts = parse_options(list(option or []))
    try:
        cv = covariance(cal, sessions, opts, posterior=posterior)
        q = np.concatenate([s.q for s in targets])
        tp = tool_prediction(cv, q, level)
        dp = distance_prediction(cv, q, level)
    except CalibrationError as exc:
        fail(f"{field_to_file(exc.field, robot_path, list(session_paths))}: {exc.reason}")
    except ValueError as exc:
        fail(f"{result_path}: {exc}")
    rep: dict[str, Any] = {
        "format": "parcal.uncertainty/1",
        "level": level,
        "sigma0": cv.sigma0,
        "sigma0_posterior": cv.sigma0_posterior,
        "rank": cv.rank,
        "parameters": {"names": list(cv.layout.names), "std": cv.std()},
        "tool_position": {"value": tp.value, "std": tp.std, "bound": tp.bound},
        "leg_end_distances": {"value": dp.value, "std": dp.std, "bound": dp.bound},
    }
    write_json(out, jsonable(rep))
    print(
        f"uncertainty: {q.shape[0]} poses, tool position std mean "
        f"{float(np.nanmean(tp.std)):.3g} mm, max bound {float(np.nanmax(tp.bound)):.3g} mm "
        f"({level:.0%}); wrote {out}"
    )


def singularity(
    robot_path: Annotated[Path, typer.Argument(metavar="ROBOT.json", help="Robot.")],
    png: Annotated[Path, typer.Option("--png", help="PNG of the condition maps to write.")],
    z: Annotated[
        list[float] | None, typer.Option("--z", help="Heights of the maps, mm (repeatable).")
    ] = None,
    extent: Annotated[float, typer.Option("--extent", help="Half-width of the maps, mm.")] = 200,
    grid: Annotated[int, typer.Option("--grid", help="Grid points per axis.")] = 41,
    max_condition: Annotated[
        float, typer.Option("--max-condition", help="Flag level of the condition number.")
    ] = 100.0,
    session: Annotated[
        Path | None, typer.Option("--session", help="Flag the poses of this session.")
    ] = None,
    out: Annotated[Path | None, typer.Option("--out", help="REPORT.json to write.")] = None,
) -> None:
    """Condition of the platform Jacobian over the workspace; near-singular poses flagged."""
    import numpy as np

    from calibration.simulation import default_home
    from kinematics.singularity import condition_map, flag_poses, render_png

    if not 2 <= grid <= 400:
        fail(f"--grid: {grid} must be between 2 and 400")
    if not np.isfinite(extent) or extent <= 0:
        fail(f"--extent: {extent} must be a positive number")
    if not np.isfinite(max_condition) or max_condition < 1:
        fail(f"--max-condition: {max_condition} must be a number >= 1")
    robot = load_robot_file(robot_path)
    try:
        T_home, q_home = default_home(robot)
    except ValueError as exc:
        fail(f"{robot_path}: {exc}")
    zs = list(z) if z else [float(T_home[2, 3]) + d for d in (-100.0, 0.0, 100.0)]
    c = T_home[:3, 3]
    xs = np.linspace(c[0] - extent, c[0] + extent, grid)
    ys = np.linspace(c[1] - extent, c[1] + extent, grid)
    try:
        maps = [condition_map(robot, zz, xs, ys, T_home[:3, :3], q_home) for zz in zs]
        image = render_png(maps, max_condition, title=robot.name or str(robot_path))
    except ValueError as exc:
        fail(f"{robot_path}: {exc}")
    write_bytes(png, image)
    rep: dict[str, Any] = {
        "format": "parcal.singularity/1",
        "maps": [{"z": m.z, **m.summary(max_condition)} for m in maps],
    }
    flagged_msg = ""
    if session is not None:
        s = load_session_file(session, robot)
        flag, pj = flag_poses(robot, s.q, max_condition=max_condition)
        rep["session"] = {
            "condition": [float(x) if np.isfinite(x) else None for x in pj.condition],
            "flagged": [int(i) for i in np.flatnonzero(flag)],
        }
        flagged_msg = f"; {int(flag.sum())} of {len(flag)} session poses near a singularity"
    if out is not None:
        write_json(out, rep)
    med = ", ".join(
        f"z={m['z']:g}: {m.get('condition_median', float('nan')):.3g}" for m in rep["maps"]
    )
    print(f"singularity: median condition {med}{flagged_msg}; wrote {png}")


def register(app: typer.Typer) -> None:
    """Add ``identifiability``, ``plan``, ``uncertainty`` and ``singularity``."""
    app.command("identifiability")(identifiability)
    app.command("plan")(plan)
    app.command("uncertainty")(uncertainty)
    app.command("singularity")(singularity)
