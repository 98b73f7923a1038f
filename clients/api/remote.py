"""The ``parcal`` commands that talk to a parcal server (REST API), on :mod:`clients.api.client`.

Groups (docs/cli.md)::

    parcal health
    parcal robots     list | show | create | rename
    parcal configs    list | show | create | export
    parcal sessions   upload | list | show | download
    parcal jobs       submit [--wait] | list | show | progress | wait | cancel
    parcal versions   list | show | resolve | diff | aliases | alias | rollback | export | tag
    parcal deploy     push [--wait] | list | show
    parcal schedules  create | list | show | enable | disable | delete
    parcal tokens     me | list | create | revoke
    parcal workflow   reconfigure [--wait] | show | list | resume | approve
    parcal demo

The offline commands (``parcal calibrate ROBOT SESSION --method M --out``,
``fk``, ``ik``, ...) need no server; the remote calibration is ``parcal jobs
submit ... --wait``. Server and token come from ``--url`` / ``--token`` or the
environment (``PARCAL_URL``, default ``http://127.0.0.1:8000``, and
``PARCAL_TOKEN``). A command that changes something prints one line saying what
happened (:mod:`clients.api.remote_say`; ``--json``: the record); ``show`` prints
the record as JSON, ``list`` a table (``--json``: the JSON page). An error answer
ends the command with one line ``parcal: <status> <title>: <detail>`` (exit 2 for
a refused request, 1 for a server or connection failure). ``health`` uses the
standard library, not the client, so that it starts fast (docs/cli.md).
"""

from __future__ import annotations

import inspect
import json
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from operator import attrgetter
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, NamedTuple

import typer

from clients.api import remote_say as say
from clients.api.cli_util import command_group, fail, parse_options, read_json, write_json

if TYPE_CHECKING:  # the client (httpx, pydantic) is imported by the commands that run
    from clients.api.client import Client
    from clients.api.models import Job

#: The server of ``--url`` by default: :data:`clients.api.client.DEFAULT_URL` (a test
#: checks they agree), spelled out here so that ``parcal --help`` needs no httpx.
DEFAULT_URL = "http://127.0.0.1:8000"

Url = Annotated[
    str, typer.Option("--url", envvar="PARCAL_URL", help="Server URL (env PARCAL_URL).")
]
Token = Annotated[
    str | None,
    typer.Option("--token", envvar="PARCAL_TOKEN", help="API token (env PARCAL_TOKEN)."),
]
AsJson = Annotated[bool, typer.Option("--json", help="Print JSON instead of a table.")]
AsRecord = Annotated[
    bool, typer.Option("--json", help="Print the record as JSON instead of a one-line summary.")
]
Limit = Annotated[int, typer.Option("--limit", min=1, help="Page size.")]
After = Annotated[int, typer.Option("--after", min=0, help="Start after this id.")]


# ------------------------------------------------------------------ helpers
@contextmanager
def _client(url: str, token: str | None) -> Iterator[Client]:
    """A client for the command; an API error ends the command with one line."""
    from clients.api.client import Client, ConnectionFailed, ParcalError, ServerError

    try:
        with Client(url, token) as c:
            yield c
    except ConnectionFailed as exc:
        fail(f"{url}: cannot connect ({exc.detail.split(': ', 1)[-1]})", code=1)
    except ParcalError as exc:
        fields = f" [{exc.field}]" if exc.field and exc.field not in exc.detail else ""
        fail(_flags(exc.one_line() + fields), code=1 if isinstance(exc, ServerError) else 2)


def _flags(message: str) -> str:
    """A server's ``query.measured_at`` is the command's ``--measured-at``: name the flag."""
    import re

    return re.sub(r"\bquery\.(\w+)", lambda m: "--" + m.group(1).replace("_", "-"), message)


def _dump(obj: Any) -> None:
    if hasattr(obj, "model_dump"):  # a pydantic record of clients.api.models
        obj = obj.model_dump(mode="json")
    print(json.dumps(obj, indent=1, allow_nan=False))


def _table(title: str, columns: list[str], rows: list[list[Any]]) -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title=title)
    for c in columns:
        t.add_column(c)
    for r in rows:
        t.add_row(*("" if v is None else str(v) for v in r))
    Console(file=sys.stdout, width=160).print(t)


def _page_out(
    page: Any, as_json: bool, title: str, columns: list[str], row: Callable[[Any], list[Any]]
) -> None:
    if as_json:
        _dump(page)
        return
    _table(title, columns, [row(x) for x in page.items])
    if getattr(page, "next", None):
        print(f"more: {page.next}")


def _doc_or_assembly(robot: Path | None, assembly: Path | None) -> dict[str, Any]:
    if robot is not None and assembly is not None:
        fail("--robot, --assembly: give one of them, not both")
    out: dict[str, Any] = {}
    if robot is not None:
        doc = read_json(robot)
        if not isinstance(doc, dict):
            fail(f"{robot}: must be a JSON object (parcal.robot/1)")
        out["robot"] = doc
    if assembly is not None:
        doc = read_json(assembly)
        if not isinstance(doc, dict):
            fail(f"{assembly}: must be a JSON object (parcal.assembly/1)")
        out["assembly"] = doc
    return out


# ---------------------------------------------------------- command tables
# Most remote commands are one client call whose answer is printed. Each group
# is a table (``_group``) of such commands (``_show``, ``_list``, ``_export``,
# ``_done``) and of the few that are functions of their own (``_command``); the
# signature built for a command is the one typer reads, so every command keeps
# its arguments, options, help and place in its group.
Register = Callable[[typer.Typer], None]
Call = Callable[..., Any]


