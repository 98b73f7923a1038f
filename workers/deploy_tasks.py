"""Celery tasks and dispatch hooks for deployments and collections (PowerCube gateway).

The bodies are :func:`service.deployments.service.run_deployment` and
:func:`~service.deployments.service.run_collection`; this module only wires them
into the workers, following :mod:`workers.app`:

* messages carry only the record id; the task claims the row with one atomic
  UPDATE, so a duplicate or late delivery does nothing (the record says what
  happened), and a delivery after a worker died (expired lease) takes over;
* ``acks_late`` and ``reject_on_worker_lost``: a killed worker's message is
  re-delivered. The deployment id is the controller transfer id, so a re-push
  is idempotent on the controller;
* a transient failure (hub unreachable, controller silent, a push without a
  verified answer by the deadline) puts the record back to ``pending`` and the
  task retries with exponential backoff and jitter, up to :data:`MAX_RETRIES`
  times; the last retry records ``failed`` with the reason. There is one
  deployment task, ``parcal.run_deployment``: the API's Celery dispatch
  (``workers.app.send_deploy``) sends it, and the broker-less worker
  (:class:`ThreadRunner` in the embedded worker process,
  :func:`deploy_with_retries`) runs the same retries in its threads;
* every Celery worker also sweeps for pending or abandoned records (at start
  and then every ``reconcile_interval_seconds``) and re-sends them, so a lost
  message delays a deployment but never loses it; a record waiting out its
  retry backoff is left to its retry (:func:`backing_off`);
* the API sends after its commit and logs a failed send (broker down): the
  record stays ``pending`` and the sweep sends it later.

Without a broker (``parcal serve``'s embedded mode) the API only stores the
record (:func:`left_to_worker`) and wakes the embedded worker process, which
sweeps for pending records each round (:meth:`ThreadRunner.sweep`) and runs
them. The API process never opens a controller bus.
"""

from __future__ import annotations

import datetime as dt
import functools
import logging
import random
import threading
import time
from collections.abc import Callable
from typing import Any

from kinematics.robot import Robot
from service.db import Database, utcnow
from service.deployments import service as dsvc
from service.deployments.models import Collection, Deployment
from workers.app import ROUNDS, RUN_DEPLOYMENT, app, database, owner_name
from workers.app import send_deploy as send_deployment
from workers.settings import WorkerSettings

log = logging.getLogger("parcal.workers")

RUN_COLLECTION = "parcal.run_collection"
MAX_RETRIES = 5


def _backoff(retries: int, cfg: WorkerSettings, rng: random.Random | None = None) -> float:
    """Delay before retry ``retries + 1``: ``PARCAL_RETRY_BACKOFF_SECONDS`` x 2^retries,
    at most ``PARCAL_RETRY_BACKOFF_MAX_SECONDS``, times a jitter in [0.8, 1.2] (so the
    retries of many records do not arrive together)."""
    base = min(cfg.retry_backoff_max_seconds, cfg.retry_backoff_seconds * 2**retries)
    jitter = (rng or random).uniform(0.8, 1.2)
    return float(min(cfg.retry_backoff_max_seconds, base * jitter))


def _backoff_bound(retries: int, cfg: WorkerSettings) -> float:
    """The longest :func:`_backoff` can be for retry ``retries + 1`` (the top of the jitter)."""
    base = min(cfg.retry_backoff_max_seconds, cfg.retry_backoff_seconds * 2**retries)
    return float(min(cfg.retry_backoff_max_seconds, base * 1.2))


def backing_off(row: Any, now: dt.datetime, deadline_s: float, cfg: WorkerSettings) -> bool:
    """Is ``row`` a ``pending`` record released for a retry that is still due?

    A transient failure puts the record back to ``pending`` and its retry chain
    (Celery countdown, or the runner thread's sleep) comes back after the
    backoff. No column records when (that would need a migration): the record's
    last claim (``started_at``) plus the run's deadline, the longest backoff for
    its try count and ``PARCAL_REQUEUE_AFTER_SECONDS`` bound it. Past that, a
    still-pending record's retry was lost and the sweep sends it again.
    """
    if row.status != "pending" or not row.tries or row.started_at is None:
        return False
    wait = deadline_s + _backoff_bound(max(0, int(row.tries) - 1), cfg) + cfg.requeue_after_seconds
    return bool(now < row.started_at + dt.timedelta(seconds=wait))


