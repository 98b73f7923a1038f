"""``make chaos``: a bounded chaos run of the whole production topology, then invariants.

Starts, as real processes, the API (``parcal serve --no-worker``), two Celery
workers (``celery -A workers.app worker``, what ``parcal worker`` runs, with
distinct node names), a Redis server of its own on its own port, a PostgreSQL
database of its own (random name, dropped at the end) and the PowerCube
controller simulator (``parcal controller-sim --socket ...``). A seeded
workload (session uploads, calibration jobs - some slow, some bad, some
cancelled - alias moves and rollbacks, tags, manual version uploads,
deployments, reconfiguration workflows and cheap reads ``GET /versions/{id}``)
runs against the API while a chaos thread, with its own seeded RNG, at random

* SIGKILLs a worker (its process group, or only its pool child) and restarts it,
* restarts Redis (SIGKILL, no persistence, down for a few seconds),
* terminates the PostgreSQL connections of the run's database
  (``pg_terminate_backend``),
* degrades the CAN link: with the link-fault options of ``parcal controller-sim``
  (``--loss`` / ``--corrupt`` / ``--duplicate`` / ``--delay-ms``, when the
  simulator has them) it restarts the simulator with them until the next
  toggle; it also freezes the simulator (SIGSTOP/SIGCONT: a silent controller),
  and without fault options kills it for a few seconds and starts it again.

After ``--duration`` seconds the faults stop, every process is brought back and
a bounded drain waits for every job, deployment and workflow to end. Then the
invariants are checked by reading the database directly (SQLAlchemy, read-only
transactions) and through the API (see :func:`check_invariants`); the counts are
printed and the exit status is 1 when an invariant fails.

    .venv/bin/python -m bench.chaos                # ~180 s of chaos + drain (budget 300 s)
    .venv/bin/python -m bench.chaos --quick        # 25 s of chaos, ~2 min in all
    .venv/bin/python -m bench.chaos --seed 7 --json out.json

See docs/chaos.md.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import json
import os
import random
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, ClassVar

ROOT = Path(__file__).resolve().parents[1]
if __package__ in (None, ""):  # run as a file: bench/ is a namespace package of the repository
    sys.path.insert(0, str(ROOT))

from bench.common import CELERY_QUIET, CELERY_WORKER  # noqa: E402

BIN = Path(sys.executable).parent
PG_ADMIN_URL = os.environ.get(
    "PARCAL_CHAOS_PG_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/postgres"
)
JOB_TERMINAL = ("succeeded", "failed", "cancelled")
DEPLOYMENT_TERMINAL = ("deployed", "rejected", "failed")
WORKFLOW_TERMINAL = ("succeeded", "failed")
#: Seconds kept free in the budget after the chaos phase: the drain (5-55 s in the runs of
#: docs/chaos.md) and stopping the stack and checking the invariants (about 30 s).
DRAIN_RESERVE_S = 80.0
#: Seconds the budget keeps for stopping the stack and checking, when it bounds the drain.
TEARDOWN_S = 25.0
#: Routes whose 503 is the designed answer to an outage (a health check, not a request).
HEALTH_ROUTES = ("GET /health/ready",)


# =========================================================================== invariants
# Plain records, filled from the database / the API / the workload's own log, so
# that the checker can be tested on hand-made data (tests/deploy/test_chaos_invariants.py).


@dataclass(frozen=True)
class _Row:
    """A record of a database row, by its id."""

    id: int


@dataclass(frozen=True)
class JobRec(_Row):
    status: str
    configuration_id: int
    result_version_id: int | None = None
    error: str = ""  # the error's title and detail (failed jobs)


@dataclass(frozen=True)
class VersionRec(_Row):
    configuration_id: int
    number: int
    job_id: int | None = None


@dataclass(frozen=True)
class DeploymentRec(_Row):
    status: str
    model_hash: str | None = None
    active_hash: str | None = None
    started_at: float | None = None  # epoch seconds (the last claim)
    finished_at: float | None = None
    detail: str = ""
    tries: int = 0


@dataclass(frozen=True)
class ActivationRec:
    """One model activation by the controller (``controller-sim --activation-log``)."""

    transfer_id: int
    hash: str
    version: str = ""


@dataclass(frozen=True)
class AuditRec(_Row):
    action: str
    resource: str
    request_id: str | None = None
    details: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class ResponseRec:
    t: float  # epoch seconds when the answer (or the failure) came
    route: str  # "METHOD /template"
    status: int  # 0: no answer (connection error or timeout)
    retry_after: bool = False
    request_id: str = ""
    error: str = ""
    seconds: float = 0.0  # time from sending to the answer (or the failure)


@dataclass(frozen=True)
class WriteRec:
    """A successful state-changing request that the service says it audits."""

    t: float
    action: str  # the audit action expected: alias.move, tag.add, deployment.create
    resource: str
    request_id: str
    deployment_id: int | None = None


@dataclass(frozen=True)
class Fault:
    kind: str
    t0: float
    t1: float
    detail: str = ""


@dataclass
class Observed:
    jobs: list[JobRec] = field(default_factory=list)
    versions: list[VersionRec] = field(default_factory=list)
    deployments: list[DeploymentRec] = field(default_factory=list)
    audit_db: list[AuditRec] = field(default_factory=list)
    audit_api: list[AuditRec] | None = None
    responses: list[ResponseRec] = field(default_factory=list)
    writes: list[WriteRec] = field(default_factory=list)
    manual_version_ids: set[int] = field(default_factory=set)
    faults: list[Fault] = field(default_factory=list)
    controller_hash: str | None = None
    controller_boot_hash: str | None = None
    controller_restarts: list[float] = field(default_factory=list)  # epoch s of each (re)start
    workflows: dict[int, str] = field(default_factory=dict)
    workflow_errors: dict[int, str] = field(default_factory=dict)
    activations: list[ActivationRec] | None = None  # None: the simulator has no log
    api_jobs: dict[int, str] | None = None  # id -> status as GET /jobs lists them
    api_deployments: dict[int, str] | None = None


@dataclass
class InvariantResult:
    name: str
    ok: bool
    checked: int
    violations: list[str] = field(default_factory=list)


def check_jobs(jobs: Iterable[JobRec]) -> InvariantResult:
    """Every job is in exactly one terminal state (none queued or running after the drain)."""
    jobs = list(jobs)
    bad = [f"job {j.id}: status {j.status!r}" for j in jobs if j.status not in JOB_TERMINAL]
    return InvariantResult("jobs terminal", not bad, len(jobs), bad)


def check_versions(
    versions: Iterable[VersionRec], jobs: Iterable[JobRec], manual_ids: set[int]
) -> InvariantResult:
    """Gapless v1..vn per configuration; each version tied to exactly one succeeded job
    (whose result it is) or to an explicit manual upload; each succeeded job has one."""
    versions, jobs = list(versions), list(jobs)
    bad: list[str] = []
    by_cfg: dict[int, list[int]] = {}
    for v in versions:
        by_cfg.setdefault(v.configuration_id, []).append(v.number)
    for cid, nums in sorted(by_cfg.items()):
        s = sorted(nums)
        if s != list(range(1, len(s) + 1)):
            dup = sorted(n for n, c in Counter(s).items() if c > 1)
            missing = sorted(set(range(1, max(s) + 1)) - set(s))
            bad.append(f"configuration {cid}: numbers {s} (missing {missing}, duplicated {dup})")
    job_by_id = {j.id: j for j in jobs}
    per_job = Counter(v.job_id for v in versions if v.job_id is not None)
    for v in versions:
        if v.job_id is None:
            if v.id not in manual_ids:
                bad.append(
                    f"version {v.id} (configuration {v.configuration_id} v{v.number}): "
                    "no job and not one of the workload's manual uploads"
                )
            continue
        j = job_by_id.get(v.job_id)
        if j is None:
            bad.append(f"version {v.id}: job {v.job_id} does not exist")
            continue
        if per_job[v.job_id] > 1:
            bad.append(f"version {v.id}: job {v.job_id} has {per_job[v.job_id]} versions")
        if j.status != "succeeded":
            bad.append(f"version {v.id}: its job {j.id} is {j.status!r}, not succeeded")
        elif j.result_version_id != v.id:
            bad.append(f"version {v.id}: job {j.id} names version {j.result_version_id}")
        if j.configuration_id != v.configuration_id:
            bad.append(f"version {v.id}: job {j.id} is of configuration {j.configuration_id}")
    for j in jobs:
        if j.status == "succeeded" and per_job[j.id] != 1:
            bad.append(f"job {j.id}: succeeded with {per_job[j.id]} versions")
    return InvariantResult("versions gapless, one per job", not bad, len(versions), bad)


def expected_active_hash(
    deployments: Iterable[DeploymentRec], boot_hash: str | None, restarts: Iterable[float]
) -> tuple[set[str | None], str]:
    """The hashes the controller may report now, and why.

    The controller runs the model of the last verified (``deployed``) deployment
    that was claimed after the controller's last (re)start - a restarted simulator
    forgets its model and runs its boot model again. A restart inside that
    deployment's claim..finish window makes both answers acceptable.
    """
    last_restart = max(restarts, default=float("-inf"))
    deployed = sorted(
        (d for d in deployments if d.status == "deployed"),
        key=lambda d: (d.finished_at or 0.0, d.id),
    )
    after = [d for d in deployed if (d.started_at or 0.0) > last_restart]
    if after:
        d = after[-1]
        return {d.model_hash}, f"deployment {d.id} (the last verified one)"
    straddling = [
        d
        for d in deployed
        if (d.started_at or 0.0) <= last_restart <= (d.finished_at or float("inf"))
    ]
    if straddling:
        d = straddling[-1]
        return (
            {boot_hash, d.model_hash},
            f"the boot model or deployment {d.id} (the controller restarted during it)",
        )
    return {boot_hash}, "the boot model (no verified deployment since the last restart)"


def check_deployments(
    deployments: Iterable[DeploymentRec],
    controller_hash: str | None,
    boot_hash: str | None,
    restarts: Iterable[float],
) -> InvariantResult:
    """Every deployment ended; a verified one saw its own hash active; the controller
    now runs exactly the model of the last verified deployment."""
    deployments = list(deployments)
    bad: list[str] = []
    for d in deployments:
        if d.status not in DEPLOYMENT_TERMINAL:
            bad.append(f"deployment {d.id}: status {d.status!r} after the drain")
        if d.status == "deployed" and (not d.model_hash or d.active_hash != d.model_hash):
            bad.append(
                f"deployment {d.id}: deployed with active hash {d.active_hash} "
                f"!= model hash {d.model_hash}"
            )
    allowed, why = expected_active_hash(deployments, boot_hash, list(restarts))
    if controller_hash is None:
        bad.append("the controller's active hash could not be read")
    elif controller_hash not in allowed:
        owners = [f"{d.id} ({d.status})" for d in deployments if d.model_hash == controller_hash]
        bad.append(
            f"controller runs {controller_hash[:16]}, expected {why}: "
            f"{', '.join(str(h)[:16] for h in allowed)}; deployments with that hash: "
            f"{owners or 'none'}"
        )
    return InvariantResult("deployments ended, controller hash", not bad, len(deployments), bad)


def check_activations(
    activations: Iterable[ActivationRec], deployments: Iterable[DeploymentRec]
) -> InvariantResult:
    """Every model the controller activated was sent by a deployment (transfer id =
    deployment id) with that hash and is recorded as ``deployed``; every ``deployed``
    record was activated."""
    activations, deployments = list(activations), list(deployments)
    by_tid = {d.id & 0xFFFFFFFF: d for d in deployments}
    bad: list[str] = []
    activated: set[int] = set()
    for a in activations:
        d = by_tid.get(a.transfer_id)
        if d is None:
            bad.append(
                f"controller activated transfer {a.transfer_id} ({a.hash[:16]}, {a.version}) "
                "that no deployment sent"
            )
            continue
        activated.add(d.id)
        if d.model_hash and a.hash != d.model_hash:
            bad.append(
                f"deployment {d.id}: controller activated {a.hash[:16]}, the record says "
                f"{d.model_hash[:16]}"
            )
        if d.status != "deployed":
            bad.append(
                f"deployment {d.id}: the controller activated its model ({a.hash[:16]}), "
                f"but it is recorded as {d.status!r}: {d.detail}".rstrip(": ")
            )
    for d in deployments:
        if d.status == "deployed" and d.id not in activated:
            bad.append(f"deployment {d.id}: recorded as deployed, never activated")
    return InvariantResult("activations recorded", not bad, len(activations), bad)


def check_api_agrees(
    jobs: Iterable[JobRec],
    deployments: Iterable[DeploymentRec],
    api_jobs: dict[int, str],
    api_deployments: dict[int, str],
) -> InvariantResult:
    """The API lists the same jobs and deployments, in the same states, as the tables."""
    bad: list[str] = []
    n = 0
    for what, rows, api in (("job", jobs, api_jobs), ("deployment", deployments, api_deployments)):
        db = {r.id: r.status for r in rows}
        n += len(db)
        for i in sorted(db.keys() | api.keys()):
            if db.get(i) != api.get(i):
                bad.append(f"{what} {i}: table says {db.get(i)!r}, the API {api.get(i)!r}")
    return InvariantResult("API agrees with the tables", not bad, n, bad)


def in_outage(t: float, faults: Iterable[Fault], grace: float) -> bool:
    return any(f.t0 - 1.0 <= t <= f.t1 + grace for f in faults)


def check_responses(
    responses: Iterable[ResponseRec], faults: Iterable[Fault], grace: float = 15.0
) -> InvariantResult:
    """No 5xx other than a 503 with Retry-After during an outage (health checks excepted);
    every request got an answer."""
    responses, faults = list(responses), list(faults)
    bad: list[str] = []
    for r in responses:
        if r.route in HEALTH_ROUTES:
            continue
        if r.status == 0:
            bad.append(f"{r.route}: no answer ({r.error}) [rid {r.request_id}]")
        elif r.status >= 500:
            if r.status != 503 or not r.retry_after:
                bad.append(
                    f"{r.route}: {r.status}{' with' if r.retry_after else ' without'} "
                    f"Retry-After at {_clock(r.t)} [rid {r.request_id}] {r.error}".rstrip()
                )
            elif not in_outage(r.t, faults, grace):
                bad.append(f"{r.route}: 503 outside any outage at {_clock(r.t)}")
    return InvariantResult("no 5xx but 503 + Retry-After", not bad, len(responses), bad)


def check_audit(
    writes: Iterable[WriteRec],
    audit: Iterable[AuditRec],
    deployments: Iterable[DeploymentRec],
    audit_api: Iterable[AuditRec] | None = None,
) -> InvariantResult:
    """Every audited write of the workload is in the audit log (action, resource, request id;
    a deployment.create names its deployment); each ended deployment has exactly one
    deployment.finish; the API's audit list equals the table."""
    writes, audit = list(writes), list(audit)
    bad: list[str] = []
    index: dict[tuple[str, str, str | None], list[AuditRec]] = {}
    for a in audit:
        index.setdefault((a.action, a.resource, a.request_id), []).append(a)
    for w in writes:
        hits = index.get((w.action, w.resource, w.request_id), [])
        if w.deployment_id is not None:
            hits = [a for a in hits if a.details.get("deployment_id") == w.deployment_id]
        if not hits:
            extra = f" (deployment {w.deployment_id})" if w.deployment_id is not None else ""
            bad.append(f"{w.action} {w.resource}{extra} [rid {w.request_id}]: not audited")
    finishes = Counter(a.resource for a in audit if a.action == "deployment.finish")
    for d in deployments:
        n = finishes.get(f"deployments/{d.id}", 0)
        if d.status in DEPLOYMENT_TERMINAL and n != 1:
            bad.append(f"deployment {d.id} ({d.status}): {n} deployment.finish records")
    if audit_api is not None:
        api_ids = {a.id for a in audit_api}
        db_ids = {a.id for a in audit}
        if api_ids != db_ids:
            bad.append(
                f"GET /audit lists {len(api_ids)} records, the table has {len(db_ids)} "
                f"(only in API: {sorted(api_ids - db_ids)[:5]}, "
                f"only in table: {sorted(db_ids - api_ids)[:5]})"
            )
    return InvariantResult("audit complete", not bad, len(writes), bad)