class _Rows(NamedTuple):
    """How a list command prints a page: a table ``title`` (``{}``: the command's
    arguments) with ``columns``, ``row(item)`` a line."""

    title: str
    columns: list[str]
    row: Callable[[Any], list[Any]]


def _param(name: str, annotation: Any, default: Any = inspect.Parameter.empty) -> inspect.Parameter:
    return inspect.Parameter(
        name, inspect.Parameter.KEYWORD_ONLY, annotation=annotation, default=default
    )


def _ids(*names: str) -> list[inspect.Parameter]:
    """Required integer arguments (``ROBOT_ID``, ...)."""
    return [_param(n, int) for n in names]


def _opt(name: str, kind: Any, *decls: str, default: Any = None, **info: Any) -> inspect.Parameter:
    """Option ``name`` (``decls``, ``info``: what ``typer.Option`` takes)."""
    return _param(name, Annotated[kind, typer.Option(*decls, **info)], default)


def _texts(**helps: str) -> list[inspect.Parameter]:
    """Optional text options, ``name=help`` each."""
    return [_opt(name, str | None, help=text) for name, text in helps.items()]


def _command(
    name: str,
    doc: str,
    params: list[inspect.Parameter],
    run: Call,
    tail: list[inspect.Parameter] | None = None,
) -> Register:
    """Command ``name``: ``params``, ``--url``, ``--token``, ``tail``; it calls ``run`` with
    their values by name."""

    def command(**values: Any) -> None:
        run(**values)

    connection = [_param("url", Url, DEFAULT_URL), _param("token", Token, None)]
    command.__signature__ = inspect.Signature([*params, *connection, *(tail or [])])  # type: ignore[attr-defined]
    command.__doc__ = doc
    command.__name__ = command.__qualname__ = name.replace("-", "_")
    return _fn(name, command)


def _show(
    name: str,
    doc: str,
    params: list[inspect.Parameter],
    call: Call,
    said: Callable[[Any], str] | None = None,
) -> Register:
    """A command that prints ``call(client, *arguments)`` as JSON, or, given ``said``
    (a command that changes something), the line ``said(record)`` (``--json``: the JSON)."""

    def run(url: str, token: str | None, as_json: bool = True, **values: Any) -> None:
        with _client(url, token) as c:
            _say(call(c, *(values[p.name] for p in params)), as_json, said)

    tail = [_param("as_json", AsRecord, False)] if said is not None else None
    return _command(name, doc, params, run, tail)


def _say(record: Any, as_json: bool, said: Callable[[Any], str] | None) -> None:
    """Print ``record`` as JSON (``as_json``, or no ``said``), else as ``said(record)``."""
    if as_json or said is None:
        _dump(record)
    else:
        print(said(record))


def _done(name: str, doc: str, said: str, call: Call) -> Register:
    """A command on one id that prints ``said`` and the id once ``call(client, id)`` is done;
    the id argument is named after the last word of ``said`` (``revoked token``: TOKEN_ID)."""
    arg = f"{said.split()[-1]}_id"

    def run(url: str, token: str | None, **values: Any) -> None:
        with _client(url, token) as c:
            call(c, values[arg])
        print(f"{said} {values[arg]}")

    return _command(name, doc, _ids(arg), run)


def _export(name: str, doc: str, params: list[inspect.Parameter], call: Call) -> Register:
    """A command on one id (``params``: it, then ``--out``) that writes the document
    ``call(client, id)`` to ``--out``."""

    def run(url: str, token: str | None, out: Path, **values: Any) -> None:
        with _client(url, token) as c:
            doc = call(c, values[params[0].name])
        write_json(out, doc)
        print(f"wrote {out}")

    return _command(name, doc, params, run)


def _out(fmt: str) -> inspect.Parameter:
    """The ``--out`` option of a command that writes a ``fmt`` document."""
    return _param("out", Annotated[Path, typer.Option("--out", help=f"Where to write {fmt}")])


def _list(
    fetch: Call,
    doc: str,
    rows: _Rows,
    params: list[inspect.Parameter],
    limit: int = 50,
    name: str = "list",
) -> Register:
    """A paged list: ``fetch(client, *arguments, limit, after)`` printed as ``rows``."""

    def run(url: str, token: str | None, as_json: bool, **values: Any) -> None:
        args = [values.pop(p.name) for p in params]
        with _client(url, token) as c:
            page = fetch(c, *args, values["limit"], values["after"])
        _page_out(page, as_json, rows.title.format(*args), rows.columns, rows.row)

    paging = [_param("limit", Limit, limit), _param("after", After, 0)]
    return _command(name, doc, params, run, [*paging, _param("as_json", AsJson, False)])


def _fn(name: str, command: Callable[..., None]) -> Register:
    """Command ``name`` of a group: ``command`` (its signature is what typer reads)."""

    def register(app: typer.Typer) -> None:
        app.command(name)(command)

    return register


def _group(app: typer.Typer, *commands: Register) -> None:
    for register in commands:
        register(app)


# ------------------------------------------------------------ the groups
robots_app = command_group("robots", "Robots on the server.")
configs_app = command_group("configs", "Configurations (assemblies) of robots.")
sessions_app = command_group("sessions", "Measurement sessions (immutable).")
jobs_app = command_group("jobs", "Calibration jobs on the server.")
versions_app = command_group("versions", "The model registry: versions and aliases.")
deploy_app = command_group("deploy", "Deploy versions to robot controllers.")
schedules_app = command_group("schedules", "Recalibration schedules.")
tokens_app = command_group("tokens", "API tokens (admin).")
workflow_app = command_group("workflow", "Factory workflows (reconfiguration).")