#: The body of each kind of record (claim, drive the gateway, record the outcome).
RUNS: dict[str, Callable[..., str]] = {
    "deployment": dsvc.run_deployment,
    "collection": dsvc.run_collection,
}


def with_retries(
    what: str,
    db: Database,
    ident: int,
    gateway_factory: dsvc.GatewayFactory = dsvc.open_gateway,
    *,
    max_retries: int = MAX_RETRIES,
    sleep: Callable[[float], Any] = time.sleep,
    cfg: WorkerSettings | None = None,
) -> str:
    """Run ``what`` (``deployment`` or ``collection``) ``ident`` here, with the Celery
    task's retries and backoff; returns its status.

    For the paths without a broker (the embedded worker's threads, workflows): a
    transient failure is retried after :func:`_backoff`, up to ``max_retries``
    times; the last try records ``failed``.
    """
    cfg = cfg or WorkerSettings()
    for retries in range(max_retries + 1):
        try:
            return RUNS[what](
                db.write, ident, gateway_factory, owner=owner_name(), final=retries >= max_retries
            )
        except dsvc.DeploymentRetry as exc:
            delay = _backoff(retries, cfg)
            log.warning("%s; retry %d of %d in %.1f s", exc, retries + 1, max_retries, delay)
            sleep(delay)
    raise AssertionError(f"{what} {ident}: the last try is final")  # pragma: no cover


#: :func:`with_retries` of a deployment: ``(db, deployment_id, gateway_factory, ...)``.
deploy_with_retries = functools.partial(with_retries, "deployment")
#: :func:`with_retries` of a collection: ``(db, collection_id, gateway_factory, ...)``.
collect_with_retries = functools.partial(with_retries, "collection")


def _run_task(task: Any, what: str, ident: int) -> str:
    """The body of the Celery tasks: one try; a transient failure is retried by Celery
    (countdown :func:`_backoff`), and the try after :data:`MAX_RETRIES` retries is final."""
    cfg = WorkerSettings()
    retries = int(task.request.retries or 0)
    try:
        status = RUNS[what](
            database().write, int(ident), owner=owner_name(), final=retries >= MAX_RETRIES
        )
    except dsvc.DeploymentRetry as exc:
        delay = _backoff(retries, cfg)
        log.warning("%s; retry %d in %.1f s", exc, retries + 1, delay)
        raise task.retry(exc=exc, countdown=delay) from exc
    log.info("%s %s: %s", what, ident, status)
    return status


@app.task(
    name=RUN_DEPLOYMENT, bind=True, acks_late=True, reject_on_worker_lost=True, max_retries=None
)
def run_deployment_task(self: Any, deployment_id: int) -> str:
    """Claim and push deployment ``deployment_id`` (a duplicate delivery does nothing)."""
    return _run_task(self, "deployment", deployment_id)


@app.task(
    name=RUN_COLLECTION, bind=True, acks_late=True, reject_on_worker_lost=True, max_retries=None
)
def run_collection_task(self: Any, collection_id: int) -> str:
    """Claim collection ``collection_id``, drive the pose plan, store the session."""
    return _run_task(self, "collection", collection_id)


def send_collection(collection_id: int) -> None:
    app.send_task(RUN_COLLECTION, args=[collection_id])


def sweep(
    db: Database,
    send_deployment: Callable[[int], None],
    send_collection: Callable[[int], None],
    older_than_seconds: float = 0.0,
    *,
    respect_backoff: bool = False,
    cfg: WorkerSettings | None = None,
) -> dict[str, list[int]]:
    """Re-send every deployment and collection a worker may claim now.

    Records created less than ``older_than_seconds`` ago are left to their
    first message. With ``respect_backoff`` (the workers' periodic sweep), a
    record waiting out its retry backoff (:func:`backing_off`) is left to its
    retry chain too, so the sweep does not start a second chain for it.
    Re-sending is harmless either way: the claim lets one delivery win.
    """
    now = utcnow()
    cutoff = now - dt.timedelta(seconds=older_than_seconds)
    cfg = cfg or WorkerSettings()
    with db.read() as s, s.begin():
        deps = [
            i
            for i in dsvc.pending_deployments(s)
            if (d := s.get(Deployment, i)) is not None
            and d.created_at <= cutoff
            and not (respect_backoff and backing_off(d, now, dsvc.deploy_deadline(), cfg))
        ]
        cols = [
            i
            for i in dsvc.pending_collections(s)
            if (c := s.get(Collection, i)) is not None
            and c.created_at <= cutoff
            and not (respect_backoff and backing_off(c, now, dsvc.collect_deadline(c.n_poses), cfg))
        ]
    for i in deps:
        send_deployment(i)
    for i in cols:
        send_collection(i)
    return {"deployments": deps, "collections": cols}