def check_invariants(o: Observed, grace: float = 15.0) -> list[InvariantResult]:
    return [
        check_jobs(o.jobs),
        check_versions(o.versions, o.jobs, o.manual_version_ids),
        check_deployments(
            o.deployments, o.controller_hash, o.controller_boot_hash, o.controller_restarts
        ),
        check_responses(o.responses, o.faults, grace),
        check_audit(o.writes, o.audit_db, o.deployments, o.audit_api),
        *([check_activations(o.activations, o.deployments)] if o.activations is not None else []),
        *(
            [check_api_agrees(o.jobs, o.deployments, o.api_jobs, o.api_deployments)]
            if o.api_jobs is not None and o.api_deployments is not None
            else []
        ),
    ]


def _git_revision() -> str:
    """The commit under test, ``+dirty`` when the work tree has uncommitted changes."""
    try:
        rev = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=ROOT
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            cwd=ROOT,
        ).stdout.strip()
    except OSError:
        return "unknown"
    return rev + ("+dirty" if dirty else "")


def _clock(t: float) -> str:
    return dt.datetime.fromtimestamp(t, dt.UTC).strftime("%H:%M:%S.%f")[:-3]


# =========================================================================== processes


def free_port(preferred: int | None = None) -> int:
    if preferred:
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", preferred))
                return preferred
            except OSError:
                pass
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Proc:
    """A child in its own process group (a SIGKILL of the group reaches its children)."""

    def __init__(self, name: str, cmd: list[str], env: dict[str, str], logdir: Path) -> None:
        self.name, self.cmd, self.env, self.logdir = name, cmd, env, logdir
        self.p: subprocess.Popen[bytes] | None = None
        self.starts = 0

    @property
    def log(self) -> Path:
        return self.logdir / f"{self.name}.log"

    def start(self) -> Proc:
        self.starts += 1
        with open(self.log, "ab") as f:
            f.write(f"\n=== start {self.starts} at {_clock(time.time())}\n".encode())
            f.flush()
            self.p = subprocess.Popen(
                self.cmd,
                cwd=ROOT,
                env=self.env,
                stdout=f,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
        return self

    def alive(self) -> bool:
        return self.p is not None and self.p.poll() is None

    def signal_group(self, sig: int) -> None:
        if self.p is not None:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self.p.pid, sig)

    def kill(self) -> None:
        if self.p is None:
            return
        self.signal_group(signal.SIGCONT)
        self.signal_group(signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.p.wait(10)

    def stop(self, timeout: float = 5.0) -> None:
        if self.p is None or self.p.poll() is not None:
            self.signal_group(signal.SIGKILL)  # leftovers of the group
            return
        self.signal_group(signal.SIGCONT)
        self.signal_group(signal.SIGTERM)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.p.wait(timeout)
        self.signal_group(signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.p.wait(5)

    def children(self) -> list[int]:
        if self.p is None:
            return []
        out = subprocess.run(
            ["ps", "-o", "pid=", "--ppid", str(self.p.pid)], capture_output=True, text=True
        )
        return [int(x) for x in out.stdout.split()]

    def tail(self, n: int = 3000) -> str:
        try:
            return self.log.read_text(errors="replace")[-n:]
        except OSError:
            return ""


def wait_for(pred: Callable[[], bool], timeout: float, what: str, step: float = 0.1) -> None:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        with contextlib.suppress(Exception):
            if pred():
                return
        time.sleep(step)
    raise RuntimeError(f"timed out after {timeout:.0f} s waiting for {what}")


def sim_options(env: dict[str, str]) -> set[str]:
    """The link-fault and logging options ``parcal controller-sim`` offers (flag names)."""
    out = subprocess.run(
        [str(BIN / "parcal"), "controller-sim", "--help"],
        capture_output=True,
        text=True,
        env={**env, "COLUMNS": "200"},
        cwd=ROOT,
    ).stdout
    known = ("loss", "corrupt", "duplicate", "delay-ms", "fault-seed", "activation-log")
    return {k for k in known if re.search(rf"--{k}\b", out)}


#: Ranges of the link faults of a degraded period (drawn by the chaos RNG).
LINK_FAULTS = {
    "loss": (0.02, 0.15),
    "corrupt": (0.0, 0.05),
    "duplicate": (0.0, 0.05),
    "delay-ms": (0.0, 5.0),
}


# =========================================================================== the stack


class Stack:
    """API + 2 workers + own Redis + own PostgreSQL database + controller simulator."""

    def __init__(self, work: Path, seed: int) -> None:
        self.work = work
        self.logdir = work / "logs"
        self.logdir.mkdir(parents=True, exist_ok=True)
        self.db_name = f"parcal_chaos_{uuid.uuid4().hex[:10]}"
        self.db_url = PG_ADMIN_URL.rsplit("/", 1)[0] + f"/{self.db_name}"
        self.redis_port = free_port(6391)
        self.api_port = free_port()
        self.sock = str(Path(tempfile.mkdtemp(prefix="pcx-")) / "controller.sock")
        self.controller = f"hub://{self.sock}"
        self.admin_token = f"pcl_chaos-admin-{uuid.uuid4().hex}"
        self.base = f"http://127.0.0.1:{self.api_port}"
        env = {k: v for k, v in os.environ.items() if not k.startswith("PARCAL_")}
        env.update(
            {
                "PARCAL_DATABASE_URL": self.db_url,
                "PARCAL_BROKER_URL": f"redis://127.0.0.1:{self.redis_port}/13",
                "PARCAL_BOOTSTRAP_TOKEN": self.admin_token,
                "PARCAL_DATA_DIR": str(work / "data"),
                "PARCAL_CONTROLLER_URL": self.controller,
                "PARCAL_LEASE_SECONDS": "5",
                "PARCAL_RECONCILE_INTERVAL_SECONDS": "1",
                "PARCAL_REQUEUE_AFTER_SECONDS": "3",
                "PARCAL_RETRY_BACKOFF_SECONDS": "0.5",
                "PARCAL_RETRY_BACKOFF_MAX_SECONDS": "4",
                "PARCAL_TEST_HOOKS": "1",
                "PARCAL_LOG_LEVEL": "WARNING",
                "PARCAL_LOG_FORMAT": "text",
                "PYTHONPATH": str(ROOT),
                "PYTHONHASHSEED": str(seed),
            }
        )
        (work / "data").mkdir(exist_ok=True)
        self.env = env
        opts = sim_options(env)
        self.fault_opts = sorted(k for k in LINK_FAULTS if k in opts)
        self.fault_seed = "fault-seed" in opts
        self.activation_log = work / "activations.jsonl" if "activation-log" in opts else None
        parcal = str(BIN / "parcal")
        self.redis = Proc(
            "redis",
            [
                "redis-server",
                "--port",
                str(self.redis_port),
                "--bind",
                "127.0.0.1",
                "--save",
                "",
                "--appendonly",
                "no",
                "--daemonize",
                "no",
            ],
            env,
            self.logdir,
        )
        self.sim_base_cmd = [
            parcal,
            "controller-sim",
            "--socket",
            self.sock,
            "--bitrate",
            "1000000",
            "--errors",
            "thesis",
        ]
        if self.activation_log is not None:
            self.sim_base_cmd += ["--activation-log", str(self.activation_log)]
        self.sim = Proc("controller-sim", list(self.sim_base_cmd), env, self.logdir)
        self.api = Proc(
            "api",
            [
                parcal,
                "serve",
                "--no-worker",
                "--port",
                str(self.api_port),
                "--log-level",
                "warning",
            ],
            env,
            self.logdir,
        )
        self.workers = [
            Proc(
                f"worker-{k}",
                [
                    *CELERY_WORKER,
                    *("--concurrency", "1", "--pool", "prefork", "--loglevel", "WARNING"),
                    *("-n", f"chaos-{k}-{uuid.uuid4().hex[:6]}@%h", *CELERY_QUIET),
                ],
                env,
                self.logdir,
            )
            for k in (1, 2)
        ]
        self.sim_restarts: list[float] = []
        self.lock = threading.Lock()  # process changes (chaos thread vs. drain)

    # ------------------------------------------------------------------ lifecycle
    def admin_engine(self) -> Any:
        from sqlalchemy import create_engine

        return create_engine(PG_ADMIN_URL, isolation_level="AUTOCOMMIT")

    def start(self) -> None:
        """Everything in parallel where it can be (each CLI start costs seconds of imports)."""
        from sqlalchemy import text

        t_begin = time.monotonic()
        eng = self.admin_engine()
        with eng.connect() as c:
            c.execute(text(f'CREATE DATABASE "{self.db_name}"'))
        eng.dispose()
        self.redis.start()
        self._start_sim_proc()
        t0 = time.monotonic()
        self.api.start()  # `parcal serve` runs the migrations before it serves
        wait_for(self.redis_up, 30, "redis-server")
        wait_for(self._sim_ready, 90, "the controller simulator")
        t_sim = time.monotonic() - t0
        wait_for(self._api_ready, 120, "the API")
        for w in self.workers:  # after the migrations; jobs sent before they are up wait
            w.start()
        print(
            f"chaos: database created in {t0 - t_begin:.1f} s, simulator ready "
            f"+{t_sim:.1f} s, API ready (migrated) +{time.monotonic() - t0:.1f} s",
            flush=True,
        )

    def _api_ready(self) -> bool:
        import httpx

        if not self.api.alive():
            raise RuntimeError("the API exited:\n" + self.api.tail())
        return httpx.get(f"{self.base}/health/ready", timeout=2).status_code == 200

    def redis_up(self) -> bool:
        import redis

        r = redis.Redis(host="127.0.0.1", port=self.redis_port, socket_timeout=0.5)
        try:
            return bool(r.ping())
        except Exception:
            return False
        finally:
            r.close()

    def start_redis(self) -> None:
        self.redis.start()
        wait_for(self.redis_up, 20, "redis-server")

    def _start_sim_proc(self, extra: list[str] | None = None) -> None:
        self.sim.cmd = [*self.sim_base_cmd, *(extra or [])]
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.sock)
        self.sim.start()
        self.sim_restarts.append(time.time())

    def _sim_ready(self) -> bool:
        if not self.sim.alive():
            raise RuntimeError("the controller simulator exited:\n" + self.sim.tail())
        return "ready on" in self.sim.tail(4000).split("=== start")[-1]

    def start_sim(self, extra: list[str] | None = None) -> None:
        self._start_sim_proc(extra)
        wait_for(self._sim_ready, 60, "the controller simulator")

    def worker_alive(self, w: Proc) -> bool:
        return w.alive()

    def ensure_all_up(self) -> None:
        """After the chaos phase: every process running (and the simulator not frozen)."""
        with self.lock:
            if not self.redis_up():
                if self.redis.alive():
                    self.redis.kill()
                self.start_redis()
            self.sim.signal_group(signal.SIGCONT)
            if not self.sim.alive() or self.sim.cmd != self.sim_base_cmd:
                self.sim.kill()
                self.start_sim()
            for w in self.workers:
                if not w.alive():
                    w.kill()
                    w.start()
            if not self.api.alive():
                raise RuntimeError("the API died:\n" + self.api.tail())

    def stop(self, keep_db: bool = False) -> None:
        from sqlalchemy import text

        for p in [*self.workers, self.api, self.sim, self.redis]:
            p.stop()
        if not keep_db:
            eng = self.admin_engine()
            with eng.connect() as c:
                c.execute(text(f'DROP DATABASE IF EXISTS "{self.db_name}" WITH (FORCE)'))
            eng.dispose()
        with contextlib.suppress(OSError):
            shutil.rmtree(Path(self.sock).parent)

    # ------------------------------------------------------------------ controller
    def controller_active(self) -> dict[str, Any] | None:
        """The controller's active model, as ``parcal powercube active --bus hub://...`` and
        the service's own verification read it (``Gateway.query_active`` over the hub)."""
        from devices.powercube.gateway import Gateway
        from devices.powercube.transport import open_bus

        last = ""
        for _ in range(5):
            try:
                bus = open_bus(self.controller)
                try:
                    gw = Gateway(bus, None)
                    try:
                        info = gw.query_active()
                    finally:
                        gw.close()
                finally:
                    bus.shutdown()
                return {"hash": info.hash, "version": info.version, "transfer_id": info.transfer_id}
            except Exception as exc:
                last = f"{type(exc).__name__}: {exc}"
                time.sleep(1.0)
        print(f"chaos: cannot read the controller's active model: {last}", flush=True)
        return None


# =========================================================================== workload


class Recorder:
    """Every response by status, and the audited writes, thread-safe."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.responses: list[ResponseRec] = []
        self.writes: list[WriteRec] = []
        self.manual_version_ids: set[int] = set()
        self.job_kinds: dict[int, str] = {}
        self.ops: Counter[str] = Counter()
        self.notes: list[str] = []

    def response(self, rec: ResponseRec) -> None:
        with self.lock:
            self.responses.append(rec)

    def write(self, rec: WriteRec) -> None:
        with self.lock:
            self.writes.append(rec)

    def op(self, name: str) -> None:
        with self.lock:
            self.ops[name] += 1

    def note(self, text: str) -> None:
        with self.lock:
            self.notes.append(f"{_clock(time.time())} {text}")


class Api:
    """httpx with retries (same Idempotency-Key and X-Request-ID), recording every answer."""

    def __init__(self, base: str, rec: Recorder) -> None:
        import httpx

        self.c = httpx.Client(base_url=base, timeout=httpx.Timeout(30.0, connect=5.0))
        self.rec = rec

    def close(self) -> None:
        self.c.close()

    def call(
        self,
        method: str,
        path: str,
        route: str,
        token: str,
        *,
        json_body: Any = None,
        idem: bool = False,
        retry: bool | None = None,
        tries: int = 6,
        params: dict[str, Any] | None = None,
    ) -> Any:
        """The final response (or None when no attempt got an answer)."""
        import httpx

        rid = uuid.uuid4().hex[:20]
        headers = {"Authorization": f"Bearer {token}", "X-Request-ID": rid}
        if idem:
            headers["Idempotency-Key"] = f"chaos-{rid}"
        if retry is None:
            retry = method in ("GET", "PUT") or idem
        label = f"{method} {route}"
        r: httpx.Response | None = None
        for k in range(tries):
            t_send = time.monotonic()
            try:
                r = self.c.request(method, path, json=json_body, headers=headers, params=params)
            except httpx.HTTPError as exc:
                took = time.monotonic() - t_send
                self.rec.response(
                    ResponseRec(
                        time.time(), label, 0, False, rid, f"{type(exc).__name__}: {exc}", took
                    )
                )
                r = None
            else:
                err = ""
                if r.status_code >= 500:
                    err = r.text[:300].replace("\n", " ")
                took = time.monotonic() - t_send
                self.rec.response(
                    ResponseRec(
                        time.time(),
                        label,
                        r.status_code,
                        "retry-after" in r.headers,
                        rid,
                        err,
                        took,
                    )
                )
                if r.status_code < 500:
                    return r
            if not retry:
                return r
            time.sleep(min(4.0, 0.3 * 2**k))
        return r


@dataclass
class Shared:
    """What the workload threads know about the world."""

    configs: list[int] = field(default_factory=list)
    sessions: dict[int, list[int]] = field(default_factory=dict)
    versions: dict[int, list[tuple[int, int]]] = field(default_factory=dict)  # cid -> (num, vid)
    jobs: list[int] = field(default_factory=list)
    workflows: list[int] = field(default_factory=list)
    deployments: list[int] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)
    gateway: threading.Lock = field(default_factory=threading.Lock)  # one gateway user at once


class Workload:
    def __init__(
        self,
        stack: Stack,
        rec: Recorder,
        seed: int,
        stop: threading.Event,
        *,
        workflows: int,
    ) -> None:
        self.stack, self.rec, self.seed, self.stop = stack, rec, seed, stop
        self.shared = Shared()
        self.tokens: dict[str, str] = {"admin": stack.admin_token}
        self.max_workflows = workflows
        self.session_docs: list[dict[str, Any]] = []
        self.robot_doc: dict[str, Any] = {}
        self.assembly: dict[str, Any] = {}
        self.robot_ids: list[int] = []
        self.deploys_done = 0
        self.workflow_waiting = False
        self.workflows_from = float("inf")  # monotonic time from which workflows may start
        self.workflows_late = float("inf")  # ... even if no deployment has ended yet

    # ------------------------------------------------------------------ setup
    def prepare(self) -> None:
        """The documents (simulated sessions of the thesis robot); no server needed."""
        from calibration.simulation import make_true_robot, simulate_session, thesis_true_errors
        from kinematics.examples import thesis_robot, thesis_robot_document
        from kinematics.modules import thesis_assembly

        nominal = thesis_robot()
        true = make_true_robot(nominal, thesis_true_errors())
        for s in range(4):
            doc = simulate_session(true, 40, seed=100 + s).to_dict(nominal)
            doc["robot"] = nominal.name
            self.session_docs.append(doc)
        self.robot_doc = thesis_robot_document()
        self.assembly = thesis_assembly()

    def setup(self) -> None:
        if not self.session_docs:
            self.prepare()
        api = Api(self.stack.base, self.rec)
        try:
            for role in ("operator", "deployer"):
                r = api.call(
                    "POST",
                    "/tokens",
                    "/tokens",
                    self.tokens["admin"],
                    json_body={"name": f"chaos-{role}", "role": role},
                )
                assert r is not None and r.status_code == 201, r and r.text
                self.tokens[role] = r.json()["token"]
            for name in ("chaos-cell-a", "chaos-cell-b", "chaos-cell-wf"):
                r = api.call(
                    "POST",
                    "/robots",
                    "/robots",
                    self.tokens["operator"],
                    json_body={"name": f"{name}-{uuid.uuid4().hex[:6]}", "robot": self.robot_doc},
                    retry=False,
                )
                assert r is not None and r.status_code == 201, r and r.text
                self.robot_ids.append(int(r.json()["id"]))
                if name != "chaos-cell-wf":
                    cid = int(r.json()["configuration"]["id"])
                    self.shared.configs.append(cid)
                    self.shared.sessions[cid] = []
                    self.shared.versions[cid] = []
                    self._upload_session(api, cid, self.session_docs[0])
        finally:
            api.close()

    def _upload_session(self, api: Api, cid: int, doc: dict[str, Any]) -> None:
        r = api.call(
            "POST",
            f"/configurations/{cid}/sessions",
            "/configurations/{cid}/sessions",
            self.tokens["operator"],
            json_body=doc,
            idem=True,
        )
        if r is not None and r.status_code == 201:
            with self.shared.lock:
                self.shared.sessions[cid].append(int(r.json()["id"]))

    # ------------------------------------------------------------------ operations
    def _pick_version(self, rng: random.Random, cid: int) -> tuple[int, int] | None:
        with self.shared.lock:
            vs = list(self.shared.versions[cid])
        return rng.choice(vs) if vs else None

    def op_read_version(self, api: Api, rng: random.Random, cid: int) -> None:
        v = self._pick_version(rng, cid)
        if v is None:
            api.call(
                "GET", f"/configurations/{cid}", "/configurations/{cid}", self.tokens["operator"]
            )
            return
        api.call("GET", f"/versions/{v[1]}", "/versions/{id}", self.tokens["operator"])

    def op_refresh_versions(self, api: Api, rng: random.Random, cid: int) -> None:
        route, operator = "/configurations/{cid}/versions", self.tokens["operator"]
        r = api.call("GET", route.format(cid=cid), route, operator, params={"limit": 200})
        if r is not None and r.status_code == 200:
            items = r.json()["items"]
            with self.shared.lock:
                self.shared.versions[cid] = [(int(v["number"]), int(v["id"])) for v in items]

    def op_upload_session(self, api: Api, rng: random.Random, cid: int) -> None:
        self._upload_session(api, cid, rng.choice(self.session_docs))

    def op_job(self, api: Api, rng: random.Random, cid: int) -> None:
        with self.shared.lock:
            sids = list(self.shared.sessions[cid])
        if not sids:
            return
        kind = rng.choices(["fast", "slow", "bad", "cancel"], [5, 3, 1, 1])[0]
        options: dict[str, Any] = {}
        if kind in ("slow", "cancel"):
            options = {"test_hooks": {"sleep_per_iteration_s": rng.choice([0.2, 0.4])}}
        elif kind == "bad":
            options = {"no_such_option": 1}
        body = {
            "configuration_id": cid,
            "session_ids": [rng.choice(sids)],
            "method": "linear-distance",
            "options": options,
        }
        r = api.call("POST", "/jobs", "/jobs", self.tokens["operator"], json_body=body, idem=True)
        if r is None or r.status_code != 202:
            return
        job_id = int(r.json()["id"])
        with self.shared.lock:
            self.shared.jobs.append(job_id)
        with self.rec.lock:
            self.rec.job_kinds[job_id] = kind
        if kind == "cancel":
            time.sleep(rng.uniform(0.0, 1.5))
            api.call(
                "POST",
                f"/jobs/{job_id}/cancel",
                "/jobs/{id}/cancel",
                self.tokens["operator"],
                retry=True,  # cancelling twice is harmless
            )

    def op_alias(self, api: Api, rng: random.Random, cid: int) -> None:
        name = rng.choice(["candidate", "approved"])
        if rng.random() < 0.2:
            r = api.call(
                "POST",
                f"/configurations/{cid}/aliases/{name}/rollback",
                "/configurations/{cid}/aliases/{name}/rollback",
                self.tokens["operator"],
                retry=False,  # not idempotent
            )
        else:
            v = self._pick_version(rng, cid)
            if v is None:
                return
            r = api.call(
                "PUT",
                f"/configurations/{cid}/aliases/{name}",
                "/configurations/{cid}/aliases/{name}",
                self.tokens["operator"],
                json_body={"version": f"v{v[0]}", "reason": "chaos"},
            )
        if r is not None and r.status_code in (200, 201):
            self.rec.write(
                WriteRec(
                    time.time(),
                    "alias.move",
                    f"configurations/{cid}/aliases/{name}",
                    r.headers.get("x-request-id", ""),
                )
            )

    def op_tag(self, api: Api, rng: random.Random, cid: int) -> None:
        v = self._pick_version(rng, cid)
        if v is None:
            return
        tag = f"chaos-{uuid.uuid4().hex[:8]}"
        r = api.call(
            "PUT",
            f"/versions/{v[1]}/tags/{tag}",
            "/versions/{id}/tags/{tag}",
            self.tokens["operator"],
        )
        if r is not None and r.status_code in (200, 201):
            self.rec.write(
                WriteRec(time.time(), "tag.add", f"versions/{v[1]}", r.headers["x-request-id"])
            )

    def op_manual_version(self, api: Api, rng: random.Random, cid: int) -> None:
        route, operator = "/configurations/{cid}/versions", self.tokens["operator"]
        body = {"robot": self.robot_doc, "note": "chaos manual upload"}
        r = api.call("POST", route.format(cid=cid), route, operator, json_body=body, idem=True)
        if r is not None and r.status_code in (200, 201):
            with self.rec.lock:
                self.rec.manual_version_ids.add(int(r.json()["id"]))

    def _accepted(
        self, api: Api, route: str, path: str, body: dict[str, Any], started: list[int]
    ) -> Any:
        """POST ``body`` to ``path`` as the deployer (idempotently); on 202 the answer, its
        id appended to ``started``; otherwise None."""
        r = api.call("POST", path, route, self.tokens["deployer"], json_body=body, idem=True)
        if r is None or r.status_code != 202:
            return None
        with self.shared.lock:
            started.append(int(r.json()["id"]))
        return r

    def op_deploy(self, api: Api, rng: random.Random, cid: int) -> None:
        v = self._pick_version(rng, cid)
        if v is None or self.workflow_waiting or not self.shared.gateway.acquire(blocking=False):
            return
        try:
            route = "/configurations/{cid}/deployments"
            body = {"version": f"v{v[0]}"}
            r = self._accepted(api, route, route.format(cid=cid), body, self.shared.deployments)
            if r is None:
                return
            dep = int(r.json()["id"])
            self.rec.write(
                WriteRec(
                    time.time(),
                    "deployment.create",
                    f"versions/{v[1]}",
                    r.headers.get("x-request-id", ""),
                    dep,
                )
            )
            t_end = time.monotonic() + 150
            while time.monotonic() < t_end:
                time.sleep(0.5)
                g = api.call(
                    "GET", f"/deployments/{dep}", "/deployments/{id}", self.tokens["deployer"]
                )
                if (
                    g is not None
                    and g.status_code == 200
                    and g.json()["status"] in DEPLOYMENT_TERMINAL
                ):
                    with self.shared.lock:
                        self.deploys_done += 1
                    return
        finally:
            self.shared.gateway.release()

    def op_workflow(self, api: Api, rng: random.Random, cid: int) -> None:
        with self.shared.lock:
            if (
                len(self.shared.workflows) >= self.max_workflows
                or self.workflow_waiting
                or time.monotonic() < self.workflows_from
                or (self.deploys_done < 1 and time.monotonic() < self.workflows_late)
            ):
                return  # deployments first: a workflow holds the controller for a minute
            self.workflow_waiting = True  # deployments step aside until it got the controller
        try:
            got = self.shared.gateway.acquire(timeout=150)
        finally:
            with self.shared.lock:
                self.workflow_waiting = False
        if not got:
            return
        try:
            body = {
                "robot_id": self.robot_ids[2],
                "assembly": self.assembly,
                "label": "chaos rebuild",
                "controller": self.stack.controller,
                "tracker": "simulated:thesis",
                "plan": {
                    "calibration_poses": 16,
                    "end_effector_poses": 8,
                    "validation_poses": 6,
                    "seed": rng.randrange(1000),
                },
                "approval": "auto",
            }
            route = "/workflows/reconfigure"
            r = self._accepted(api, route, route, body, self.shared.workflows)
            if r is None:
                return
            wid = int(r.json()["id"])
            resumes = 0
            t_end = time.monotonic() + 200
            while time.monotonic() < t_end:
                time.sleep(1.0)
                g = api.call("GET", f"/workflows/{wid}", "/workflows/{id}", self.tokens["deployer"])
                if g is None or g.status_code != 200:
                    continue
                st = g.json()["status"]
                if st == "succeeded":
                    return
                if st == "failed":
                    if resumes >= 4 or self.stop.is_set():
                        return
                    resumes += 1
                    time.sleep(5.0 * resumes)  # as an operator would: the outage may last
                    self.rec.note(f"workflow {wid} failed ({g.json().get('error')}); resume")
                    api.call(
                        "POST",
                        f"/workflows/{wid}/resume",
                        "/workflows/{id}/resume",
                        self.tokens["deployer"],
                        retry=False,
                    )
        finally:
            self.shared.gateway.release()

    OPS: ClassVar[dict[str, int]] = {
        "read_version": 30,
        "refresh_versions": 6,
        "upload_session": 3,
        "job": 12,
        "alias": 6,
        "tag": 3,
        "manual_version": 1,
        "deploy": 4,
        "workflow": 1,
    }

    def _inflight_jobs(self, api: Api) -> int:
        r = api.call(
            "GET",
            "/jobs",
            "/jobs",
            self.tokens["operator"],
            params={"status": "queued", "limit": 50},
        )
        if r is None or r.status_code != 200:
            return 0
        return len(r.json().get("items", []))

    def run_thread(self, k: int) -> None:
        rng = random.Random(f"{self.seed}-workload-{k}")
        api = Api(self.stack.base, self.rec)
        names = list(self.OPS)
        weights = [self.OPS[n] for n in names]
        n = 0
        try:
            while not self.stop.is_set():
                name = rng.choices(names, weights)[0]
                cid = rng.choice(self.shared.configs)
                if name == "job" and n % 5 == 0 and self._inflight_jobs(api) >= 8:
                    name = "read_version"  # keep the queue short: the drain is bounded
                n += 1
                self.rec.op(name)
                try:
                    getattr(self, f"op_{name}")(api, rng, cid)
                except Exception as exc:  # a bug of the workload, not of the service
                    self.rec.note(f"workload op {name} raised {type(exc).__name__}: {exc}")
                time.sleep(rng.uniform(0.02, 0.25))
        finally:
            api.close()


# =========================================================================== chaos


class Chaos:
    def __init__(
        self,
        stack: Stack,
        seed: int,
        stop: threading.Event,
        gap: tuple[float, float],
        quick: bool = False,
    ) -> None:
        self.stack, self.stop, self.gap = stack, stop, gap
        self.rng = random.Random(f"{seed}-chaos")
        self.faults: list[Fault] = []
        self.kinds = {"worker_kill": 2, "redis_restart": 1, "pg_terminate": 2}
        if stack.fault_opts:
            self.kinds["can_degrade"] = 2  # on, off
            self.kinds["can_freeze"] = 1
        else:
            self.kinds["can_freeze"] = 1
            self.kinds["can_restart"] = 1
        if quick:  # a smoke run: each kind once or twice
            self.kinds = dict.fromkeys(self.kinds, 1)
        self._pg: Any = None

    def _deck(self) -> list[str]:
        """Every kind (``weight`` times) in a seeded random order: each round has all kinds."""
        deck = [k for k, w in self.kinds.items() for _ in range(w)]
        self.rng.shuffle(deck)
        return deck

    def run(self) -> None:
        deck: list[str] = []
        self.stop.wait(self.rng.uniform(*self.gap) / 2)
        while not self.stop.is_set():
            if not deck:
                deck = self._deck()
            kind = deck.pop(0)
            t0 = time.time()
            try:
                with self.stack.lock:
                    detail = getattr(self, kind)()
            except Exception as exc:
                detail = f"injection failed: {type(exc).__name__}: {exc}"
            self.faults.append(Fault(kind, t0, time.time(), detail))
            self.stop.wait(self.rng.uniform(*self.gap))
        if self._pg is not None:
            self._pg.dispose()

    def _outage(
        self, stop: Callable[[], Any], start: Callable[[], Any], lo: float, hi: float
    ) -> float:
        """``stop()``, a random ``lo``..``hi`` seconds, ``start()``: the seconds between."""
        stop()
        d = self.rng.uniform(lo, hi)
        time.sleep(d)
        start()
        return d

    def worker_kill(self) -> str:
        w = self.rng.choice(self.stack.workers)
        if self.rng.random() < 0.3 and w.children():
            kids = w.children()
            for pid in kids:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)
            return f"{w.name}: SIGKILL of the pool child {kids} (main process restarts it)"
        d = self._outage(w.kill, w.start, 0.5, 4.0)
        return f"{w.name}: SIGKILL of the process group, restarted after {d:.1f} s"

    def redis_restart(self) -> str:
        d = self._outage(self.stack.redis.kill, self.stack.start_redis, 1.0, 5.0)
        return f"redis down {d:.1f} s (SIGKILL, no persistence)"

    def pg_terminate(self) -> str:
        from sqlalchemy import text

        if self._pg is None:
            self._pg = self.stack.admin_engine()
        with self._pg.connect() as c:
            n = c.execute(
                text(
                    "SELECT count(pg_terminate_backend(pid)) FROM pg_stat_activity "
                    "WHERE datname = :d AND pid <> pg_backend_pid()"
                ),
                {"d": self.stack.db_name},
            ).scalar()
        time.sleep(1.0)
        return f"{n} connections terminated"

    def can_degrade(self) -> str:
        """Restart the simulator with link faults; the next ``can_degrade`` (or the end of
        the chaos phase) restarts it with a clean link. Each restart resets its model."""
        if self.stack.sim.cmd != self.stack.sim_base_cmd:
            self.stack.sim.kill()
            self.stack.start_sim()
            return "controller restarted with a clean link"
        opts: list[str] = []
        desc = []
        for k in self.stack.fault_opts:
            lo, hi = LINK_FAULTS[k]
            p = round(self.rng.uniform(lo, hi), 3)
            opts += [f"--{k}", str(p)]
            desc.append(f"{k}={p}")
        if self.stack.fault_seed:
            opts += ["--fault-seed", str(self.rng.randrange(2**31))]
        self.stack.sim.kill()
        self.stack.start_sim(opts)
        return f"controller restarted with {' '.join(desc)} (until the next can_degrade)"

    def can_freeze(self) -> str:
        sim = self.stack.sim
        stop, cont = signal.SIGSTOP, signal.SIGCONT
        d = self._outage(lambda: sim.signal_group(stop), lambda: sim.signal_group(cont), 2.0, 6.0)
        return f"controller frozen (SIGSTOP) {d:.1f} s"

    def can_restart(self) -> str:
        d = self._outage(self.stack.sim.kill, self.stack.start_sim, 1.0, 5.0)
        return f"controller killed, restarted after {d:.1f} s"


# =========================================================================== drain + read


def _epoch(x: dt.datetime | None) -> float | None:
    if x is None:
        return None
    if x.tzinfo is None:
        x = x.replace(tzinfo=dt.UTC)
    return x.timestamp()


def _job_error(error_json: str | None) -> str:
    if not error_json:
        return ""
    try:
        e = json.loads(error_json)
    except ValueError:
        return error_json[:200]
    return f"{e.get('title', '')}: {e.get('detail', '')}"[:300]


@contextlib.contextmanager
def read_only_session(url: str) -> Iterator[Any]:
    from sqlalchemy import create_engine
    from sqlalchemy.orm import Session

    eng = create_engine(url, connect_args={"options": "-c default_transaction_read_only=on"})
    try:
        with Session(eng) as s:
            yield s
    finally:
        eng.dispose()


def read_database(url: str) -> Observed:
    from sqlalchemy import select

    from service.audit.models import AuditEvent
    from service.deployments.models import Deployment
    from service.jobs.models import Job
    from service.versions.models import ModelVersion
    from service.workflows.models import Workflow

    o = Observed()
    with read_only_session(url) as s:
        o.jobs = [
            JobRec(
                j.id, j.status, j.configuration_id, j.result_version_id, _job_error(j.error_json)
            )
            for j in s.scalars(select(Job).order_by(Job.id))
        ]
        o.versions = [
            VersionRec(v.id, v.configuration_id, v.number, v.job_id)
            for v in s.scalars(select(ModelVersion).order_by(ModelVersion.id))
        ]
        o.deployments = [
            DeploymentRec(
                d.id,
                d.status,
                d.model_hash,
                d.active_hash,
                _epoch(d.started_at),
                _epoch(d.finished_at),
                d.detail or "",
                d.tries or 0,
            )
            for d in s.scalars(select(Deployment).order_by(Deployment.id))
        ]
        o.audit_db = [
            AuditRec(a.id, a.action, a.resource, a.request_id, json.loads(a.details_json or "{}"))
            for a in s.scalars(select(AuditEvent).order_by(AuditEvent.id))
        ]
        for w in s.scalars(select(Workflow).order_by(Workflow.id)):
            o.workflows[w.id] = w.status
            if w.error:
                o.workflow_errors[w.id] = w.error[:300]
    return o


def read_activations(path: Path | None) -> list[ActivationRec] | None:
    if path is None:
        return None
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        if line.strip():
            a = json.loads(line)
            out.append(ActivationRec(int(a["transfer_id"]), a["hash"], a.get("version", "")))
    return out


def read_api_list(api: Api, token: str, path: str) -> dict[int, str]:
    """id -> status of every item of a paged list route."""
    out: dict[int, str] = {}
    after = 0
    while True:
        r = api.call("GET", path, path, token, params={"after": after, "limit": 200})
        if r is None or r.status_code != 200:
            raise RuntimeError(f"GET {path}: {r and r.status_code}")
        items = r.json()["items"]
        for it in items:
            out[int(it["id"])] = str(it["status"])
        if not items or not r.json().get("next"):
            return out
        after = items[-1]["id"]


def read_audit_api(api: Api, token: str) -> list[AuditRec]:
    out: list[AuditRec] = []
    after = 0
    while True:
        r = api.call("GET", "/audit", "/audit", token, params={"after": after, "limit": 200})
        if r is None or r.status_code != 200:
            raise RuntimeError(f"GET /audit: {r and r.status_code}")
        items = r.json()["items"]
        for a in items:
            out.append(
                AuditRec(
                    a["id"], a["action"], a["resource"], a.get("request_id"), a.get("details") or {}
                )
            )
        if not items or not r.json().get("next"):
            return out
        after = items[-1]["id"]


def drain(stack: Stack, timeout: float, rec: Recorder) -> tuple[bool, float]:
    """Wait until no job, deployment or workflow is unfinished (bounded); (done, seconds)."""
    t0 = time.monotonic()
    next_note = t0 + 10.0
    last = ""
    while time.monotonic() - t0 < timeout:
        try:
            o = read_database(stack.db_url)
        except Exception as exc:
            last = f"database: {exc}"
            time.sleep(1.0)
            continue
        open_jobs = [j.id for j in o.jobs if j.status not in JOB_TERMINAL]
        open_deps = [d.id for d in o.deployments if d.status not in DEPLOYMENT_TERMINAL]
        open_wfs = [
            w
            for w, st in o.workflows.items()
            if st not in (*WORKFLOW_TERMINAL, "awaiting-approval")
        ]
        last = f"jobs {open_jobs[:10]}, deployments {open_deps}, workflows {open_wfs}"
        if not (open_jobs or open_deps or open_wfs):
            return True, time.monotonic() - t0
        if time.monotonic() >= next_note:  # what the drain waits for, every 20 s
            rec.note(f"drain +{time.monotonic() - t0:.0f} s: open {last}")
            next_note += 20.0
        stack.ensure_all_up()
        time.sleep(1.0)
    rec.note(f"drain timed out after {timeout:.0f} s; still open: {last}")
    return False, time.monotonic() - t0


# =========================================================================== main


#: The cheap read whose latency the run reports (issue 11: p99 <= 100 ms while both
#: workers calibrate).
READ_ROUTE = "GET /versions/{id}"


def read_latency(o: Observed) -> dict[str, Any]:
    """p50 / p99 / max (ms) of the successful cheap reads: all, and outside every fault window
    (a fault plus 5 s after it: a PostgreSQL or Redis outage stalls a read by design)."""
    import numpy as np

    windows = [(f.t0, f.t1 + 5.0) for f in o.faults]
    reads = [r for r in o.responses if r.route == READ_ROUTE and r.status == 200]
    calm = [r for r in reads if not any(a <= r.t <= b for a, b in windows)]

    def pct(rs: list[ResponseRec]) -> dict[str, Any]:
        if not rs:
            return {"n": 0}
        ms = np.array([r.seconds for r in rs]) * 1e3
        q50, q99 = np.percentile(ms, [50, 99])
        return {
            "n": len(rs),
            "p50": round(float(q50), 1),
            "p99": round(float(q99), 1),
            "max": round(float(ms.max()), 1),
        }

    return {"all": pct(reads), "outside_faults": pct(calm)}


def summarize(
    o: Observed, results: list[InvariantResult], rec: Recorder, extra: dict[str, Any]
) -> dict[str, Any]:
    by_status = Counter(str(r.status) for r in o.responses)
    by_route: dict[str, Counter[str]] = {}
    for r in o.responses:
        by_route.setdefault(r.route, Counter())[str(r.status)] += 1
    return {
        **extra,
        "read_latency_ms": read_latency(o),
        "requests_by_status": dict(sorted(by_status.items())),
        "requests_by_route": {k: dict(sorted(v.items())) for k, v in sorted(by_route.items())},
        "operations": dict(sorted(rec.ops.items())),
        "jobs_by_state": dict(sorted(Counter(j.status for j in o.jobs).items())),
        "jobs_by_kind_and_state": dict(
            sorted(
                Counter(f"{rec.job_kinds.get(j.id, 'workflow')}:{j.status}" for j in o.jobs).items()
            )
        ),
        "unexpected_job_failures": [
            f"job {j.id} ({rec.job_kinds.get(j.id, 'workflow')}): {j.error}"
            for j in o.jobs
            if j.status == "failed" and rec.job_kinds.get(j.id) != "bad"
        ],
        "deployments_not_deployed": [
            f"deployment {d.id}: {d.status} after {d.tries} claims: {d.detail}"
            for d in o.deployments
            if d.status != "deployed"
        ],
        "versions": len(o.versions),
        "manual_versions": len(o.manual_version_ids),
        "deployments_by_state": dict(sorted(Counter(d.status for d in o.deployments).items())),
        "workflows_by_state": dict(sorted(Counter(o.workflows.values()).items())),
        "workflow_errors": {str(k): v for k, v in o.workflow_errors.items()},
        "faults_by_kind": dict(sorted(Counter(f.kind for f in o.faults).items())),
        "faults": [asdict(f) | {"t0": _clock(f.t0), "t1": _clock(f.t1)} for f in o.faults],
        "audited_writes": len(o.writes),
        "audit_records": len(o.audit_db),
        "controller": {
            "activations": None if o.activations is None else len(o.activations),
            "active_hash": o.controller_hash,
            "boot_hash": o.controller_boot_hash,
            "restarts": len(o.controller_restarts) - 1,
        },
        "invariants": [asdict(r) for r in results],
        "notes": rec.notes,
    }


def print_summary(s: dict[str, Any]) -> None:
    def line(title: str, d: dict[str, Any]) -> None:
        print(f"{title:<22} " + ", ".join(f"{k} {v}" for k, v in d.items()))

    print()
    print(
        f"chaos run: seed {s['seed']}, {s['chaos_s']:.0f} s of chaos, drain {s['drain_s']:.1f} s"
        f" ({'complete' if s['drained'] else 'TIMED OUT'}), total {s['total_s']:.0f} s"
    )
    line("requests by status", s["requests_by_status"])
    lat = s["read_latency_ms"]
    line(
        f"{READ_ROUTE} ms", {k: "; ".join(f"{a} {b}" for a, b in v.items()) for k, v in lat.items()}
    )
    line("operations", s["operations"])
    line("jobs by state", s["jobs_by_state"])
    line("jobs by kind:state", s["jobs_by_kind_and_state"])
    for j in s["unexpected_job_failures"][:10]:
        print(f"  unexpected failure: {j}")
    print(f"{'versions':<22} {s['versions']} ({s['manual_versions']} manual uploads)")
    line("deployments by state", s["deployments_by_state"])
    for d in s["deployments_not_deployed"][:10]:
        print(f"  {d}")
    line("workflows by state", s["workflows_by_state"])
    for k, v in s["workflow_errors"].items():
        print(f"  workflow {k}: {v}")
    line("faults by kind", s["faults_by_kind"])
    print(
        f"{'audit':<22} {s['audited_writes']} audited writes by the workload, "
        f"{s['audit_records']} audit records"
    )
    c = s["controller"]
    print(
        f"{'controller':<22} active {str(c['active_hash'])[:16]}, boot "
        f"{str(c['boot_hash'])[:16]}, {c['restarts']} restarts, "
        f"{c['activations']} activations logged"
    )
    for route, d in s["requests_by_route"].items():
        if any(k.startswith("5") or k == "0" for k in d):
            print(f"  5xx/no answer on {route}: {d}")
    for n in s["notes"]:
        print(f"  note: {n}")
    print("invariants:")
    for r in s["invariants"]:
        print(f"  [{'ok' if r['ok'] else 'FAIL'}] {r['name']} ({r['checked']} checked)")
        for v in r["violations"][:15]:
            print(f"         - {v}")
        if len(r["violations"]) > 15:
            print(f"         ... {len(r['violations']) - 15} more")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.chaos", description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument(
        "--duration", type=float, default=None, help="seconds of chaos (180; quick: 25)"
    )
    ap.add_argument("--drain", type=float, default=None, help="drain bound, s (130)")
    ap.add_argument("--quick", action="store_true", help="~40 s smoke run")
    ap.add_argument("--threads", type=int, default=3, help="workload threads")
    ap.add_argument(
        "--budget",
        type=float,
        default=300.0,
        help="total seconds (soft): a slow setup shortens the chaos phase; 0: no budget",
    )
    ap.add_argument("--json", type=Path, default=None, help="write the summary here")
    ap.add_argument("--keep", action="store_true", help="keep the logs and the database")
    a = ap.parse_args(argv)
    duration = a.duration if a.duration is not None else (25.0 if a.quick else 180.0)
    drain_s = a.drain if a.drain is not None else (40.0 if a.quick else 130.0)
    gap = (2.0, 5.0) if a.quick else (3.0, 9.0)
    workflows = 1 if a.quick else 2

    t_start = time.monotonic()
    work = Path(tempfile.mkdtemp(prefix="parcal-chaos-"))
    stack = Stack(work, a.seed)
    rec = Recorder()
    print(
        f"chaos: work dir {work}, database {stack.db_name}, redis port {stack.redis_port}, "
        f"controller {stack.controller}, CAN fault options: "
        f"{stack.fault_opts or 'none (freeze / restart the simulator)'}, activation log "
        f"{'yes' if stack.activation_log else 'no'}",
        flush=True,
    )
    o = Observed()
    rc = 2
    try:
        wl = Workload(stack, rec, a.seed, threading.Event(), workflows=workflows)
        prep = threading.Thread(target=wl.prepare, daemon=True)
        prep.start()  # while the processes start
        stack.start()
        boot = stack.controller_active()
        o.controller_boot_hash = boot["hash"] if boot else None
        prep.join()
        wl.setup()
        setup_s = time.monotonic() - t_start
        if a.budget > 0 and a.duration is None:  # keep `make chaos` within its budget
            fit = a.budget - setup_s - DRAIN_RESERVE_S
            floor = 20.0 if a.quick else 60.0
            if fit < duration:
                duration = max(floor, fit)
                rec.note(
                    f"setup took {setup_s:.0f} s: chaos shortened to {duration:.0f} s "
                    f"(budget {a.budget:.0f} s)"
                )
        print(f"chaos: stack up in {setup_s:.1f} s; {duration:.0f} s of chaos", flush=True)
        stop_chaos = threading.Event()
        chaos = Chaos(stack, a.seed, stop_chaos, gap, a.quick)
        threads = [
            threading.Thread(target=wl.run_thread, args=(k,), daemon=True) for k in range(a.threads)
        ]
        ct = threading.Thread(target=chaos.run, daemon=True)
        for th in [*threads, ct]:
            th.start()
        t_chaos = time.monotonic()
        wl.workflows_from = t_chaos + 0.2 * duration
        wl.workflows_late = t_chaos + 0.6 * duration
        while time.monotonic() - t_chaos < duration:
            time.sleep(1.0)
        stop_chaos.set()
        ct.join(60)
        chaos_s = time.monotonic() - t_chaos
        wl.stop.set()
        stack.ensure_all_up()
        for th in threads:
            th.join(10)
        print(f"chaos: {len(chaos.faults)} faults injected; draining", flush=True)
        if a.budget > 0 and a.drain is None:  # the drain too stays within the budget
            drain_s = min(drain_s, max(40.0, a.budget - (time.monotonic() - t_start) - TEARDOWN_S))
        drained, drain_took = drain(stack, drain_s, rec)
        time.sleep(1.0)  # a late writer (a fenced-off orphan) would show now
        db = read_database(stack.db_url)
        active = stack.controller_active()
        api = Api(stack.base, Recorder())  # the checker's own requests are not counted
        try:
            audit_api = read_audit_api(api, stack.admin_token)
            api_jobs = read_api_list(api, stack.admin_token, "/jobs")
            api_deps = read_api_list(api, stack.admin_token, "/deployments")
        finally:
            api.close()
        o = db
        o.audit_api = audit_api
        o.api_jobs, o.api_deployments = api_jobs, api_deps
        o.responses, o.writes = rec.responses, rec.writes
        o.manual_version_ids = rec.manual_version_ids
        o.faults = chaos.faults
        o.controller_hash = active["hash"] if active else None
        o.controller_boot_hash = boot["hash"] if boot else None
        o.controller_restarts = stack.sim_restarts
        o.activations = read_activations(stack.activation_log)
        results = check_invariants(o)
        summary = summarize(
            o,
            results,
            rec,
            {
                "seed": a.seed,
                "quick": a.quick,
                "chaos_s": chaos_s,
                "drain_s": drain_took,
                "drained": drained,
                "total_s": time.monotonic() - t_start,
                "date": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
                "cpus": os.cpu_count(),
                "commit": _git_revision(),
            },
        )
        print_summary(summary)
        if a.json:
            a.json.write_text(json.dumps(summary, indent=1))
        rc = 0 if all(r.ok for r in results) and drained else 1
    finally:
        stack.stop(keep_db=a.keep)
        if a.keep or rc != 0:
            print(
                f"chaos: logs kept in {stack.logdir}"
                + (f", database {stack.db_name} kept" if a.keep else "")
            )
        else:
            shutil.rmtree(work, ignore_errors=True)
    return rc


if __name__ == "__main__":
    sys.exit(main())
