"""Deployments and collections through the PowerCube gateway (the domain logic).

Workers run :func:`run_deployment` and :func:`run_collection`: the Celery tasks in
:mod:`workers.deploy_tasks` or the embedded worker process, never the API process.

* :func:`create_deployment` records a request to put a version on a controller:
  the one place a deployment is created (deployer role, controller check, the
  ``deployment.create`` audit row, the version label and the transfer id). The
  deployment id is the transfer id, so a re-delivered task re-pushes
  idempotently on the controller.
* :func:`run_deployment` claims the record with one atomic UPDATE
  (``pending``, or ``pushing`` with an expired lease -> ``pushing``), pushes
  the model with :meth:`devices.powercube.gateway.Gateway.push_model` outside
  any transaction and writes the outcome fenced by the lease owner:
  ``deployed`` (ACK verified: the controller's active hash equals the model
  hash), ``rejected`` (final NACK: its reason and detail, and the controller's
  active hash, which is still the previous model's) or ``failed``. After a
  verified push the controller's tool pose is compared with the pose the
  pushed model predicts at the controller's own joint readings
  (:func:`kinematics.fk.forward_sensor`, eqs. 4.22-4.25). A verified
  deployment moves the configuration's ``deployed`` alias (audited).
* :func:`create_collection` / :func:`run_collection`: drive the robot through
  a pose plan (explicit actuated targets, or ``n_poses`` sampled inside the
  workspace by :func:`calibration.simulation.sample_poses`) and store the
  readings as an immutable self-calibration session.

Every finish writes an audit row (``deployment.finish`` / ``collection.finish``).
"""

from __future__ import annotations

import datetime as dt
import json
import logging
import math
import os
import socket
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import AbstractContextManager, contextmanager
from dataclasses import dataclass, field
from typing import Any, Protocol
from urllib.parse import urlsplit

import numpy as np
from sqlalchemy import and_, or_, select, update
from sqlalchemy.orm import Session

from kinematics.robot import Robot
from kinematics.se3 import Array
from service.audit.service import record
from service.auth.models import ApiToken, Role
from service.auth.service import Principal
from service.common.schemas import answer
from service.db import dumps, utcnow
from service.deployments.models import Collection, Deployment
from service.deployments.schemas import DeploymentOut
from service.problems import Problem, invalid, not_found
from service.robots.models import Configuration
from service.robots.service import configuration_robot, get_configuration
from service.sessions.service import create_session
from service.versions import service as versions
from service.versions.models import Alias, ModelVersion

log = logging.getLogger("parcal.deployments")

SessionFactory = Callable[[], Session]
#: ``(controller address, robot layout) -> context manager yielding a Gateway``.
GatewayFactory = Callable[[str, Robot], AbstractContextManager[Any]]

#: The gateway account in the audit trail when no token is attached.
SYSTEM = Principal(token_id=None, name="parcal-gateway", role=Role.admin)  # type: ignore[arg-type]
#: The lease of a claimed deployment / collection when neither ``PARCAL_DEPLOY_LEASE_S`` nor
#: ``PARCAL_LEASE_SECONDS`` is set (the job lease's default); a heartbeat renews it.
DEFAULT_LEASE_SECONDS = 60.0
MAX_PLANNED_POSES = 500


class DeploymentRetry(RuntimeError):
    """A transient failure before anything was pushed; the record is ``pending`` again."""


class LeaseLost(RuntimeError):
    """This worker no longer holds the record's lease: it stops and writes nothing."""


def deploy_lease() -> float:
    """The lease (s) of a claimed deployment or collection.

    ``PARCAL_DEPLOY_LEASE_S``, else ``PARCAL_LEASE_SECONDS`` (the job lease), else
    :data:`DEFAULT_LEASE_SECONDS`. A worker's heartbeat renews it every quarter
    lease while the run lasts, so a run may outlast it; a killed worker's record
    is claimable again about one lease after its last renewal.
    """
    for name in ("PARCAL_DEPLOY_LEASE_S", "PARCAL_LEASE_SECONDS"):
        raw = os.environ.get(name, "").strip()
        if raw:
            try:
                value = float(raw)
            except ValueError:
                raise ValueError(f"{name}: {raw!r} is not a number of seconds") from None
            if not (value > 0 and math.isfinite(value)):
                raise ValueError(f"{name}: {raw!r} is not a positive time")
            return value
    return DEFAULT_LEASE_SECONDS


