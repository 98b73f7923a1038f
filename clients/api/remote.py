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
``PARCAL_TOKEN``). Records are printed as JSON (``show``) or as tables
(``list``; ``--json`` prints the JSON page). An error answer ends the command
with one line ``parcal: <status> <title>: <detail>`` (exit 2 for a refused
request, 1 for a server or connection failure).
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any

import typer
from pydantic import BaseModel

from clients.api.cli_util import fail, parse_options, read_json, write_json
from clients.api.client import DEFAULT_URL, Client, ConnectionFailed, ParcalError, ServerError
from clients.api.models import Job

Url = Annotated[
    str, typer.Option("--url", envvar="PARCAL_URL", help="Server URL (env PARCAL_URL).")
]
Token = Annotated[
    str | None,
    typer.Option("--token", envvar="PARCAL_TOKEN", help="API token (env PARCAL_TOKEN)."),
]
AsJson = Annotated[bool, typer.Option("--json", help="Print JSON instead of a table.")]
Limit = Annotated[int, typer.Option("--limit", min=1, help="Page size.")]
After = Annotated[int, typer.Option("--after", min=0, help="Start after this id.")]


# ------------------------------------------------------------------ helpers
@contextmanager
def _client(url: str, token: str | None) -> Iterator[Client]:
    """A client for the command; an API error ends the command with one line."""
    try:
        with Client(url, token) as c:
            yield c
    except ConnectionFailed as exc:
        fail(f"{url}: cannot connect ({exc.detail.split(': ', 1)[-1]})", code=1)
    except ParcalError as exc:
        fields = f" [{exc.field}]" if exc.field and exc.field not in exc.detail else ""
        fail(exc.one_line() + fields, code=1 if isinstance(exc, ServerError) else 2)


def _dump(obj: Any) -> None:
    if isinstance(obj, BaseModel):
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


# ------------------------------------------------------------------- health
def health(url: Url = DEFAULT_URL, token: Token = None) -> None:
    """Readiness of the server (database, broker); exit 1 when it is not ready."""
    with _client(url, token) as c:
        h = c.health_ready()
    _dump(h)
    if h.status != "ok":
        raise typer.Exit(1)


# ------------------------------------------------------------------- robots
robots_app = typer.Typer(help="Robots on the server.", no_args_is_help=True)


@robots_app.command("list")
def robots_list(
    url: Url = DEFAULT_URL,
    token: Token = None,
    limit: Limit = 50,
    after: After = 0,
    as_json: AsJson = False,
) -> None:
    """List robots."""
    with _client(url, token) as c:
        page = c.list_robots(limit, after)
    _page_out(
        page,
        as_json,
        "robots",
        ["id", "name", "configuration", "description"],
        lambda r: [r.id, r.name, r.current_configuration_id, r.description],
    )


@robots_app.command("show")
def robots_show(robot_id: int, url: Url = DEFAULT_URL, token: Token = None) -> None:
    """Show one robot."""
    with _client(url, token) as c:
        _dump(c.get_robot(robot_id))


@robots_app.command("create")
def robots_create(
    name: str,
    robot: Annotated[
        Path | None, typer.Option(help="parcal.robot/1 JSON: first configuration")
    ] = None,
    assembly: Annotated[Path | None, typer.Option(help="parcal.assembly/1 JSON instead")] = None,
    description: Annotated[str | None, typer.Option(help="Free text")] = None,
    label: Annotated[str | None, typer.Option(help="Label of the first configuration")] = None,
    url: Url = DEFAULT_URL,
    token: Token = None,
) -> None:
    """Create a robot, optionally with its first configuration."""
    body = _doc_or_assembly(robot, assembly)
    with _client(url, token) as c:
        _dump(c.create_robot(name, description=description, label=label, **body))