# ------------------------------------------------------------------- health
def health(url: Url = DEFAULT_URL, token: Token = None, as_json: AsRecord = False) -> None:
    """Readiness of the server (database, broker); exit 1 when it is not ready."""
    doc = _get_json(url, "/health/ready", token, ok=(200, 503))
    _say(doc, as_json, say.health)
    if doc.get("status") != "ok":
        raise typer.Exit(1)


def _get_json(url: str, path: str, token: str | None, ok: tuple[int, ...] = (200,)) -> Any:
    """``GET url+path`` with the standard library: the JSON answer of a status in ``ok``;
    another answer (problem+json) or no connection ends the command as :func:`_client` does.

    ``parcal health`` is a probe that scripts and operators run often: without httpx and
    the typed client it starts in half the time (docs/cli.md, "Start-up time"); it is one
    GET, with no retry (a probe reports what it finds).
    """
    import urllib.error
    import urllib.request

    headers = {"Accept": "application/json"}
    if token:
        headers["Authorization"] = f"Bearer {token}"
    req = urllib.request.Request(url.rstrip("/") + path, headers=headers)
    try:
        with urllib.request.urlopen(req, timeout=30) as answer:
            status, body = answer.status, answer.read()
    except urllib.error.HTTPError as exc:
        status, body = exc.code, exc.read()
    except (urllib.error.URLError, OSError, ValueError) as exc:
        fail(f"{url}: cannot connect ({getattr(exc, 'reason', exc)})", code=1)
    try:
        doc = json.loads(body)
    except ValueError:
        fail(f"{url}{path}: {status}: the answer is not JSON", code=1)
    if status not in ok:
        problem = doc if isinstance(doc, dict) else {}
        title, detail = problem.get("title", "error"), problem.get("detail", "")
        fail(
            f"{status} {title}: {detail}" if detail else f"{status} {title}",
            code=1 if status >= 500 else 2,
        )
    return doc


# ------------------------------------------------------------------- robots
IF_MATCH = "ETag the {} must still have"
ROBOT_ROWS = _Rows(
    "robots",
    ["id", "name", "configuration", "description"],
    lambda r: [r.id, r.name, r.current_configuration_id, r.description],
)


def _models(robot: str, assembly: str) -> list[inspect.Parameter]:
    """The ``--robot`` and ``--assembly`` file options (with their help)."""
    return [_opt("robot", Path | None, help=robot), _opt("assembly", Path | None, help=assembly)]


def _robots_create(
    url: str,
    token: str | None,
    name: str,
    robot: Path | None,
    assembly: Path | None,
    description: str | None,
    label: str | None,
    as_json: bool,
) -> None:
    body = _doc_or_assembly(robot, assembly)
    with _client(url, token) as c:
        _say(
            c.create_robot(name, description=description, label=label, **body),
            as_json,
            say.robot_created,
        )


_group(
    robots_app,
    _list(lambda c, *a: c.list_robots(*a), "List robots.", ROBOT_ROWS, []),
    _show("show", "Show one robot.", _ids("robot_id"), lambda c, i: c.get_robot(i)),
    _command(
        "create",
        "Create a robot, optionally with its first configuration.",
        [
            _param("name", str),
            *_models("parcal.robot/1 JSON: first configuration", "parcal.assembly/1 JSON instead"),
            *_texts(description="Free text", label="Label of the first configuration"),
        ],
        _robots_create,
        [_param("as_json", AsRecord, False)],
    ),
    _show(
        "rename",
        "Rename a robot (If-Match honoured).",
        [
            *_ids("robot_id"),
            _param("name", str),
            _opt("if_match", str | None, help=IF_MATCH.format("robot")),
        ],
        lambda c, i, name, etag: c.update_robot(i, name=name, if_match=etag),
        say.robot_renamed,
    ),
)


# ----------------------------------------------------------- configurations
def _configs_create(
    url: str,
    token: str | None,
    robot_id: int,
    robot: Path | None,
    assembly: Path | None,
    label: str | None,
    valid_from: str | None,
    as_json: bool,
) -> None:
    body = _doc_or_assembly(robot, assembly)
    if not body:
        fail("--robot or --assembly: one is required")
    with _client(url, token) as c:
        made = c.create_configuration(robot_id, label=label, valid_from=valid_from, **body)
    _say(made, as_json, say.configuration_created)


CONFIG_ROWS = _Rows(
    "configurations of robot {}",
    ["id", "label", "source", "legs", "joints", "valid from", "immutable"],
    lambda x: [x.id, x.label, x.source_kind, x.n_legs, x.n_joints, x.valid_from, x.immutable],
)

_group(
    configs_app,
    _list(
        lambda c, *a: c.list_configurations(*a),
        "List the configurations of robot ROBOT_ID.",
        CONFIG_ROWS,
        _ids("robot_id"),
    ),
    _show(
        "show",
        "Show one configuration with its dyad model.",
        _ids("config_id"),
        lambda c, i: c.get_configuration(i),
    ),
    _command(
        "create",
        "Add a configuration to ROBOT_ID (a reconfiguration is a new configuration).",
        [
            *_ids("robot_id"),
            *_models("parcal.robot/1 JSON", "parcal.assembly/1 JSON"),
            *_texts(label="Label, e.g. 'after rebuild'", valid_from="ISO 8601 time it holds from"),
        ],
        _configs_create,
        [_param("as_json", AsRecord, False)],
    ),
    _export(
        "export",
        "Write the configuration's model as parcal.robot/1.",
        [*_ids("config_id"), _out("parcal.robot/1")],
        lambda c, i: c.configuration_robot(i),
    ),
)


# ----------------------------------------------------------------- sessions
SESSION_KINDS = ("self-calibration", "end-effector")