class Heartbeat:
    """Renews a claimed record's lease by a fenced UPDATE every ``interval`` (lease / 4).

    The UPDATE matches only while this worker is the owner and the record is
    still ``busy``; when it matches nothing the lease is lost (:attr:`lost`).
    :meth:`alive` is also false once the lease may have run out locally (the
    renewals failed, e.g. the database was unreachable for a whole lease), since
    another worker may have claimed the record by then. :meth:`fence` renews
    once synchronously: the check before an irreversible step (the COMMIT that
    activates a model on the controller).
    """

    def __init__(
        self,
        session_factory: SessionFactory,
        table: Any,
        row_id: int,
        busy: str,
        owner: str,
        lease: float,
        *,
        claimed_at: float,
        interval: float | None = None,
    ) -> None:
        self.session_factory, self.table, self.row_id = session_factory, table, row_id
        self.busy, self.owner, self.lease = busy, owner, float(lease)
        self.interval = max(0.01, float(interval) if interval else self.lease / 4.0)
        self._valid_until = claimed_at + self.lease  # time.monotonic() clock
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.lost = threading.Event()
        self.renewals = 0
        self._thread: threading.Thread | None = None

    def renew(self) -> bool:
        """One fenced renewal; False (and :attr:`lost` set) if the record is not ours."""
        t0 = time.monotonic()
        with self.session_factory() as s, s.begin():
            n = s.execute(
                update(self.table)
                .where(
                    self.table.id == self.row_id,
                    self.table.lease_owner == self.owner,
                    self.table.status == self.busy,
                )
                .values(lease_expires_at=utcnow() + dt.timedelta(seconds=self.lease))
                .execution_options(synchronize_session=False)
            ).rowcount  # type: ignore[attr-defined]
        if n != 1:
            self.lost.set()
            return False
        with self._lock:
            self._valid_until = max(self._valid_until, t0 + self.lease)
            self.renewals += 1
        return True

    def alive(self) -> bool:
        with self._lock:
            valid = time.monotonic() < self._valid_until
        return valid and not self.lost.is_set()

    def check(self) -> None:
        """Raise :class:`LeaseLost` unless the lease is (locally) still ours."""
        if not self.alive():
            self.lost.set()
            raise LeaseLost(f"{self.table.__tablename__} {self.row_id}: lease lost")

    def fence(self) -> None:
        """Renew now and raise :class:`LeaseLost` unless this worker still holds the record."""
        self.check()
        try:
            ok = self.renew()
        except Exception as exc:  # cannot prove we hold it: do not take the step
            raise LeaseLost(f"{self.table.__tablename__} {self.row_id}: {exc}") from exc
        if not ok:
            raise LeaseLost(f"{self.table.__tablename__} {self.row_id}: lease taken over")

    def _run(self) -> None:
        while not self._stop.wait(self.interval):
            try:
                if not self.renew():
                    log.warning(
                        "%s %s: lease lost to another worker",
                        self.table.__tablename__,
                        self.row_id,
                    )
                    return
            except Exception as exc:  # the database may be back before the lease runs out
                log.warning(
                    "%s %s: lease renewal failed: %s", self.table.__tablename__, self.row_id, exc
                )

    def __enter__(self) -> Heartbeat:
        self._thread = threading.Thread(
            target=self._run, name=f"parcal-lease-{self.row_id}", daemon=True
        )
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()


def _fence_gateway(gw: Any, hb: Heartbeat) -> None:
    """Make ``gw`` check the lease before every controller request, and renew it (fenced)
    before each COMMIT: a worker that lost its lease never activates a model.

    Sets the gateway's public hook :attr:`devices.powercube.gateway.Gateway.before_request`;
    a gateway without it (a test double) is left as it is.
    """
    if not hasattr(gw, "before_request"):
        return
    from devices.powercube.app_protocol import MsgType

    def guard(mtype: MsgType) -> None:
        if mtype == MsgType.COMMIT:
            hb.fence()
        else:
            hb.check()

    gw.before_request = guard


class _Gateway(Protocol):  # the part of devices.powercube.gateway.Gateway used here
    def push_model(
        self,
        robot: Robot,
        version: str,
        transfer_id: int,
        timeout: float | None = ...,
        retries: int | None = ...,
    ) -> Any: ...
    def deadline(self, seconds: float) -> AbstractContextManager[Any]: ...
    def query_active(self) -> Any: ...
    def query_tool(self) -> Array: ...
    def read_joints(self) -> Array: ...


# ------------------------------------------------------------------ controller address
_ADDRESS_FORMS = (
    "hub:///PATH, hub://127.0.0.1:PORT, virtual://CHANNEL[?bitrate=N] "
    "or can://INTERFACE/CHANNEL[?bitrate=N]"
)
#: Any API user error about a controller connection says only this (details: server log).
UNREACHABLE = "controller unreachable"


def check_controller(
    value: Any, field: str = "controller", allowed: Sequence[str] | None = None
) -> str:
    """A controller address ``hub:///PATH``, ``hub://127.0.0.1:PORT`` or ``virtual://CHANNEL``.

    With ``allowed`` (see :func:`allowed_controllers`), the address must also be
    one of those (``PARCAL_CONTROLLERS``). Raises a 422 :class:`Problem` naming
    ``field`` otherwise; the message never tells whether something listens there.
    """
    if not isinstance(value, str) or not value.strip():
        raise invalid(field, f"required: {_ADDRESS_FORMS}")
    value = value.strip()
    if len(value) > 200:
        raise invalid(field, "at most 200 characters")
    norm = normalize_controller(value)
    if norm is None:
        raise invalid(field, f"{value!r} is not {_ADDRESS_FORMS}")
    if allowed is not None and norm not in allowed:
        raise invalid(
            field,
            f"{value!r} is not one of the server's controllers (PARCAL_CONTROLLERS)",
        )
    return value


def normalize_controller(value: str) -> str | None:
    """The canonical form of a well-formed controller address, or None.

    ``hub://127.0.0.1:PORT`` (no other host name: the hub listens on 127.0.0.1
    only), ``hub:///ABSOLUTE/PATH`` (no ``..``, query or fragment; normalised),
    ``virtual://CHANNEL[?bitrate=N]``.
    """
    import posixpath

    if any(c in value for c in "\x00\r\n\t ") or len(value) > 200:
        return None
    try:
        u = urlsplit(value)
        port = u.port if u.netloc else None
    except ValueError:
        return None
    if u.scheme == "hub" and u.netloc:
        if u.hostname != "127.0.0.1" or port is None or port == 0 or u.path or u.query:
            return None
        if u.netloc != f"127.0.0.1:{port}" or u.fragment:
            return None
        return f"hub://127.0.0.1:{port}"
    if u.scheme == "hub":
        path = u.path
        if not path.startswith("/") or u.query or u.fragment or ".." in path.split("/"):
            return None
        return "hub://" + posixpath.normpath(path)
    if u.scheme == "virtual" and u.netloc and not u.path and not u.fragment:
        return value
    if u.scheme == "can":
        from devices.powercube.address import parse_can_url

        try:
            parse_can_url(value)
        except ValueError:
            return None
        return value
    return None