# --------------------------------------------------------------- dispatch hooks
class ThreadRunner:
    """Runs deployments and collections in daemon threads of a worker process (no broker),
    with the Celery task's retries and backoff (:func:`deploy_with_retries`).

    The embedded worker process (:mod:`workers.embedded`) calls :meth:`sweep` each
    round; a record that a thread here is already running (or retrying) is not
    started twice. The API process never runs one (:func:`attach_dispatcher`).
    """

    def __init__(self, db: Database, gateway_factory: dsvc.GatewayFactory = dsvc.open_gateway):
        self.db = db
        self.gateway_factory = gateway_factory
        self.threads: dict[tuple[str, int], threading.Thread] = {}
        self._lock = threading.Lock()  # the worker's loop and its sweeper thread both start

    def _start(self, what: str, ident: int) -> None:
        with self._lock:
            self.threads = {k: t for k, t in self.threads.items() if t.is_alive()}
            if (what, ident) not in self.threads:
                self._spawn(what, ident)

    def _spawn(self, what: str, ident: int) -> None:

        def body() -> None:
            try:
                with_retries(what, self.db, ident, self.gateway_factory)
            except Exception:  # the record keeps the state; log what escaped
                log.exception("%s %s: runner failed", what, ident)

        t = threading.Thread(target=body, name=f"parcal-{what}-{ident}", daemon=True)
        self.threads[what, ident] = t
        t.start()

    def deployment(self, deployment_id: int) -> None:
        self._start("deployment", deployment_id)

    def collection(self, collection_id: int) -> None:
        self._start("collection", collection_id)

    def sweep(self, cfg: WorkerSettings | None = None) -> dict[str, list[int]]:
        """Start every deployment and collection claimable now, however new (the
        records are the queue), except those waiting out a retry's backoff."""
        return sweep(self.db, self.deployment, self.collection, respect_backoff=True, cfg=cfg)

    def join(self, timeout: float = 30.0) -> None:
        for t in list(self.threads.values()):
            t.join(timeout)


def left_to_worker(ident: int) -> None:
    """The broker-less dispatch: nothing to send, the stored ``pending`` record is the queue.

    A worker process (the embedded worker's :func:`sweep`) claims and runs it;
    the API process never pushes to a controller itself.
    """
    log.debug("record %s left pending for the worker process", ident)


def attach_dispatcher(app_: Any, settings: Any) -> None:
    """Set ``app.state.dispatch_deployment`` and ``dispatch_collection``.

    With ``PARCAL_BROKER_URL``: Celery messages to the workers. Without:
    :func:`left_to_worker`; the record stays ``pending`` in the database until
    a worker process's :func:`sweep` runs it (long work never runs in the API).
    """
    if WorkerSettings().broker_url:
        app_.state.dispatch_deployment = send_deployment
        app_.state.dispatch_collection = send_collection
        return
    app_.state.dispatch_deployment = left_to_worker
    app_.state.dispatch_collection = left_to_worker


# --------------------------------------------------------------- worker hooks
def _sweep_round(cfg: WorkerSettings) -> None:
    """Re-send the pending and abandoned deployments and collections (a worker round)."""
    sweep(
        database(),
        send_deployment,
        send_collection,
        cfg.requeue_after_seconds,
        respect_backoff=True,
        cfg=cfg,
    )


ROUNDS.append(_sweep_round)


def deploy(
    db: Database, deployment_id: int, gateway: Callable[[str, Robot], Any] | None = None
) -> str:
    """Push deployment ``deployment_id`` here, retrying transient failures; returns its status.

    The body is :func:`service.deployments.service.run_deployment` (claim, push,
    outcome with attempts / NACK reason / active hash, tool check, ``deployed``
    alias, audit), run by :func:`workers.deploy_tasks.deploy_with_retries`: a
    transient failure (controller silent, hub gone, push not verified by the
    deadline) is retried with backoff, up to 5 times. Returns ``deployed``,
    ``rejected`` or ``failed``, or the current status when another worker holds
    the record. ``gateway`` is a plain ``(controller, robot) -> Gateway`` maker.
    """
    from service.deployments.service import open_gateway, plain_factory

    factory = open_gateway if gateway is None else plain_factory(gateway)
    return deploy_with_retries(db, deployment_id, factory)
