"""Offline commands on exchange documents: robot validate/compile, fk, ik, workspace.

As ``shared/formats/README.md`` specifies::

    parcal robot validate ROBOT.json
    parcal fk ROBOT.json SESSION.json --out FK.json     # numerical FK from the actuated values
    parcal ik ROBOT.json POSES.json --out IK.json       # all branches
    parcal workspace ROBOT.json --png OUT.png [--orientation R] [--samples N]

plus ``parcal robot compile ASSEMBLY.json --out ROBOT.json`` (module assembly
-> ``parcal.robot/1``, docs/modules.md). Each command exits 0 on success and
prints one summary line; bad input ends it with one line
``parcal: <file>: <field>: <reason>`` and exit code 2
(:func:`clients.api.cli_util.fail`), never a traceback.
"""

from __future__ import annotations

import importlib
import math
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

if TYPE_CHECKING:
    import numpy as np

from clients.api.cli_util import (
    command_group,
    fail,
    load_document,
    load_robot_file,
    load_session_file,
    read_json,
    write_bytes,
    write_json,
)

robot_app = command_group("robot", "Robot documents: validate, compile module assemblies.")

RobotArg = Annotated[Path, typer.Argument(metavar="ROBOT.json", help="parcal.robot/1 document.")]
SessionArg = Annotated[
    Path, typer.Argument(metavar="SESSION.json", help="parcal.session/1 document.")
]
PosesArg = Annotated[Path, typer.Argument(metavar="POSES.json", help="parcal.poses/1 document.")]


# ------------------------------------------------------------------ loading
def _load_poses(path: Path) -> Any:
    from kinematics.validation import validate_poses_document

    return load_document(path, validate_poses_document, "parcal.poses/1")


def _summary(robot: Any) -> str:
    import numpy as np

    from kinematics.modules import mobility

    n_act = int(np.sum(robot.actuated_mask))
    return (
        f"{robot.n_legs} legs, {robot.n_joints} joints ({n_act} actuated, "
        f"{robot.n_joints - n_act} passive), mobility {mobility(robot)} (eq. 3.1)"
    )


# ----------------------------------------------------------------- commands
@robot_app.command("validate")
def robot_validate(robot_path: RobotArg) -> None:
    """Check a robot document (format, SE(3) frames, unit twists, 6-DOF mobility)."""
    robot = load_robot_file(robot_path)
    print(f"{robot_path}: valid parcal.robot/1 {robot.name!r}: {_summary(robot)}")


@robot_app.command("compile")
def robot_compile(
    assembly_path: Annotated[
        Path, typer.Argument(metavar="ASSEMBLY.json", help="parcal.assembly/1 document.")
    ],
    out: Annotated[Path, typer.Option("--out", help="Where to write the parcal.robot/1 document.")],
) -> None:
    """Compile a module assembly (docs/modules.md) into a parcal.robot/1 document."""
    from kinematics.modules import ASSEMBLY_FORMAT

    doc = read_json(assembly_path)
    if not isinstance(doc, dict) or doc.get("format") != ASSEMBLY_FORMAT:
        got = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
        fail(f"{assembly_path}: format: {got!r}, must be {ASSEMBLY_FORMAT!r}")
    robot = load_robot_file(assembly_path)
    write_json(out, robot.to_dict())
    print(f"{out}: parcal.robot/1 {robot.name!r}: {_summary(robot)}")


_START_HELP = (
    "Initial guess of the passive joints: 'session' (their encoder readings) "
    "or 'zero' (the robot's q = 0 configuration)."
)


def fk(
    robot_path: RobotArg,
    session_path: SessionArg,
    out: Annotated[Path, typer.Option("--out", help="Where to write parcal.fk/1.")],
    start: Annotated[str, typer.Option("--start", help=_START_HELP)] = "session",
) -> None:
    """Numerical forward kinematics from the actuated values (eqs. 4.16-4.25)."""
    import numpy as np

    from kinematics.fk import forward
    from kinematics.io import fk_document

    if start not in ("session", "zero"):
        fail(f"--start: {start!r}, must be 'session' or 'zero'")
    robot = load_robot_file(robot_path)
    session = load_session_file(session_path, robot)
    q = session.q
    q0 = q[:, robot.passive_mask] if start == "session" else None
    try:
        res = forward(robot, q[:, robot.actuated_mask], q_passive0=q0)
    except ValueError as exc:
        fail(f"{robot_path}: {exc}")
    doc = fk_document(
        robot,
        res.T_base_platform,
        res.q,
        res.converged,
        status=[str(s) for s in np.asarray(res.status).ravel()],
        residual=res.residual,
    )
    write_json(out, doc)
    n = int(np.size(res.converged))
    ok = int(np.sum(res.converged))
    print(f"{out}: {n} poses, {ok} converged, {n - ok} not (see 'status')")