def _sessions_upload(
    url: str, token: str | None, config_id: int, file: Path, as_json: bool, **body: Any
) -> None:
    """Upload ``file`` (CSV or JSON by its extension); ``body``: kind, provenance, key."""
    kind = body.get("kind")
    if kind is not None and kind not in SESSION_KINDS:
        fail(f"--kind: {kind!r} must be one of {', '.join(SESSION_KINDS)}")
    if file.suffix.lower() == ".csv":
        if kind is None:
            fail(f"--kind: required for a CSV file ({file}): {' or '.join(SESSION_KINDS)}")
        try:
            body["csv"] = file.read_text(encoding="utf-8-sig")
        except OSError as exc:
            fail(f"{file}: cannot read: {exc.strerror or exc}")
        except UnicodeDecodeError:
            fail(f"{file}: CSV must be UTF-8")
    else:
        body["document"] = read_json(file)
        if not isinstance(body["document"], dict):
            fail(f"{file}: must be a JSON object (parcal.session/1)")
    with _client(url, token) as c:
        _say(c.upload_session(config_id, **body), as_json, say.session_uploaded)


SESSION_ROWS = _Rows(
    "sessions of configuration {}",
    ["id", "kind", "poses", "device", "operator", "measured at"],
    lambda s: [
        s.id,
        s.kind,
        s.n_poses,
        *attrgetter("device", "operator", "measured_at")(s.provenance),
    ],
)

_group(
    sessions_app,
    _command(
        "upload",
        "Upload a session to configuration CONFIG_ID.",
        [
            *_ids("config_id"),
            _param(
                "file",
                Annotated[Path, typer.Argument(help="parcal.session/1 JSON or CSV (by extension)")],
            ),
            *_texts(
                kind="CSV: self-calibration or end-effector",
                device="Measuring device",
                operator="Who measured",
                measured_at="ISO 8601 time",
                notes="Free text",
                idempotency_key="Retry-safe key",
            ),
        ],
        _sessions_upload,
        [_param("as_json", AsRecord, False)],
    ),
    _list(
        lambda c, *a: c.list_sessions(*a),
        "List the sessions of configuration CONFIG_ID.",
        SESSION_ROWS,
        _ids("config_id"),
    ),
    _show(
        "show",
        "Show a session's provenance and summary.",
        _ids("session_id"),
        lambda c, i: c.get_session(i),
    ),
    _export(
        "download",
        "Write a stored session as parcal.session/1 (usable by the offline commands).",
        [*_ids("session_id"), _out("parcal.session/1")],
        lambda c, i: c.session_document(i),
    ),
)


# --------------------------------------------------------------------- jobs
#: The iteration limit of each method by default (its ``max_iterations`` option): the total
#: of the progress bar of ``jobs submit --wait`` / ``jobs wait`` (a method that converges
#: stops sooner, and the bar then fills). A test checks them against the methods' defaults.
ITERATION_LIMITS = {
    "nonlinear": 50,
    "linear-distance": 30,
    "linear-residue": 30,
    "end-effector": 30,
    "integrated": 30,
}


def _iteration_limit(job: Job) -> int | None:
    """The job's ``max_iterations`` option, else its method's default; None if unknown."""
    limit = job.options.get("max_iterations", ITERATION_LIMITS.get(job.method))
    return int(limit) if isinstance(limit, int | float) and limit > 0 else None


#: Columns of the job bar before the metric: spinner, ``job N status``, bar, count, time.
_BAR_FIXED = 2 + 15 + 17 + 8 + 8


def job_progress_bar(console: Any) -> Any:
    """The live bar of a job on ``console``: ``job 3 running  ━━━━━━━━  12/50  0:00:04
    mean_leg_end_distance_error_mm 0.0123``; the metric comes last and is cut with an
    ellipsis (:func:`fit_metric`) when the line is too narrow, so that the count and the
    elapsed time always show."""
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        SpinnerColumn,
        TextColumn,
        TimeElapsedColumn,
    )
    from rich.table import Column

    return Progress(
        SpinnerColumn(),
        TextColumn("[bold]job {task.fields[job]}[/] {task.fields[status]:<9}"),
        BarColumn(bar_width=16),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("{task.fields[metric]}", table_column=Column(no_wrap=True)),
        console=console,
        transient=False,
    )


def fit_metric(name: str, value: float | None, job_id: int, width: int) -> str:
    """``NAME VALUE`` in what is left of a ``width``-column line after the fixed columns of
    :func:`job_progress_bar`: the name is cut with an ellipsis, never the value."""
    if not name or value is None:
        return ""
    shown = f"{value:.4g}"
    room = max(8, width - _BAR_FIXED - len(str(job_id)) - len(shown) - 1)
    return f"{name if len(name) <= room else name[: room - 1] + '…'} {shown}"


def follow_job(
    c: Client, job: Job, poll: float = 0.2, timeout: float | None = None, console: Any = None
) -> Job:
    """Show a live progress bar (iterations of the method's limit, metric, elapsed time) on
    ``console`` (default: stderr) until the job has finished."""
    from rich.console import Console

    console = console or Console(file=sys.stderr)
    with job_progress_bar(console) as bar:
        limit = _iteration_limit(job)
        task = bar.add_task("job", total=limit, job=job.id, status=job.status, metric="")

        def update(j: Job) -> None:
            p = j.progress
            metric = fit_metric(p.metric or "", p.value, j.id, console.width)
            done = p.iteration or 0  # iteration 0 is the start, before the first step
            total = max(limit, done) if limit is not None else None
            bar.update(task, status=j.status, completed=done, total=total, metric=metric)
            if j.finished and j.status == "succeeded":
                bar.update(task, total=done or 1, completed=done or 1)

        final = c.wait_job(job.id, poll=poll, timeout=timeout, on_update=update)
    return final