@robots_app.command("rename")
def robots_rename(
    robot_id: int,
    name: str,
    if_match: Annotated[str | None, typer.Option(help="ETag the robot must still have")] = None,
    url: Url = DEFAULT_URL,
    token: Token = None,
) -> None:
    """Rename a robot (If-Match honoured)."""
    with _client(url, token) as c:
        _dump(c.update_robot(robot_id, name=name, if_match=if_match))


# ----------------------------------------------------------- configurations
configs_app = typer.Typer(help="Configurations (assemblies) of robots.", no_args_is_help=True)


@configs_app.command("list")
def configs_list(
    robot_id: int,
    url: Url = DEFAULT_URL,
    token: Token = None,
    limit: Limit = 50,
    after: After = 0,
    as_json: AsJson = False,
) -> None:
    """List the configurations of robot ROBOT_ID."""
    with _client(url, token) as c:
        page = c.list_configurations(robot_id, limit, after)
    _page_out(
        page,
        as_json,
        f"configurations of robot {robot_id}",
        ["id", "label", "source", "legs", "joints", "valid from", "immutable"],
        lambda x: [x.id, x.label, x.source_kind, x.n_legs, x.n_joints, x.valid_from, x.immutable],
    )


@configs_app.command("show")
def configs_show(config_id: int, url: Url = DEFAULT_URL, token: Token = None) -> None:
    """Show one configuration with its dyad model."""
    with _client(url, token) as c:
        _dump(c.get_configuration(config_id))


@configs_app.command("create")
def configs_create(
    robot_id: int,
    robot: Annotated[Path | None, typer.Option(help="parcal.robot/1 JSON")] = None,
    assembly: Annotated[Path | None, typer.Option(help="parcal.assembly/1 JSON")] = None,
    label: Annotated[str | None, typer.Option(help="Label, e.g. 'after rebuild'")] = None,
    valid_from: Annotated[str | None, typer.Option(help="ISO 8601 time it holds from")] = None,
    url: Url = DEFAULT_URL,
    token: Token = None,
) -> None:
    """Add a configuration to ROBOT_ID (a reconfiguration is a new configuration)."""
    body = _doc_or_assembly(robot, assembly)
    if not body:
        fail("--robot or --assembly: one is required")
    with _client(url, token) as c:
        _dump(c.create_configuration(robot_id, label=label, valid_from=valid_from, **body))


@configs_app.command("export")
def configs_export(
    config_id: int,
    out: Annotated[Path, typer.Option("--out", help="Where to write parcal.robot/1")],
    url: Url = DEFAULT_URL,
    token: Token = None,
) -> None:
    """Write the configuration's model as parcal.robot/1."""
    with _client(url, token) as c:
        doc = c.configuration_robot(config_id)
    write_json(out, doc)
    print(f"wrote {out}")


# ----------------------------------------------------------------- sessions
sessions_app = typer.Typer(help="Measurement sessions (immutable).", no_args_is_help=True)


@sessions_app.command("upload")
def sessions_upload(
    config_id: int,
    file: Annotated[Path, typer.Argument(help="parcal.session/1 JSON or CSV (by extension)")],
    kind: Annotated[str | None, typer.Option(help="CSV: self-calibration or end-effector")] = None,
    device: Annotated[str | None, typer.Option(help="Measuring device")] = None,
    operator: Annotated[str | None, typer.Option(help="Who measured")] = None,
    measured_at: Annotated[str | None, typer.Option(help="ISO 8601 time")] = None,
    notes: Annotated[str | None, typer.Option(help="Free text")] = None,
    idempotency_key: Annotated[str | None, typer.Option(help="Retry-safe key")] = None,
    url: Url = DEFAULT_URL,
    token: Token = None,
) -> None:
    """Upload a session to configuration CONFIG_ID."""
    prov: dict[str, Any] = {
        "device": device,
        "operator": operator,
        "measured_at": measured_at,
        "notes": notes,
    }
    if file.suffix.lower() == ".csv":
        try:
            text = file.read_text(encoding="utf-8-sig")
        except OSError as exc:
            fail(f"{file}: cannot read: {exc.strerror or exc}")
        except UnicodeDecodeError:
            fail(f"{file}: CSV must be UTF-8")
        with _client(url, token) as c:
            _dump(
                c.upload_session(
                    config_id, csv=text, kind=kind, idempotency_key=idempotency_key, **prov
                )
            )
        return
    doc = read_json(file)
    if not isinstance(doc, dict):
        fail(f"{file}: must be a JSON object (parcal.session/1)")
    with _client(url, token) as c:
        _dump(
            c.upload_session(
                config_id, document=doc, kind=kind, idempotency_key=idempotency_key, **prov
            )
        )