def ik(
    robot_path: RobotArg,
    poses_path: PosesArg,
    out: Annotated[Path, typer.Option("--out", help="Where to write parcal.ik/1.")],
) -> None:
    """Inverse kinematics of platform poses T_{B,A}: every branch (section 4.3)."""
    import numpy as np

    from kinematics.ik import inverse
    from kinematics.io import ik_document

    robot = load_robot_file(robot_path)
    T = _load_poses(poses_path)
    try:
        res = inverse(robot, T)
    except ValueError as exc:
        fail(f"{robot_path}: {exc}")
    doc = ik_document(robot, res.q, res.valid)
    write_json(out, doc)
    counts = np.asarray(res.valid).sum(axis=1)
    print(
        f"{out}: {len(counts)} poses, {int(np.sum(counts > 0))} reachable, "
        f"{int(counts.sum())} solutions"
    )


def parse_orientation(text: str) -> np.ndarray:
    """``--orientation``: 'identity', 'rx,ry,rz' (rotation vector, rad) or 9 numbers (row-major)."""
    import numpy as np

    from kinematics import se3

    t = text.strip().lower()
    if t in ("", "identity", "i"):
        return np.eye(3)
    try:
        vals = [float(x) for x in t.replace(";", ",").split(",")]
    except ValueError:
        fail(f"--orientation: {text!r}: expected 'identity', 'rx,ry,rz' (rad) or 9 numbers")
    if not all(math.isfinite(v) for v in vals):
        fail(f"--orientation: {text!r}: NaN or inf")
    if len(vals) == 3:
        return se3.exp_so3(np.array(vals))
    if len(vals) == 9:
        R = np.array(vals).reshape(3, 3)
        why = se3.check_transform(se3.make_transform(R, None), tol=1e-6)
        if why is not None:
            fail(f"--orientation: {why}")
        return R
    fail(f"--orientation: {len(vals)} numbers, expected 3 (rotation vector, rad) or 9 (matrix)")


_ORIENTATION_HELP = (
    "Platform orientation R_{B,A}: 'identity', 'rx,ry,rz' rotation vector (rad) "
    "or 9 numbers (row-major matrix)."
)


def workspace(
    robot_path: RobotArg,
    png: Annotated[Path, typer.Option("--png", help="Where to write the picture.")],
    orientation: Annotated[str, typer.Option("--orientation", help=_ORIENTATION_HELP)] = "identity",
    samples: Annotated[
        int,
        typer.Option(
            "--samples", help="Random platform positions tried (Monte Carlo, section 4.4)."
        ),
    ] = 20_000,
) -> None:
    """Positioning workspace for a fixed platform orientation (section 4.4), as a PNG."""
    if samples < 1 or samples > 5_000_000:
        fail(f"--samples: {samples}, must be between 1 and 5000000")
    R = parse_orientation(orientation)
    robot = load_robot_file(robot_path)
    try:
        ws_mod = importlib.import_module("kinematics.workspace")
    except ModuleNotFoundError as exc:
        if exc.name != "kinematics.workspace":
            raise
        fail("workspace: kinematics.workspace is not available in this build")
    try:
        ws = ws_mod.positioning_workspace(robot, R, n_samples=samples)
        data = ws_mod.render_png(ws, title=f"{robot.name}: positioning workspace")
    except ValueError as exc:
        fail(f"{robot_path}: {exc}")
    write_bytes(png, data)
    print(
        f"{png}: positioning workspace of {robot.name!r}: {int(ws.inside.sum())} of "
        f"{ws.inside.size} samples inside, volume {ws.volume / 1e9:.4g} m^3"
    )


def register(app: typer.Typer) -> None:
    """Add ``robot validate|compile``, ``fk``, ``ik`` and ``workspace`` to ``parcal``."""
    app.add_typer(robot_app, name="robot")
    app.command("fk")(fk)
    app.command("ik")(ik)
    app.command("workspace")(workspace)