def allowed_controllers(settings: Any) -> list[str] | None:
    """The canonical addresses an API request may name as ``controller``; None: any.

    ``PARCAL_CONTROLLERS`` (comma-separated bus URLs; ``*`` turns the list off,
    for development only); unset, the local simulator that
    ``parcal serve --with-controller-sim`` runs (``hub://<data dir>/can.sock``).
    ``PARCAL_CONTROLLER_URL``, the server's own default, is always allowed.
    """
    from pathlib import Path

    raw = getattr(settings, "controllers", None)
    if raw is None:
        entries = [f"hub://{(Path(settings.data_dir) / 'can.sock').resolve()}"]
    else:
        entries = [e.strip() for e in str(raw).split(",") if e.strip()]
    if "*" in entries:
        return None
    if getattr(settings, "controller_url", None):
        entries.append(settings.controller_url)
    out = [n for e in entries if (n := normalize_controller(e)) is not None]
    return out


def resolve_controller(
    value: Any,
    default: str | None,
    field: str = "controller",
    allowed: Sequence[str] | None = None,
) -> str:
    """``value`` if given, else the ``PARCAL_CONTROLLER_URL`` default; checked."""
    if value is None:
        if not default:
            raise invalid(field, "required (no PARCAL_CONTROLLER_URL default is configured)")
        value = default
    return check_controller(value, field, allowed)


def unreachable(what: str, controller: str, exc: BaseException) -> str:
    """Log why ``controller`` could not be used; the uniform text for the API user."""
    log.warning("%s: controller %s unreachable: %s", what, controller, exc)
    return UNREACHABLE


@contextmanager
def open_gateway(controller: str, layout: Robot) -> Iterator[Any]:
    """The default gateway factory: a bus from ``controller`` and a :class:`Gateway` on it.

    The gateway and then the bus are closed on exit (the gateway does not own its bus).
    """
    from devices.powercube.gateway import Gateway
    from devices.powercube.transport import open_bus

    bus = open_bus(controller)
    try:
        # generous: a worker on a loaded host may be scheduled late; lost frames are resent
        gw = Gateway(bus, layout, module_timeout=0.25)
        try:
            yield gw
        finally:
            gw.close()
    finally:
        bus.shutdown()


def version_label(v: ModelVersion) -> str:
    """The version id sent to the controller (QUERY_ACTIVE reports it): ``v<N>``."""
    return f"v{v.number}"


def plain_factory(make: Callable[[str, Robot], Any]) -> GatewayFactory:
    """A :data:`GatewayFactory` from ``make(controller, layout) -> Gateway``.

    The gateway is closed on exit (if it has ``close``); its bus is the maker's.
    """

    @contextmanager
    def factory(controller: str, layout: Robot) -> Iterator[Any]:
        gw = make(controller, layout)
        try:
            yield gw
        finally:
            if hasattr(gw, "close"):
                gw.close()

    return factory


def model_hash(robot: Robot, label: str) -> str:
    """SHA-256 (hex) of the ``PCRM`` blob the gateway pushes for ``robot`` as ``label``."""
    from devices.powercube import codec

    return codec.model_hash(codec.encode(robot, label)).hex()


# ------------------------------------------------------------------ deployments
def check_deployer(who: Principal) -> None:
    """Raise the 403 problem unless ``who`` may deploy (the deployer role, or admin)."""
    if not who.allows(Role.deployer):
        raise Problem(
            403,
            "Forbidden",
            f"deploying needs the deployer role; the token has {who.role.name}",
            slug="forbidden",
        )


def create_deployment(
    db: Session,
    v: ModelVersion,
    controller: Any,
    who: Principal,
    request_id: str | None = None,
    *,
    move_alias: bool = True,
    allowed: Sequence[str] | None = None,
) -> Deployment:
    """Record a deployment of version ``v`` to ``controller`` (audited; deployer role).

    The one place a deployment is created (both API routes, workflows,
    auto-deploy): the role is checked (403), the controller address is checked
    (422 on ``controller``; with ``allowed`` it must also be one of the
    server's controllers, :func:`allowed_controllers`), and the
    ``deployment.create`` audit row is written on ``versions/<id>``. The
    deployment id is the transfer id. The caller commits and then dispatches
    ``row.id`` to a worker.
    """
    check_deployer(who)
    controller = check_controller(controller, "controller", allowed)
    row = Deployment(
        version_id=v.id,
        controller=controller,
        created_by_id=who.token_id,
        version_label=version_label(v),
        move_alias=bool(move_alias),
    )
    db.add(row)
    db.flush()
    row.transfer_id = row.id & 0xFFFFFFFF
    record(
        db,
        who,
        "deployment.create",
        f"versions/{v.id}",
        {
            "deployment_id": row.id,
            "controller": row.controller,
            "configuration_id": v.configuration_id,
            "version": f"v{v.number}",
            "content_hash": v.content_hash,
        },
        request_id,
    )
    db.flush()
    return row


def _get(db: Session, table: Any, row_id: int) -> Any:
    """The row ``row_id`` of ``table`` (404 problem naming it if there is none)."""
    row = db.get(table, row_id)
    if row is None:
        raise not_found(table.__tablename__[:-1], row_id)
    return row


def _page(db: Session, q: Any, table: Any, limit: int) -> list[Any]:
    """At most ``limit`` rows of ``q``, by id."""
    return list(db.scalars(q.order_by(table.id).limit(limit)))


def _claimable_ids(db: Session, table: Any, busy: str, now: dt.datetime | None) -> list[int]:
    return list(db.scalars(select(table.id).where(_claimable(table, busy, now or utcnow()))))


def get_deployment(db: Session, deployment_id: int) -> Deployment:
    row: Deployment = _get(db, Deployment, deployment_id)
    return row