@sessions_app.command("list")
def sessions_list(
    config_id: int,
    url: Url = DEFAULT_URL,
    token: Token = None,
    limit: Limit = 50,
    after: After = 0,
    as_json: AsJson = False,
) -> None:
    """List the sessions of configuration CONFIG_ID."""
    with _client(url, token) as c:
        page = c.list_sessions(config_id, limit, after)
    _page_out(
        page,
        as_json,
        f"sessions of configuration {config_id}",
        ["id", "kind", "poses", "device", "operator", "measured at"],
        lambda s: [
            s.id,
            s.kind,
            s.n_poses,
            s.provenance.device,
            s.provenance.operator,
            s.provenance.measured_at,
        ],
    )


@sessions_app.command("show")
def sessions_show(session_id: int, url: Url = DEFAULT_URL, token: Token = None) -> None:
    """Show a session's provenance and summary."""
    with _client(url, token) as c:
        _dump(c.get_session(session_id))


@sessions_app.command("download")
def sessions_download(
    session_id: int,
    out: Annotated[Path, typer.Option("--out", help="Where to write parcal.session/1")],
    url: Url = DEFAULT_URL,
    token: Token = None,
) -> None:
    """Write a stored session as parcal.session/1 (usable by the offline commands)."""
    with _client(url, token) as c:
        doc = c.session_document(session_id)
    write_json(out, doc)
    print(f"wrote {out}")


# --------------------------------------------------------------------- jobs
jobs_app = typer.Typer(help="Calibration jobs on the server.", no_args_is_help=True)


def follow_job(c: Client, job: Job, poll: float = 0.2, timeout: float | None = None) -> Job:
    """Show a live progress bar (iteration, metric) until the job has finished."""
    from rich.console import Console
    from rich.progress import BarColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

    console = Console(file=sys.stderr)
    with Progress(
        SpinnerColumn(),
        TextColumn("[bold]job {task.fields[job]}[/] {task.fields[status]:<9}"),
        BarColumn(),
        TextColumn("iteration {task.fields[iteration]}"),
        TextColumn("{task.fields[metric]}"),
        TimeElapsedColumn(),
        console=console,
        transient=False,
    ) as bar:
        task = bar.add_task(
            "job", total=None, job=job.id, status=job.status, iteration="-", metric=""
        )

        def update(j: Job) -> None:
            p = j.progress
            metric = f"{p.metric} = {p.value:.6g}" if p.metric and p.value is not None else ""
            it = "-" if p.iteration is None else str(p.iteration)
            bar.update(task, status=j.status, iteration=it, metric=metric)
            if j.finished:
                bar.update(task, total=1, completed=1)

        final = c.wait_job(job.id, poll=poll, timeout=timeout, on_update=update)
    return final


def _job_summary(j: Job) -> None:
    if j.status == "succeeded":
        print(f"job {j.id} succeeded: version {j.result_version} (id {j.result_version_id})")
    else:
        err = j.error
        reason = f": {err.title}: {err.detail}" if err is not None else ""
        print(f"job {j.id} {j.status}{reason}")


@jobs_app.command("submit")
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
            _dump(job)
            return
        try:
            final = follow_job(c, job, timeout=timeout)
        except TimeoutError as exc:
            fail(str(exc), code=1)
    _job_summary(final)
    if final.status != "succeeded":
        raise typer.Exit(1)