JOB_ROWS = _Rows(
    "jobs",
    ["id", "configuration", "method", "status", "version", "created"],
    lambda j: [j.id, j.configuration_id, j.method, j.status, j.result_version, j.created_at],
)


def _follow_to_the_end(c: Client, job: Job, timeout: float | None, as_json: bool = False) -> None:
    """Follow ``job``, then print how it ended (``as_json``: the final record); exit 1 unless
    it succeeded."""
    try:
        j = follow_job(c, job, timeout=timeout)
    except TimeoutError as exc:
        fail(str(exc), code=1)
    if as_json:
        _dump(j)
        if j.status != "succeeded":
            raise typer.Exit(1)
        return
    if j.status == "succeeded":
        print(f"job {j.id} succeeded: version {j.result_version} (id {j.result_version_id})")
        return
    err = j.error
    reason = f": {err.title}: {err.detail}" if err is not None else ""
    print(f"job {j.id} {j.status}{reason}")
    raise typer.Exit(1)


def jobs_submit(
    config_id: Annotated[int, typer.Argument(help="Configuration id")],
    session: Annotated[list[int], typer.Option("--session", "-s", help="Session id (repeat)")],
    method: Annotated[str, typer.Option(help="nonlinear, linear-distance, ..., end-effector")],
    validate: Annotated[
        list[int] | None, typer.Option("--validate", help="Held-out session id (repeat)")
    ] = None,
    option: Annotated[
        list[str] | None, typer.Option("--option", help="KEY=VALUE (JSON value)")
    ] = None,
    base_version: Annotated[int | None, typer.Option(help="Start from this version id")] = None,
    idempotency_key: Annotated[str | None, typer.Option(help="Retry-safe key")] = None,
    wait: Annotated[bool, typer.Option("--wait", help="Follow with a live progress bar")] = False,
    timeout: Annotated[float | None, typer.Option(help="--wait: give up after seconds")] = None,
    url: Url = DEFAULT_URL,
    token: Token = None,
    as_json: AsRecord = False,
) -> None:
    """Start a calibration job on the server (the remote `parcal calibrate`)."""
    opts = parse_options(option or [])
    with _client(url, token) as c:
        job = c.submit_job(
            config_id,
            session,
            method,
            validation_session_ids=validate or None,
            options=opts or None,
            base_version_id=base_version,
            idempotency_key=idempotency_key,
        )
        if not wait:
            _say(job, as_json, say.job_submitted)
            return
        _follow_to_the_end(c, job, timeout, as_json)


def jobs_wait(
    job_id: int,
    timeout: Annotated[float | None, typer.Option(help="Give up after seconds")] = None,
    url: Url = DEFAULT_URL,
    token: Token = None,
    as_json: AsRecord = False,
) -> None:
    """Follow a job with a live progress bar until it has finished."""
    with _client(url, token) as c:
        _follow_to_the_end(c, c.get_job(job_id), timeout, as_json)


PROGRESS_ROWS = _Rows(
    "progress of job {}",
    ["attempt", "iteration", "metric", "value"],
    lambda p: [p.attempt, p.iteration, p.metric, p.value],
)

_group(
    jobs_app,
    _fn("submit", jobs_submit),
    _list(
        lambda c, *a: c.list_jobs(*a),
        "List jobs.",
        JOB_ROWS,
        [
            _opt("status", str | None, help="queued, running, succeeded, ..."),
            _opt("config", int | None, "--config", help="Configuration id"),
        ],
    ),
    _show(
        "show",
        "Show a job: status, progress, timings, error, result version.",
        _ids("job_id"),
        lambda c, i: c.get_job(i),
    ),
    _list(
        lambda c, *a: c.job_progress(*a),
        "The job's progress rows (one per iteration and metric).",
        PROGRESS_ROWS,
        _ids("job_id"),
        limit=200,
        name="progress",
    ),
    _fn("wait", jobs_wait),
    _show(
        "cancel",
        "Cancel a job (a running one stops at its next iteration).",
        _ids("job_id"),
        lambda c, i: c.cancel_job(i),
        say.job_cancelled,
    ),
)


# ----------------------------------------------------------------- versions
def _version_row(v: Any) -> list[Any]:
    after_m = v.metrics.get("calibration", {}).get("after", {})
    first = next(iter(after_m.items()), None)
    metric = f"{first[0]} = {first[1]:.4g}" if first and isinstance(first[1], float) else ""
    return [v.id, v.label, v.lineage.method, ", ".join(v.aliases), metric, v.content_hash[:12]]


VERSION_ROWS = _Rows(
    "versions of configuration {}",
    ["id", "version", "method", "aliases", "after", "hash"],
    _version_row,
)


def versions_aliases(config_id: int, url: Url = DEFAULT_URL, token: Token = None) -> None:
    """The aliases of configuration CONFIG_ID."""
    with _client(url, token) as c:
        out = c.list_aliases(config_id)
    _table(
        f"aliases of configuration {config_id}",
        ["alias", "version", "id", "updated", "etag"],
        [[a.name, a.version, a.version_id, a.updated_at, a.etag] for a in out.items],
    )


def versions_tag(
    version_id: int,
    tag: str,
    remove: Annotated[bool, typer.Option("--remove", help="Remove the tag")] = False,
    url: Url = DEFAULT_URL,
    token: Token = None,
) -> None:
    """Add (or --remove) a free tag on a version."""
    with _client(url, token) as c:
        if remove:
            c.remove_tag(version_id, tag)
            print(f"removed tag {tag} from version {version_id}")
        else:
            c.add_tag(version_id, tag)
            print(f"tagged version {version_id} {tag}")