def deployment_view(d: Deployment) -> dict[str, Any]:
    """The API's JSON of a deployment record (with the gateway's outcome once there is one)."""
    return answer(
        DeploymentOut,
        d,
        created_by=d.created_by_id,
        attempts=d.attempts or 0,
        tries=d.tries or 0,
        outcome=json.loads(d.outcome_json or "{}"),
    )


def list_deployments(
    db: Session,
    after: int,
    limit: int,
    *,
    version_id: int | None = None,
    configuration_id: int | None = None,
    status: str | None = None,
) -> list[Deployment]:
    q = select(Deployment).where(Deployment.id > after)
    if version_id is not None:
        q = q.where(Deployment.version_id == version_id)
    if configuration_id is not None:
        q = q.where(
            Deployment.version_id.in_(
                select(ModelVersion.id).where(ModelVersion.configuration_id == configuration_id)
            )
        )
    if status is not None:
        q = q.where(Deployment.status == status)
    return _page(db, q, Deployment, limit)


def pending_deployments(db: Session, now: dt.datetime | None = None) -> list[int]:
    """Ids of deployments a worker may claim now (pending, or pushing with an expired lease)."""
    return _claimable_ids(db, Deployment, "pushing", now)


def _claimable(table: Any, busy: str, now: dt.datetime) -> Any:
    return or_(
        table.status == "pending",
        and_(
            table.status == busy,
            or_(table.lease_expires_at.is_(None), table.lease_expires_at < now),
        ),
    )


def _claim(s: Session, table: Any, row_id: int, busy: str, owner: str, lease: float) -> bool:
    now = utcnow()
    taken = s.execute(
        update(table)
        .where(table.id == row_id, _claimable(table, busy, now))
        .values(
            status=busy,
            lease_owner=owner,
            lease_expires_at=now + dt.timedelta(seconds=lease),
            started_at=now,
            tries=table.tries + 1,
        )
        .execution_options(synchronize_session=False)
    ).rowcount  # type: ignore[attr-defined]
    return bool(taken == 1)


def default_owner() -> str:
    import os
    import uuid

    return f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"


def _principal(s: Session, token_id: int | None) -> Principal:
    """The creator's principal (for audit rows written by the worker), else the system."""
    if token_id is None:
        return SYSTEM
    tok = s.get(ApiToken, token_id)
    if tok is None:
        return SYSTEM
    return Principal(tok.id, tok.name, Role[tok.role])


def _matrix(T: Array) -> list[list[float]]:
    return [[float(x) for x in row] for row in np.asarray(T, dtype=float)]


def predicted_tool_pose(model: Robot, q: Array) -> Array:
    """T_{world,tool} (4, 4), mm, that ``model`` predicts for all joint values ``q`` (n_joints,).

    T_world_tool = T_world_base · T_base_platform(q) · T_platform_tool, with
    T_base_platform the least-squares rigid fit of the platform points onto
    the leg ends (eqs. 4.22-4.25, :func:`kinematics.fk.forward_sensor`).
    """
    from kinematics.fk import forward_sensor

    T_bp = forward_sensor(model, np.asarray(q, dtype=float)[None]).T_base_platform[0]
    return np.asarray(model.T_world_base @ T_bp @ model.T_platform_tool)


def pose_difference(Ta: Array, Tb: Array) -> tuple[float, float]:
    """(translation distance mm, rotation angle rad) between two poses."""
    from kinematics.se3 import log_so3

    dp = float(np.linalg.norm(Ta[:3, 3] - Tb[:3, 3]))
    dR = Ta[:3, :3].T @ Tb[:3, :3]
    return dp, float(np.linalg.norm(log_so3(dR)))


def _tool_check(gw: _Gateway, model: Robot, tool_before: Array | None) -> dict[str, Any]:
    """Where the controller puts the tool after activation vs. where ``model`` predicts it."""
    q = gw.read_joints()
    after = gw.query_tool()
    pred = predicted_tool_pose(model, q)
    err_mm, err_rad = pose_difference(after, pred)
    out: dict[str, Any] = {
        "q": [float(x) for x in q],
        "tool_after": _matrix(after),
        "tool_predicted": _matrix(pred),
        "tool_error_mm": err_mm,
        "tool_error_rad": err_rad,
    }
    if tool_before is not None:
        out["tool_before"] = _matrix(tool_before)
        out["tool_change_mm"], out["tool_change_rad"] = pose_difference(tool_before, after)
    return out


def _transient(exc: BaseException) -> bool:
    """Worth a retry: the controller or its hub was not reachable (nothing was pushed)."""
    import can

    from devices.powercube.gateway import ControllerTimeout

    return isinstance(exc, OSError | ControllerTimeout | can.CanInitializationError)


def _connection_error(exc: BaseException) -> bool:
    """The controller could not be reached or is not a parcal hub (reported uniformly)."""
    import can

    return _transient(exc) or isinstance(exc, can.CanOperationError)


def deploy_deadline() -> float:
    """``PARCAL_DEPLOY_DEADLINE_S``: one deadline (s) for a whole deployment run."""
    from service.settings import Settings

    return float(Settings().deploy_deadline_s)


def collect_deadline(n_poses: int) -> float:
    """``PARCAL_COLLECT_DEADLINE_S``, else 10 s + 5 s per pose: one deadline for a collection."""
    from service.settings import Settings

    cfg = Settings()
    if cfg.collect_deadline_s is not None:
        return float(cfg.collect_deadline_s)
    return 10.0 + 5.0 * n_poses


def gateway_deadline(gw: Any, seconds: float) -> AbstractContextManager[Any]:
    """``gw.deadline(seconds)`` (a gateway without deadlines: no limit of ours)."""
    from contextlib import nullcontext

    fn = getattr(gw, "deadline", None)
    return fn(max(seconds, 1e-3)) if callable(fn) else nullcontext()


def _deadline_until(gw: Any, until: float) -> AbstractContextManager[Any]:
    """:func:`_deadline` ending at ``until`` (``time.monotonic()`` clock)."""
    return gateway_deadline(gw, until - time.monotonic())