@jobs_app.command("list")
def jobs_list(
    status: Annotated[str | None, typer.Option(help="queued, running, succeeded, ...")] = None,
    config: Annotated[int | None, typer.Option("--config", help="Configuration id")] = None,
    url: Url = DEFAULT_URL,
    token: Token = None,
    limit: Limit = 50,
    after: After = 0,
    as_json: AsJson = False,
) -> None:
    """List jobs."""
    with _client(url, token) as c:
        page = c.list_jobs(status, config, limit, after)
    _page_out(
        page,
        as_json,
        "jobs",
        ["id", "configuration", "method", "status", "version", "created"],
        lambda j: [j.id, j.configuration_id, j.method, j.status, j.result_version, j.created_at],
    )


@jobs_app.command("show")
def jobs_show(job_id: int, url: Url = DEFAULT_URL, token: Token = None) -> None:
    """Show a job: status, progress, timings, error, result version."""
    with _client(url, token) as c:
        _dump(c.get_job(job_id))


@jobs_app.command("progress")
def jobs_progress(
    job_id: int,
    url: Url = DEFAULT_URL,
    token: Token = None,
    limit: Limit = 200,
    after: After = 0,
    as_json: AsJson = False,
) -> None:
    """The job's progress rows (one per iteration and metric)."""
    with _client(url, token) as c:
        page = c.job_progress(job_id, limit, after)
    _page_out(
        page,
        as_json,
        f"progress of job {job_id}",
        ["attempt", "iteration", "metric", "value"],
        lambda p: [p.attempt, p.iteration, p.metric, p.value],
    )


@jobs_app.command("wait")
def jobs_wait(
    job_id: int,
    timeout: Annotated[float | None, typer.Option(help="Give up after seconds")] = None,
    url: Url = DEFAULT_URL,
    token: Token = None,
) -> None:
    """Follow a job with a live progress bar until it has finished."""
    with _client(url, token) as c:
        try:
            final = follow_job(c, c.get_job(job_id), timeout=timeout)
        except TimeoutError as exc:
            fail(str(exc), code=1)
    _job_summary(final)
    if final.status != "succeeded":
        raise typer.Exit(1)


@jobs_app.command("cancel")
def jobs_cancel(job_id: int, url: Url = DEFAULT_URL, token: Token = None) -> None:
    """Cancel a job (a running one stops at its next iteration)."""
    with _client(url, token) as c:
        _dump(c.cancel_job(job_id))


# ----------------------------------------------------------------- versions
versions_app = typer.Typer(help="The model registry: versions and aliases.", no_args_is_help=True)


@versions_app.command("list")
def versions_list(
    config_id: int,
    url: Url = DEFAULT_URL,
    token: Token = None,
    limit: Limit = 50,
    after: After = 0,
    as_json: AsJson = False,
) -> None:
    """List the versions of configuration CONFIG_ID."""
    with _client(url, token) as c:
        page = c.list_versions(config_id, limit, after)

    def row(v: Any) -> list[Any]:
        after_m = v.metrics.get("calibration", {}).get("after", {})
        first = next(iter(after_m.items()), None)
        metric = f"{first[0]} = {first[1]:.4g}" if first and isinstance(first[1], float) else ""
        return [v.id, v.label, v.lineage.method, ", ".join(v.aliases), metric, v.content_hash[:12]]

    _page_out(
        page,
        as_json,
        f"versions of configuration {config_id}",
        ["id", "version", "method", "aliases", "after", "hash"],
        row,
    )


@versions_app.command("show")
def versions_show(version_id: int, url: Url = DEFAULT_URL, token: Token = None) -> None:
    """Show a version: lineage, metrics, aliases, tags."""
    with _client(url, token) as c:
        _dump(c.get_version(version_id))


@versions_app.command("resolve")
def versions_resolve(
    config_id: int,
    ref: Annotated[str, typer.Argument(help="3, v3 or an alias (candidate, approved, deployed)")],
    url: Url = DEFAULT_URL,
    token: Token = None,
) -> None:
    """Show the version REF of a configuration."""
    with _client(url, token) as c:
        _dump(c.resolve_version(config_id, ref))