_group(
    versions_app,
    _list(
        lambda c, *a: c.list_versions(*a),
        "List the versions of configuration CONFIG_ID.",
        VERSION_ROWS,
        _ids("config_id"),
    ),
    _show(
        "show",
        "Show a version: lineage, metrics, aliases, tags.",
        _ids("version_id"),
        lambda c, i: c.get_version(i),
    ),
    _show(
        "resolve",
        "Show the version REF of a configuration.",
        [
            *_ids("config_id"),
            _param(
                "ref",
                Annotated[
                    str,
                    typer.Argument(help="3, v3 or an alias (candidate, approved, deployed)"),
                ],
            ),
        ],
        lambda c, config_id, ref: c.resolve_version(config_id, ref),
    ),
    _show(
        "diff",
        "What changed from VERSION_ID to OTHER (twist coordinates of T0, leg ends, metrics).",
        _ids("version_id", "other"),
        lambda c, version_id, other: c.diff_versions(version_id, other),
    ),
    _fn("aliases", versions_aliases),
    _show(
        "alias",
        "Point alias NAME of a configuration at VERSION.",
        [
            *_ids("config_id"),
            _param("name", Annotated[str, typer.Argument(help="candidate, approved or deployed")]),
            _param("version", Annotated[str, typer.Argument(help="v3, 3 or another alias")]),
            _opt("reason", str | None, help="Why (audited)"),
            _opt("if_match", str | None, help=IF_MATCH.format("alias")),
        ],
        lambda c, config_id, name, version, reason, if_match: c.set_alias(
            config_id, name, version, reason=reason, if_match=if_match
        ),
        say.alias_moved,
    ),
    _show(
        "rollback",
        "Move alias NAME back to where it pointed before its last move.",
        [
            *_ids("config_id"),
            _param("name", str),
            _opt("if_match", str | None, help=IF_MATCH.format("alias")),
        ],
        lambda c, config_id, name, if_match: c.rollback_alias(config_id, name, if_match=if_match),
        say.alias_moved,
    ),
    _export(
        "export",
        "Write the version's model as parcal.robot/1 (usable by the offline commands).",
        [*_ids("version_id"), _out("parcal.robot/1")],
        lambda c, i: c.export_version(i),
    ),
    _fn("tag", versions_tag),
)


# ------------------------------------------------------------------- deploy
Controller = Annotated[
    str | None,
    typer.Option(help="Controller bus, e.g. hub:///tmp/pc.sock (default: the server's)"),
]


def deploy_push(
    version_id: int,
    controller: Controller = None,
    wait: Annotated[bool, typer.Option("--wait", help="Wait until it is pushed")] = False,
    timeout: Annotated[float, typer.Option(help="--wait: give up after seconds")] = 60.0,
    idempotency_key: Annotated[str | None, typer.Option(help="Retry-safe key")] = None,
    url: Url = DEFAULT_URL,
    token: Token = None,
    as_json: AsRecord = False,
) -> None:
    """Deploy version VERSION_ID to a controller (a worker pushes it).

    Without --controller the server's PARCAL_CONTROLLER_URL is used and the
    ``deployed`` alias moves with the deployment.
    """
    with _client(url, token) as c:
        if controller is not None:
            d = c.deploy(version_id, controller, idempotency_key=idempotency_key)
        else:
            v = c.get_version(version_id)
            d = c.deploy_ref(v.configuration_id, v.label, idempotency_key=idempotency_key)
        if wait:
            try:
                d = c.wait_deployment(d.id, timeout=timeout)
            except TimeoutError as exc:
                fail(f"{exc} (is a worker running?)", code=1)
        _say(d, as_json, say.deployment)
    if wait and d.status != "deployed":
        raise typer.Exit(1)


DEPLOYMENT_ROWS = _Rows(
    "deployments",
    ["id", "version", "controller", "status", "detail", "created"],
    lambda d: [d.id, d.version_id, d.controller, d.status, d.detail[:60], d.created_at],
)

_group(
    deploy_app,
    _fn("push", deploy_push),
    _list(
        lambda c, *a: c.list_deployments(*a),
        "List deployments.",
        DEPLOYMENT_ROWS,
        [
            _opt("version", int | None, "--version", help="Version id"),
            _opt("config", int | None, "--config", help="Configuration id"),
            _opt("status", str | None, help="pending, pushing, deployed, ..."),
        ],
    ),
    _show(
        "show",
        "Show a deployment and its status.",
        _ids("deployment_id"),
        lambda c, i: c.get_deployment(i),
    ),
)


# ---------------------------------------------------------------- schedules
SCHEDULE = _ids("schedule_id")


def schedules_create(
    config_id: int,
    method: Annotated[str, typer.Option(help="Calibration method")],
    interval: Annotated[float | None, typer.Option(help="Every so many seconds")] = None,
    cron: Annotated[str | None, typer.Option(help="'minute hour dom month dow'")] = None,
    name: Annotated[str | None, typer.Option(help="Name")] = None,
    source: Annotated[str | None, typer.Option(help="Where the data comes from")] = None,
    policy: Annotated[str | None, typer.Option(help="propose, auto-approve, auto-deploy")] = None,
    option: Annotated[list[str] | None, typer.Option("--option", help="KEY=VALUE")] = None,
    url: Url = DEFAULT_URL,
    token: Token = None,
    as_json: AsRecord = False,
) -> None:
    """Create a recalibration schedule on configuration CONFIG_ID."""
    body: dict[str, Any] = {"method": method}
    for key, val in (
        ("interval_seconds", interval),
        ("cron", cron),
        ("name", name),
        ("source", source),
        ("policy", policy),
    ):
        if val is not None:
            body[key] = val
    if option:
        body["options"] = parse_options(option)
    with _client(url, token) as c:
        made = c.create_schedule(config_id, body)
    _say(made, as_json, lambda s: say.schedule(s, "created"))