#: Share of a deployment's deadline the tool pose before the push may take (a check: on a
#: lossy link its 16-frame reply often needs many tries, and the push needs the time more).
TOOL_BEFORE_SHARE = 0.05
#: Share of the deadline (at most 0.5 s) kept for writing the outcome.
FINISH_SHARE = 0.05


class _Run:
    """A deployment or collection this worker claimed: its lease, heartbeat and outcome.

    :meth:`guard` turns what its gateway part raises into the run's outcome, the
    same way for both kinds of record: a lost lease stops the run (:attr:`stopped`,
    nothing written), a bad controller address or a failure is ``failed`` with a
    reason, and with ``final=False`` a transient failure releases the claim and
    raises :class:`DeploymentRetry`.
    """

    def __init__(
        self,
        session_factory: SessionFactory,
        table: Any,
        row_id: int,
        busy: str,
        owner: str | None,
        lease_seconds: float | None,
    ) -> None:
        self.session_factory, self.table = session_factory, table
        self.row_id, self.busy = row_id, busy
        self.owner = owner or default_owner()
        self.lease = deploy_lease() if lease_seconds is None else float(lease_seconds)
        self.claimed_at = time.monotonic()
        self.controller = ""
        self.status, self.detail = "failed", ""
        self.stopped: str | None = None  # the record's status when this worker stopped
        self.hb: Heartbeat | None = None

    @property
    def what(self) -> str:
        """``deployment 7`` / ``collection 7``."""
        return f"{self.table.__tablename__[:-1]} {self.row_id}"

    @contextmanager
    def claimed(self) -> Iterator[tuple[Session, Any, bool]]:
        """One transaction: the claim, then ``(session, row, taken)`` for reading the row."""
        with self.session_factory() as s, s.begin():
            taken = _claim(s, self.table, self.row_id, self.busy, self.owner, self.lease)
            row = s.get(self.table, self.row_id)
            if row is None:
                raise LookupError(f"{self.what} does not exist")
            yield s, row, taken

    def heartbeat(self, controller: str, interval: float | None) -> Heartbeat:
        """The lease's :class:`Heartbeat` for the run on ``controller`` (entered by the caller)."""
        self.controller = controller
        self.hb = Heartbeat(
            self.session_factory,
            self.table,
            self.row_id,
            self.busy,
            self.owner,
            self.lease,
            claimed_at=self.claimed_at,
            interval=interval,
        )
        return self.hb

    @contextmanager
    def guard(self, final: bool, failed: str) -> Iterator[None]:
        """Record what the block raises as the outcome (``failed``: the reason's prefix)."""
        assert self.hb is not None
        try:
            yield
        except LeaseLost as exc:
            self.stopped = _lease_lost(self.session_factory, self.table, self.row_id, exc)
        except Problem as exc:
            self.status, self.detail = "failed", f"controller: {exc.detail}"
        except Exception as exc:
            if self.hb.lost.is_set():  # the failure came after the lease was lost: not ours
                self.stopped = _lease_lost(self.session_factory, self.table, self.row_id, exc)
            elif not final and _transient(exc):
                self.retry_later(str(exc), exc)
            elif _connection_error(exc):  # one message for the API user; the reason in the log
                self.status, self.detail = "failed", unreachable(self.what, self.controller, exc)
            else:
                self.status, self.detail = "failed", f"{failed}: {exc}"

    def retry_later(self, reason: str, cause: BaseException | None = None) -> None:
        """Release the claim (``pending`` again) and raise :class:`DeploymentRetry`."""
        _release(self.session_factory, self.table, self.row_id, self.owner)
        raise DeploymentRetry(f"{self.what}: {self.controller}: {reason}") from cause


@dataclass
class _DeploymentInputs:
    model: Robot
    layout: Robot
    label: str
    transfer_id: int
    controller: str
    config_id: int
    version_id: int


def _deployment_inputs(s: Session, d: Deployment) -> _DeploymentInputs:
    v = s.get(ModelVersion, d.version_id)
    assert v is not None
    cfg = s.get(Configuration, v.configuration_id)
    assert cfg is not None
    return _DeploymentInputs(
        model=Robot.from_dict(json.loads(v.robot_json)),
        layout=configuration_robot(cfg),
        label=d.version_label or version_label(v),
        transfer_id=int(d.transfer_id if d.transfer_id is not None else d.id) & 0xFFFFFFFF,
        controller=d.controller,
        config_id=v.configuration_id,
        version_id=v.id,
    )