@versions_app.command("diff")
def versions_diff(
    version_id: int,
    other: int,
    url: Url = DEFAULT_URL,
    token: Token = None,
) -> None:
    """What changed from VERSION_ID to OTHER (twist coordinates of T0, leg ends, metrics)."""
    with _client(url, token) as c:
        _dump(c.diff_versions(version_id, other))


@versions_app.command("aliases")
def versions_aliases(config_id: int, url: Url = DEFAULT_URL, token: Token = None) -> None:
    """The aliases of configuration CONFIG_ID."""
    with _client(url, token) as c:
        out = c.list_aliases(config_id)
    _table(
        f"aliases of configuration {config_id}",
        ["alias", "version", "id", "updated", "etag"],
        [[a.name, a.version, a.version_id, a.updated_at, a.etag] for a in out.items],
    )


@versions_app.command("alias")
def versions_alias(
    config_id: int,
    name: Annotated[str, typer.Argument(help="candidate, approved or deployed")],
    version: Annotated[str, typer.Argument(help="v3, 3 or another alias")],
    reason: Annotated[str | None, typer.Option(help="Why (audited)")] = None,
    if_match: Annotated[str | None, typer.Option(help="ETag the alias must still have")] = None,
    url: Url = DEFAULT_URL,
    token: Token = None,
) -> None:
    """Point alias NAME of a configuration at VERSION."""
    with _client(url, token) as c:
        _dump(c.set_alias(config_id, name, version, reason=reason, if_match=if_match))


@versions_app.command("rollback")
def versions_rollback(
    config_id: int,
    name: str,
    if_match: Annotated[str | None, typer.Option(help="ETag the alias must still have")] = None,
    url: Url = DEFAULT_URL,
    token: Token = None,
) -> None:
    """Move alias NAME back to where it pointed before its last move."""
    with _client(url, token) as c:
        _dump(c.rollback_alias(config_id, name, if_match=if_match))


@versions_app.command("export")
def versions_export(
    version_id: int,
    out: Annotated[Path, typer.Option("--out", help="Where to write parcal.robot/1")],
    url: Url = DEFAULT_URL,
    token: Token = None,
) -> None:
    """Write the version's model as parcal.robot/1 (usable by the offline commands)."""
    with _client(url, token) as c:
        doc = c.export_version(version_id)
    write_json(out, doc)
    print(f"wrote {out}")


@versions_app.command("tag")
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


# ------------------------------------------------------------------- deploy
deploy_app = typer.Typer(help="Deploy versions to robot controllers.", no_args_is_help=True)