def schedules_list(
    config_id: int, url: Url = DEFAULT_URL, token: Token = None, as_json: AsJson = False
) -> None:
    """List the schedules of configuration CONFIG_ID."""
    with _client(url, token) as c:
        out = c.list_schedules(config_id)
    if as_json:
        _dump(out)
        return
    _table(
        f"schedules of configuration {config_id}",
        ["id", "name", "every", "method", "policy", "enabled", "next run"],
        [
            [
                s.id,
                s.name,
                s.cron or f"{s.interval_seconds:g} s",
                s.method,
                s.policy,
                s.enabled,
                s.next_run_at,
            ]
            for s in out.items
        ],
    )


_group(
    schedules_app,
    _fn("create", schedules_create),
    _fn("list", schedules_list),
    _show("show", "Show a schedule and its recent runs.", SCHEDULE, lambda c, i: c.get_schedule(i)),
    _show(
        "enable",
        "Enable a schedule.",
        SCHEDULE,
        lambda c, i: c.set_schedule_enabled(i, True),
        say.schedule,
    ),
    _show(
        "disable",
        "Disable a schedule.",
        SCHEDULE,
        lambda c, i: c.set_schedule_enabled(i, False),
        say.schedule,
    ),
    _done("delete", "Delete a schedule.", "deleted schedule", lambda c, i: c.delete_schedule(i)),
)


# ------------------------------------------------------------------- tokens
TOKEN_ROWS = _Rows(
    "tokens",
    ["id", "name", "role", "prefix", "created", "revoked"],
    lambda t: [t.id, t.name, t.role, t.prefix, t.created_at, t.revoked_at],
)

_group(
    tokens_app,
    _show("me", "Which token this is (name, role).", [], lambda c: c.me(), say.me),
    _list(lambda c, *a: c.list_tokens(*a), "List tokens (never their secrets).", TOKEN_ROWS, []),
    _show(
        "create",
        "Create a token; its secret is printed once.",
        [
            _param("name", str),
            _opt(
                "role",
                str,
                default=inspect.Parameter.empty,
                help="viewer, operator, deployer or admin",
            ),
        ],
        lambda c, name, role: c.create_token(name, role),
        say.token_created,
    ),
    _done("revoke", "Revoke a token.", "revoked token", lambda c, i: c.revoke_token(i)),
)


# ----------------------------------------------------------------- workflow
FollowSteps = Annotated[bool, typer.Option("--wait/--no-wait", help="Follow the steps")]
WaitTimeout = Annotated[float, typer.Option(help="--wait: give up after seconds")]


def _print_steps(w: Any, seen: set[tuple[str, str]]) -> None:
    from clients.api.demo import _step_note

    for st in w.steps:
        key = (st.name, st.status)
        if st.status in ("succeeded", "failed", "waiting") and key not in seen:
            seen.add(key)
            print(f"  [{st.status:>9}] {st.name:<17} {_step_note(st.name, st.output, st.error)}")


WORKFLOW_ROWS = _Rows(
    "workflows",
    ["id", "kind", "robot", "status", "step", "error"],
    lambda w: [w.id, w.kind, w.robot_id, w.status, w.current_step, w.error],
)


def _follow_workflow(
    c: Client, w: Any, said: str, wait: bool, timeout: float, last_steps: bool, **until: Any
) -> None:
    """Print that workflow ``w`` was ``said``; with ``wait``, its steps until it stops, then
    how it ended (``last_steps``: the steps of the final state too)."""
    print(f"workflow {w.id} {said}")
    if not wait:
        return
    seen: set[tuple[str, str]] = set()
    try:
        w = c.wait_workflow(
            w.id, timeout=timeout, on_update=lambda x: _print_steps(x, seen), **until
        )
    except TimeoutError as exc:
        fail(str(exc), code=1)
    if last_steps:
        _print_steps(w, seen)
    _workflow_outcome(w)


def _workflow_outcome(w: Any) -> None:
    if w.status == "succeeded":
        acc = w.result.get("accuracy") or {}
        b = acc.get("before", {}).get("tool_position_deviation_mm", {})
        a = acc.get("after", {}).get("tool_position_deviation_mm", {})
        if a and b:
            print(
                f"accuracy on held-out poses: tool position rms {b['rms']:.4g} mm before, "
                f"{a['rms']:.4g} mm after"
            )
        print(
            f"workflow {w.id} succeeded: {w.result.get('version')} deployed "
            f"(controller's active model {str(w.result.get('active_hash'))[:16]})"
        )
    elif w.status == "awaiting-approval":
        print(f"workflow {w.id} awaits approval by a deployer: parcal workflow approve {w.id}")
    else:
        print(f"workflow {w.id} {w.status}: {w.error}")
        raise typer.Exit(1)