def run_deployment(
    session_factory: SessionFactory,
    deployment_id: int,
    gateway_factory: GatewayFactory = open_gateway,
    *,
    owner: str | None = None,
    lease_seconds: float | None = None,
    final: bool = True,
    deadline_s: float | None = None,
    push_retries: int | None = None,
    heartbeat_s: float | None = None,
) -> str:
    """Claim, push and record deployment ``deployment_id``; returns its status.

    Everything the run asks the controller and the modules (QUERY_ACTIVE, the tool
    pose, BEGIN/CHUNK/COMMIT, the tool check) retries with backoff within one
    deadline, ``deadline_s`` (default ``PARCAL_DEPLOY_DEADLINE_S``, 10 s).

    A deployment that another worker holds (or that is finished) is not touched;
    its current status is returned. With ``final=False`` a transient failure
    (hub unreachable, controller silent before the push, or a push without a
    verified answer by the deadline) puts the record back to ``pending`` and
    raises :class:`DeploymentRetry` so that the caller retries later: the retry
    pushes under the same transfer id and model hash, which the controller
    treats as the same transfer (an activation whose ACK was lost is answered
    again, a half-sent model resumes). With ``final=True`` it records
    ``failed`` with the reason. A NACK (``rejected``) is never retried.

    The claim's lease is ``lease_seconds`` (default :func:`deploy_lease`); a
    :class:`Heartbeat` renews it every ``heartbeat_s`` (lease / 4) while the run
    lasts, and the lease is renewed (fenced) before each COMMIT to the
    controller. A worker that lost its lease stops before the COMMIT and writes
    nothing; the record's current status is returned.

    Raises
    ------
    LookupError
        If the deployment does not exist.
    """
    run = _Run(session_factory, Deployment, deployment_id, "pushing", owner, lease_seconds)
    budget = deploy_deadline() if deadline_s is None else float(deadline_s)
    if not (budget > 0 and math.isfinite(budget)):
        raise ValueError(f"deadline_s: {budget} is not a positive time")
    # The deadline counts from here: claiming, opening the gateway and writing the outcome
    # are part of the run (a share is kept for the outcome write).
    until = run.claimed_at + budget - min(0.5, FINISH_SHARE * budget)
    with run.claimed() as (s, d, taken):
        if not taken:
            return str(d.status)
        inp = _deployment_inputs(s, d)
    push = _Push({"version_label": inp.label, "transfer_id": inp.transfer_id})
    hb = run.heartbeat(inp.controller, heartbeat_s)
    with run.guard(final, f"could not push to {inp.controller}"):
        check_controller(inp.controller)
        with hb, gateway_factory(inp.controller, inp.layout) as gw, _deadline_until(gw, until):
            _fence_gateway(gw, hb)
            _push_and_check(gw, hb, inp, push, budget, push_retries)
            run.status, run.detail = push.status, push.detail
    if run.stopped is not None:
        return run.stopped
    if push.not_verified is not None and not final:  # retry: same transfer id, idempotent
        run.retry_later(push.not_verified)
    return _finish_deployment(
        session_factory,
        deployment_id,
        run.owner,
        run.status,
        run.detail,
        push.fields,
        push.outcome,
        inp.config_id,
        inp.version_id,
    )


@dataclass
class _Push:
    """What a deployment's push found: the record's fields, the outcome document, the status."""

    fields: dict[str, Any]
    outcome: dict[str, Any] = field(default_factory=dict)
    status: str = "failed"
    detail: str = ""
    not_verified: str | None = None  # a push without a verified answer: worth a retry


def _push_and_check(
    gw: Any,
    hb: Heartbeat,
    inp: _DeploymentInputs,
    push: _Push,
    budget: float,
    push_retries: int | None,
) -> None:
    """The controller part of a deployment: active model and tool pose before, the push, the
    active model after a refusal, the tool check after a verified activation (into ``push``)."""
    before = gw.query_active()
    push.fields["previous_hash"] = before.hash
    try:
        with gateway_deadline(gw, TOOL_BEFORE_SHARE * budget):
            tool_before: Array | None = gw.query_tool()
    except Exception as exc:  # the tool pose is a check, not a precondition
        tool_before, push.outcome["tool_before_error"] = None, str(exc)
    hb.check()
    out = gw.push_model(inp.model, inp.label, transfer_id=inp.transfer_id, retries=push_retries)
    push.outcome.update(
        {k: out.to_dict()[k] for k in ("elapsed_s", "rounds", "bytes_sent", "detail")}
    )
    push.fields.update(
        attempts=out.attempts, nack_reason=out.nack_reason, model_hash=out.model_hash
    )
    push.status = {"verified": "deployed", "rejected": "rejected"}.get(out.status, "failed")
    active = out.active_hash
    if out.status != "verified":
        try:  # the controller's active model after a refusal (the previous one)
            active = gw.query_active().hash
        except Exception as exc:
            push.outcome["active_query_error"] = str(exc)
    push.fields["active_hash"] = active
    push.detail = (
        out.detail
        if out.status == "verified"
        else (f"{out.nack_reason}: {out.detail}" if out.nack_reason else out.detail)
    )
    if push.status == "deployed":
        try:
            push.outcome.update(_tool_check(gw, inp.model, tool_before))
        except Exception as exc:
            push.outcome["tool_check_error"] = str(exc)
    elif push.status == "failed":
        push.not_verified = push.detail


def _lease_lost(
    session_factory: SessionFactory, table: Any, row_id: int, exc: BaseException
) -> str:
    """Log that this worker stopped because its lease was lost; the record's status."""
    log.warning("%s %s: stopped, nothing written: %s", table.__tablename__, row_id, exc)
    with session_factory() as s, s.begin():
        row = s.get(table, row_id)
        assert row is not None
        return str(row.status)


def _release(session_factory: SessionFactory, table: Any, row_id: int, owner: str) -> None:
    with session_factory() as s, s.begin():
        s.execute(
            update(table)
            .where(table.id == row_id, table.lease_owner == owner)
            .values(status="pending", lease_owner=None, lease_expires_at=None)
            .execution_options(synchronize_session=False)
        )


def _finish_deployment(
    session_factory: SessionFactory,
    deployment_id: int,
    owner: str,
    status: str,
    detail: str,
    fields: dict[str, Any],
    outcome: dict[str, Any],
    config_id: int,
    version_id: int,
) -> str:
    with session_factory() as s, s.begin():
        # fenced: the row is locked (PostgreSQL) before the owner is compared
        d = s.get(Deployment, deployment_id, with_for_update=True, populate_existing=True)
        assert d is not None
        if d.lease_owner != owner or d.status != "pushing":
            log.warning(
                "deployment %s: lease lost to %s; outcome dropped", deployment_id, d.lease_owner
            )
            return d.status
        for k, val in fields.items():
            setattr(d, k, val)
        d.status, d.detail = status, detail[:2000]
        d.outcome_json = dumps(outcome)
        d.finished_at = utcnow()
        d.lease_owner, d.lease_expires_at = None, None
        who = _principal(s, d.created_by_id)
        record(
            s,
            who,
            "deployment.finish",
            f"deployments/{deployment_id}",
            {
                "version_id": version_id,
                "controller": d.controller,
                "status": status,
                "attempts": d.attempts,
                "nack_reason": d.nack_reason,
                "model_hash": d.model_hash,
                "active_hash": d.active_hash,
                "previous_hash": d.previous_hash,
                "detail": d.detail,
            },
        )
        if status == "deployed" and d.move_alias:
            _move_deployed_alias(s, config_id, version_id, who, deployment_id)
    return status