@deploy_app.command("push")
def deploy_push(
    version_id: int,
    controller: Annotated[
        str | None,
        typer.Option(help="Controller bus, e.g. hub:///tmp/pc.sock (default: the server's)"),
    ] = None,
    wait: Annotated[bool, typer.Option("--wait", help="Wait until it is pushed")] = False,
    timeout: Annotated[float, typer.Option(help="--wait: give up after seconds")] = 60.0,
    idempotency_key: Annotated[str | None, typer.Option(help="Retry-safe key")] = None,
    url: Url = DEFAULT_URL,
    token: Token = None,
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
        _dump(d)
    if wait and d.status != "deployed":
        raise typer.Exit(1)


@deploy_app.command("list")
def deploy_list(
    version: Annotated[int | None, typer.Option("--version", help="Version id")] = None,
    config: Annotated[int | None, typer.Option("--config", help="Configuration id")] = None,
    status: Annotated[str | None, typer.Option(help="pending, pushing, deployed, ...")] = None,
    url: Url = DEFAULT_URL,
    token: Token = None,
    limit: Limit = 50,
    after: After = 0,
    as_json: AsJson = False,
) -> None:
    """List deployments."""
    with _client(url, token) as c:
        page = c.list_deployments(version, config, status, limit, after)
    _page_out(
        page,
        as_json,
        "deployments",
        ["id", "version", "controller", "status", "detail", "created"],
        lambda d: [d.id, d.version_id, d.controller, d.status, d.detail[:60], d.created_at],
    )


@deploy_app.command("show")
def deploy_show(deployment_id: int, url: Url = DEFAULT_URL, token: Token = None) -> None:
    """Show a deployment and its status."""
    with _client(url, token) as c:
        _dump(c.get_deployment(deployment_id))


# ---------------------------------------------------------------- schedules
schedules_app = typer.Typer(help="Recalibration schedules.", no_args_is_help=True)


@schedules_app.command("create")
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
        _dump(c.create_schedule(config_id, body))


@schedules_app.command("list")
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


@schedules_app.command("show")
def schedules_show(schedule_id: int, url: Url = DEFAULT_URL, token: Token = None) -> None:
    """Show a schedule and its recent runs."""
    with _client(url, token) as c:
        _dump(c.get_schedule(schedule_id))


@schedules_app.command("enable")
def schedules_enable(schedule_id: int, url: Url = DEFAULT_URL, token: Token = None) -> None:
    """Enable a schedule."""
    with _client(url, token) as c:
        _dump(c.set_schedule_enabled(schedule_id, True))


@schedules_app.command("disable")
def schedules_disable(schedule_id: int, url: Url = DEFAULT_URL, token: Token = None) -> None:
    """Disable a schedule."""
    with _client(url, token) as c:
        _dump(c.set_schedule_enabled(schedule_id, False))


@schedules_app.command("delete")
def schedules_delete(schedule_id: int, url: Url = DEFAULT_URL, token: Token = None) -> None:
    """Delete a schedule."""
    with _client(url, token) as c:
        c.delete_schedule(schedule_id)
    print(f"deleted schedule {schedule_id}")


# ------------------------------------------------------------------- tokens
tokens_app = typer.Typer(help="API tokens (admin).", no_args_is_help=True)


@tokens_app.command("me")
def tokens_me(url: Url = DEFAULT_URL, token: Token = None) -> None:
    """Which token this is (name, role)."""
    with _client(url, token) as c:
        _dump(c.me())


@tokens_app.command("list")
def tokens_list(
    url: Url = DEFAULT_URL,
    token: Token = None,
    limit: Limit = 50,
    after: After = 0,
    as_json: AsJson = False,
) -> None:
    """List tokens (never their secrets)."""
    with _client(url, token) as c:
        page = c.list_tokens(limit, after)
    _page_out(
        page,
        as_json,
        "tokens",
        ["id", "name", "role", "prefix", "created", "revoked"],
        lambda t: [t.id, t.name, t.role, t.prefix, t.created_at, t.revoked_at],
    )


@tokens_app.command("create")
def tokens_create(
    name: str,
    role: Annotated[str, typer.Option(help="viewer, operator, deployer or admin")],
    url: Url = DEFAULT_URL,
    token: Token = None,
) -> None:
    """Create a token; its secret is printed once."""
    with _client(url, token) as c:
        _dump(c.create_token(name, role))


@tokens_app.command("revoke")
def tokens_revoke(token_id: int, url: Url = DEFAULT_URL, token: Token = None) -> None:
    """Revoke a token."""
    with _client(url, token) as c:
        c.revoke_token(token_id)
    print(f"revoked token {token_id}")


# ----------------------------------------------------------------- workflow
workflow_app = typer.Typer(help="Factory workflows (reconfiguration).", no_args_is_help=True)


def _print_steps(w: Any, seen: set[tuple[str, str]]) -> None:
    from clients.api.demo import _step_note

    for st in w.steps:
        key = (st.name, st.status)
        if st.status in ("succeeded", "failed", "waiting") and key not in seen:
            seen.add(key)
            print(f"  [{st.status:>9}] {st.name:<17} {_step_note(st.name, st.output, st.error)}")


@workflow_app.command("reconfigure")
def workflow_reconfigure(
    robot_id: int,
    assembly: Annotated[Path, typer.Option(help="parcal.assembly/1 JSON of the new build")],
    controller: Annotated[
        str | None,
        typer.Option(help="Controller bus, e.g. hub:///tmp/pc.sock (default: the server's)"),
    ] = None,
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
    wait: Annotated[bool, typer.Option("--wait/--no-wait", help="Follow the steps")] = True,
    timeout: Annotated[float, typer.Option(help="--wait: give up after seconds")] = 600.0,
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
        print(f"workflow {w.id} started (GET /workflows/{w.id})")
        if not wait:
            return
        seen: set[tuple[str, str]] = set()
        try:
            w = c.wait_workflow(w.id, timeout=timeout, on_update=lambda x: _print_steps(x, seen))
        except TimeoutError as exc:
            fail(str(exc), code=1)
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


@workflow_app.command("example-assembly")
def workflow_example_assembly(
    out: Annotated[Path, typer.Option("--out", help="Where to write parcal.assembly/1")],
) -> None:
    """Write the module assembly of the thesis robot (section 6.1), a starting point."""
    from kinematics.modules import thesis_assembly

    write_json(out, thesis_assembly())
    print(f"wrote {out}")


@workflow_app.command("show")
def workflow_show(workflow_id: int, url: Url = DEFAULT_URL, token: Token = None) -> None:
    """Show a workflow: every step's state, attempts and recorded output."""
    with _client(url, token) as c:
        _dump(c.get_workflow(workflow_id))


@workflow_app.command("list")
def workflow_list(
    url: Url = DEFAULT_URL,
    token: Token = None,
    limit: Limit = 50,
    after: After = 0,
    as_json: AsJson = False,
) -> None:
    """List workflows."""
    with _client(url, token) as c:
        page = c.list_workflows(limit, after)
    _page_out(
        page,
        as_json,
        "workflows",
        ["id", "kind", "robot", "status", "step", "error"],
        lambda w: [w.id, w.kind, w.robot_id, w.status, w.current_step, w.error],
    )


@workflow_app.command("resume")
def workflow_resume(
    workflow_id: int,
    wait: Annotated[bool, typer.Option("--wait/--no-wait", help="Follow the steps")] = True,
    timeout: Annotated[float, typer.Option(help="--wait: give up after seconds")] = 600.0,
    url: Url = DEFAULT_URL,
    token: Token = None,
) -> None:
    """Resume a failed or abandoned workflow from its first unfinished step."""
    with _client(url, token) as c:
        w = c.resume_workflow(workflow_id)
        print(f"workflow {w.id} resumed")
        if not wait:
            return
        seen: set[tuple[str, str]] = set()
        try:
            w = c.wait_workflow(w.id, timeout=timeout, on_update=lambda x: _print_steps(x, seen))
        except TimeoutError as exc:
            fail(str(exc), code=1)
    _workflow_outcome(w)


@workflow_app.command("approve")
def workflow_approve(
    workflow_id: int,
    reason: Annotated[str | None, typer.Option(help="Why (audited)")] = None,
    wait: Annotated[bool, typer.Option("--wait/--no-wait", help="Follow the deployment")] = True,
    timeout: Annotated[float, typer.Option(help="--wait: give up after seconds")] = 600.0,
    url: Url = DEFAULT_URL,
    token: Token = None,
) -> None:
    """Approve the validated model of a workflow awaiting approval (a deployer's token); it
    then deploys, as this deployer. A workflow started without the deployer role always
    waits for this."""
    with _client(url, token) as c:
        w = c.approve_workflow(workflow_id, reason)
        print(f"workflow {w.id} approved")
        if not wait:
            return
        seen: set[tuple[str, str]] = set()
        try:
            w = c.wait_workflow(
                w.id,
                timeout=timeout,
                on_update=lambda x: _print_steps(x, seen),
                until_approval=False,
            )
        except TimeoutError as exc:
            fail(str(exc), code=1)
    _workflow_outcome(w)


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