def workflow_reconfigure(
    robot_id: int,
    assembly: Annotated[Path, typer.Option(help="parcal.assembly/1 JSON of the new build")],
    controller: Controller = None,
    label: Annotated[str, typer.Option(help="Label of the new configuration")] = "reconfiguration",
    tracker: Annotated[
        str, typer.Option(help="Measuring device for tool poses")
    ] = "simulated:thesis",
    calibration_poses: Annotated[int, typer.Option(min=3, help="Self-calibration poses")] = 30,
    end_effector_poses: Annotated[int, typer.Option(min=3, help="End-effector poses")] = 15,
    validation_poses: Annotated[int, typer.Option(min=3, help="Held-out poses")] = 10,
    seed: Annotated[int, typer.Option(min=0, help="Seed of the pose plan")] = 0,
    approval: Annotated[str, typer.Option(help="auto or manual")] = "auto",
    max_rms_mm: Annotated[
        float | None, typer.Option(help="Accept only if the held-out tool rms is below (mm)")
    ] = None,
    wait: FollowSteps = True,
    timeout: WaitTimeout = 600.0,
    url: Url = DEFAULT_URL,
    token: Token = None,
) -> None:
    """New configuration from a module assembly -> checks -> plan -> collect -> calibrate
    -> validate -> approve -> deploy (docs/workflow.md). The steps run in a worker; started
    with a token without the deployer role, it waits for a deployer's approval."""
    asm = read_json(assembly)
    if not isinstance(asm, dict):
        fail(f"{assembly}: must be a JSON object (parcal.assembly/1)")
    body: dict[str, Any] = {
        "robot_id": robot_id,
        "assembly": asm,
        "label": label,
        "tracker": tracker,
        "plan": {
            "calibration_poses": calibration_poses,
            "end_effector_poses": end_effector_poses,
            "validation_poses": validation_poses,
            "seed": seed,
        },
        "approval": approval,
    }
    if controller is not None:
        body["controller"] = controller
    if max_rms_mm is not None:
        body["acceptance"] = {"max_tool_position_rms_mm": max_rms_mm}
    with _client(url, token) as c:
        w = c.start_reconfigure(body)
        said = f"started (GET /workflows/{w.id})"
        _follow_workflow(c, w, said, wait, timeout, last_steps=True)


def workflow_example_assembly(
    out: Annotated[Path, typer.Option("--out", help="Where to write parcal.assembly/1")],
) -> None:
    """Write the module assembly of the thesis robot (section 6.1), a starting point."""
    from kinematics.modules import thesis_assembly

    write_json(out, thesis_assembly())
    print(f"wrote {out}")


def workflow_resume(
    workflow_id: int,
    wait: FollowSteps = True,
    timeout: WaitTimeout = 600.0,
    url: Url = DEFAULT_URL,
    token: Token = None,
) -> None:
    """Resume a failed or abandoned workflow from its first unfinished step."""
    with _client(url, token) as c:
        w = c.resume_workflow(workflow_id)
        _follow_workflow(c, w, "resumed", wait, timeout, last_steps=False)


def workflow_approve(
    workflow_id: int,
    reason: Annotated[str | None, typer.Option(help="Why (audited)")] = None,
    wait: Annotated[bool, typer.Option("--wait/--no-wait", help="Follow the deployment")] = True,
    timeout: WaitTimeout = 600.0,
    url: Url = DEFAULT_URL,
    token: Token = None,
) -> None:
    """Approve the validated model of a workflow awaiting approval (a deployer's token); it
    then deploys, as this deployer. A workflow started without the deployer role always
    waits for this."""
    with _client(url, token) as c:
        w = c.approve_workflow(workflow_id, reason)
        _follow_workflow(c, w, "approved", wait, timeout, last_steps=False, until_approval=False)


_group(
    workflow_app,
    _fn("reconfigure", workflow_reconfigure),
    _fn("example-assembly", workflow_example_assembly),
    _show(
        "show",
        "Show a workflow: every step's state, attempts and recorded output.",
        _ids("workflow_id"),
        lambda c, i: c.get_workflow(i),
    ),
    _list(lambda c, *a: c.list_workflows(*a), "List workflows.", WORKFLOW_ROWS, []),
    _fn("resume", workflow_resume),
    _fn("approve", workflow_approve),
)


# --------------------------------------------------------------------- demo
def demo(
    calibration_poses: Annotated[int, typer.Option(min=6, help="Self-calibration poses")] = 30,
    end_effector_poses: Annotated[int, typer.Option(min=3, help="End-effector poses")] = 15,
    validation_poses: Annotated[int, typer.Option(min=3, help="Held-out poses")] = 10,
    data_dir: Annotated[
        Path | None, typer.Option(help="Keep the demo database here (default: temporary)")
    ] = None,
    timeout: Annotated[
        float, typer.Option(min=1.0, help="Give up waiting for the workflow after this (s)")
    ] = 1800.0,
    tracker: Annotated[
        str,
        typer.Option(
            help="Tool-pose tracker: simulated:thesis (exact) or simulated:thesis:NOISE "
            "(docs/tracker-import.md)"
        ),
    ] = "simulated:thesis:laser-tracker,seed=1",
) -> None:
    """Reconfigure, calibrate and deploy a simulated robot end to end; prints the accuracy."""
    from clients.api.demo import run_demo

    t0 = time.perf_counter()
    try:
        run_demo(
            data_dir,
            plan={
                "calibration_poses": calibration_poses,
                "end_effector_poses": end_effector_poses,
                "validation_poses": validation_poses,
            },
            tracker=tracker,
            timeout=timeout,
        )
    except (RuntimeError, TimeoutError) as exc:
        fail(f"demo: {exc} (after {time.perf_counter() - t0:.1f} s)", code=1)


def register(app: typer.Typer) -> None:
    """Add the remote command groups, ``health`` and ``demo`` to the ``parcal`` command."""
    app.command("health")(health)
    app.add_typer(robots_app, name="robots")
    app.add_typer(configs_app, name="configs")
    app.add_typer(sessions_app, name="sessions")
    app.add_typer(jobs_app, name="jobs")
    app.add_typer(versions_app, name="versions")
    app.add_typer(deploy_app, name="deploy")
    app.add_typer(schedules_app, name="schedules")
    app.add_typer(tokens_app, name="tokens")
    app.add_typer(workflow_app, name="workflow")
    app.command("demo")(demo)