def _move_deployed_alias(
    s: Session, config_id: int, version_id: int, who: Principal, deployment_id: int
) -> None:
    """Point ``deployed`` at the version now active on the controller (audited)."""
    get_configuration(s, config_id, for_update=True)  # serialises alias moves
    row = s.scalar(
        select(Alias).where(Alias.configuration_id == config_id, Alias.name == "deployed")
    )
    before = row.version_id if row else None
    if before == version_id:
        return
    if row is None:
        row = Alias(
            configuration_id=config_id,
            name="deployed",
            version_id=version_id,
            updated_by_id=who.token_id,
        )
        s.add(row)
    else:
        row.version_id = version_id
        row.revision += 1
        row.updated_at = utcnow()
        row.updated_by_id = who.token_id
    s.flush()
    before_v = s.get(ModelVersion, before) if before else None
    v = s.get(ModelVersion, version_id)
    assert v is not None
    record(
        s,
        who,
        "alias.move",
        versions.alias_resource(config_id, "deployed"),
        {
            "from_version_id": before,
            "from": f"v{before_v.number}" if before_v else None,
            "to_version_id": version_id,
            "to": f"v{v.number}",
            "reason": f"deployment {deployment_id} verified by the controller",
        },
    )


# ------------------------------------------------------------------ collections
def module_limits(layout: Robot) -> Array:
    """Target range (n_act, 2) of each module: the joint limits, or +-pi for an unlimited
    revolute joint (one turn, as a PowerCube rotary module's soft limits)."""
    lim = np.array(layout.limits[layout.actuated_mask], dtype=float)
    revolute = np.array(
        [np.linalg.norm(d.twist[3:]) > 0.5 for leg in layout.legs for d in leg.dyads]
    )[layout.actuated_mask]
    lim[:, 0] = np.where(np.isinf(lim[:, 0]) & revolute, -np.pi, lim[:, 0])
    lim[:, 1] = np.where(np.isinf(lim[:, 1]) & revolute, np.pi, lim[:, 1])
    return lim


def parse_plan(body: dict[str, Any], layout: Robot, max_poses: int) -> tuple[Array, str]:
    """The pose plan (P, n_act) of a collection request and its source.

    ``{"poses": [[q_act...], ...]}`` gives actuated targets (rad / mm) directly;
    ``{"plan": {"n_poses": N, "seed": S}}`` samples N reachable, well-conditioned
    platform poses inside the workspace (:func:`calibration.simulation.sample_poses`)
    and takes their actuated joints.
    """
    n_act = int(np.sum(layout.actuated_mask))
    if ("poses" in body) == ("plan" in body):
        raise invalid("poses", "give exactly one of 'poses' (actuated targets) or 'plan'")
    if "poses" in body:
        raw = body["poses"]
        if not isinstance(raw, list) or not raw:
            raise invalid("poses", f"must be a non-empty list of [{n_act} actuated values]")
        if len(raw) > max_poses:
            raise invalid("poses", f"{len(raw)} poses; at most {max_poses}")
        lim = module_limits(layout)
        plan = np.empty((len(raw), n_act))
        for k, pose in enumerate(raw):
            if not isinstance(pose, list) or len(pose) != n_act:
                raise invalid(f"poses[{k}]", f"must be a list of {n_act} numbers (actuated joints)")
            for j, x in enumerate(pose):
                if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x):
                    raise invalid(f"poses[{k}][{j}]", "must be a finite number (rad or mm)")
                if not lim[j, 0] <= x <= lim[j, 1]:
                    raise invalid(
                        f"poses[{k}][{j}]",
                        f"{x} is outside the joint limits [{lim[j, 0]}, {lim[j, 1]}]",
                    )
                plan[k, j] = float(x)
        return plan, "explicit"
    spec = body["plan"]
    if not isinstance(spec, dict):
        raise invalid("plan", "must be an object {'n_poses': N, 'seed': S}")
    extra = set(spec) - {"n_poses", "seed"}
    if extra:
        raise invalid(f"plan.{sorted(extra)[0]}", "unknown field")
    n = spec.get("n_poses")
    limit = min(max_poses, MAX_PLANNED_POSES)
    if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= limit:
        raise invalid("plan.n_poses", f"must be an integer in 1..{limit}")
    seed = spec.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise invalid("plan.seed", "must be a non-negative integer")
    from calibration.simulation import sample_poses

    try:
        _, q = sample_poses(layout, n, seed)
    except ValueError as exc:
        raise invalid("plan.n_poses", str(exc)) from None
    return np.asarray(q[:, layout.actuated_mask], dtype=float), "sampled"


def create_collection(
    db: Session,
    config_id: int,
    body: Any,
    who: Principal,
    default_controller: str | None,
    max_poses: int,
    request_id: str | None = None,
    *,
    allowed: Sequence[str] | None = None,
) -> Collection:
    """Record a collection job on configuration ``config_id`` (audited).

    ``allowed``: the controllers a request may name (:func:`allowed_controllers`).
    """
    if not isinstance(body, dict):
        raise invalid("body", "must be a JSON object")
    extra = set(body) - {"controller", "poses", "plan"}
    if extra:
        raise invalid(sorted(extra)[0], "unknown field; known: controller, poses, plan")
    cfg = get_configuration(db, config_id)
    controller = resolve_controller(body.get("controller"), default_controller, allowed=allowed)
    plan, source = parse_plan(body, configuration_robot(cfg), max_poses)
    row = Collection(
        configuration_id=cfg.id,
        controller=controller,
        plan_json=dumps(plan.tolist()),
        plan_source=source,
        n_poses=int(plan.shape[0]),
        created_by_id=who.token_id,
    )
    db.add(row)
    db.flush()
    record(
        db,
        who,
        "collection.create",
        f"collections/{row.id}",
        {
            "configuration_id": cfg.id,
            "controller": controller,
            "n_poses": row.n_poses,
            "plan_source": source,
        },
        request_id,
    )
    return row


def get_collection(db: Session, collection_id: int) -> Collection:
    row: Collection = _get(db, Collection, collection_id)
    return row


def list_collections(
    db: Session, after: int, limit: int, configuration_id: int | None = None
) -> list[Collection]:
    q = select(Collection).where(Collection.id > after)
    if configuration_id is not None:
        q = q.where(Collection.configuration_id == configuration_id)
    return _page(db, q, Collection, limit)


def pending_collections(db: Session, now: dt.datetime | None = None) -> list[int]:
    """Ids of collections a worker may claim now (pending, or running with an expired lease)."""
    return _claimable_ids(db, Collection, "running", now)


def collection_view(c: Collection, *, with_plan: bool = False) -> dict[str, Any]:
    out: dict[str, Any] = {
        "id": c.id,
        "configuration_id": c.configuration_id,
        "controller": c.controller,
        "status": c.status,
        "n_poses": c.n_poses,
        "plan_source": c.plan_source,
        "session_id": c.session_id,
        "detail": c.detail,
        "tries": c.tries,
        "created_at": c.created_at.isoformat(),
        "created_by": c.created_by_id,
        "started_at": c.started_at.isoformat() if c.started_at else None,
        "finished_at": c.finished_at.isoformat() if c.finished_at else None,
    }
    if with_plan:
        out["poses"] = json.loads(c.plan_json)
    return out


def run_collection(
    session_factory: SessionFactory,
    collection_id: int,
    gateway_factory: GatewayFactory = open_gateway,
    *,
    owner: str | None = None,
    lease_seconds: float | None = None,
    final: bool = True,
    timeout_per_pose: float = 10.0,
    max_poses: int = 10_000,
    deadline_s: float | None = None,
    heartbeat_s: float | None = None,
) -> str:
    """Claim collection ``collection_id``, drive the pose plan, store the session.

    Every module and controller request of the run retries with backoff within
    one deadline, ``deadline_s`` (default :func:`collect_deadline`). Returns the
    status (``done`` with ``session_id`` set, or ``failed`` with the reason in
    ``detail``). Transient failures with ``final=False`` release the claim and
    raise :class:`DeploymentRetry`. The lease and its heartbeat are those of
    :func:`run_deployment`; a worker that lost its lease stops and stores nothing.
    """
    run = _Run(session_factory, Collection, collection_id, "running", owner, lease_seconds)
    with run.claimed() as (s, c, taken):
        if not taken:
            return str(c.status)
        cfg = s.get(Configuration, c.configuration_id)
        assert cfg is not None
        layout = configuration_robot(cfg)
        plan = np.asarray(json.loads(c.plan_json), dtype=float)
        controller = c.controller
    sess = None
    hb = run.heartbeat(controller, heartbeat_s)
    with run.guard(final, f"collection on {controller} failed"):
        check_controller(controller)
        budget = collect_deadline(plan.shape[0]) if deadline_s is None else float(deadline_s)
        with hb, gateway_factory(controller, layout) as gw, gateway_deadline(gw, budget):
            _fence_gateway(gw, hb)
            gw.connect()
            sess = gw.collect_session(plan, timeout_per_pose=timeout_per_pose)
        run.status, run.detail = "done", f"{plan.shape[0]} poses measured on {controller}"
    if run.stopped is not None:
        return run.stopped
    return _finish_collection(run, sess, layout, max_poses)


def _finish_collection(run: _Run, sess: Any, layout: Robot, max_poses: int) -> str:
    """Store the readings as a session (if any) and the collection's outcome, fenced by the
    lease owner (a worker that lost its lease stores nothing); returns the status."""
    status, detail = run.status, run.detail
    with run.session_factory() as s, s.begin():
        c = s.get(Collection, run.row_id, with_for_update=True, populate_existing=True)
        assert c is not None
        if c.lease_owner != run.owner or c.status != "running":
            log.warning("collection %s: lease lost; readings dropped", run.row_id)
            return str(c.status)
        who = _principal(s, c.created_by_id)
        if sess is not None:
            try:
                c.session_id = _store_readings(s, c, sess, layout, who, max_poses)
            except Problem as exc:
                status, detail = "failed", f"the readings do not form a valid session: {exc.detail}"
        c.status, c.detail = status, detail[:2000]
        c.finished_at = utcnow()
        c.lease_owner, c.lease_expires_at = None, None
        record(
            s,
            who,
            "collection.finish",
            f"collections/{run.row_id}",
            {"status": status, "session_id": c.session_id, "detail": c.detail},
        )
    return status


def _store_readings(
    s: Session, c: Collection, sess: Any, layout: Robot, who: Principal, max_poses: int
) -> int:
    """The collected readings as an immutable self-calibration session; its id."""
    cfg = s.get(Configuration, c.configuration_id)
    assert cfg is not None
    doc = sess.to_dict(layout)
    doc["robot"] = layout.name
    meta = {
        "device": f"powercube-gateway {c.controller}",
        "operator": who.name,
        "measured_at": utcnow(),
        "notes": f"collection {c.id}: {c.plan_source} plan of {c.n_poses} poses",
    }
    return int(create_session(s, cfg, doc, meta, who, max_poses).id)
