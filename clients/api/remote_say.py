"""One-line human summaries of what a remote ``parcal`` command did.

A remote command that changes something (``robots create``, ``sessions upload``,
``jobs submit``, ``deploy push``, ...) prints one of these lines instead of the
record's JSON; ``--json`` prints the record instead (docs/cli.md). Each function
takes the record the client returned (a model of :mod:`clients.api.models`,
read by attribute only, so that this module imports neither pydantic nor httpx)
and returns the line, without a trailing newline.
"""

from __future__ import annotations

from typing import Any


def _config_note(c: Any) -> str:
    """``configuration 4 'label' (3 legs, 9 joints)``."""
    label = f" {c.label!r}" if c.label else ""
    return f"configuration {c.id}{label} ({c.n_legs} legs, {c.n_joints} joints)"


def robot_created(r: Any) -> str:
    """``created robot 3 'cell-3' with configuration 4 'first' (3 legs, 9 joints)``."""
    c = r.configuration
    first = f" with {_config_note(c)}" if c is not None else " (no configuration yet)"
    return f"created robot {r.id} {r.name!r}{first}"


def robot_renamed(r: Any) -> str:
    """``renamed robot 3 to 'cell-4' (etag ...)``."""
    return f"renamed robot {r.id} to {r.name!r} (etag {r.etag})"


def configuration_created(c: Any) -> str:
    """``created configuration 5 'after rebuild' (3 legs, 9 joints) of robot 3, hash ...``."""
    return f"created {_config_note(c)} of robot {c.robot_id}, hash {c.content_hash[:12]}"


def session_uploaded(s: Any) -> str:
    """``uploaded session 7 to configuration 4: self-calibration, 20 poses (device sim)``."""
    device = getattr(s.provenance, "device", "")
    where = f" (device {device})" if device else ""
    return (
        f"uploaded session {s.id} to configuration {s.configuration_id}: "
        f"{s.kind}, {s.n_poses} poses{where}"
    )


def job_submitted(j: Any) -> str:
    """``submitted job 9: nonlinear on configuration 4, sessions 7, 8: queued; ...``."""
    sessions = ", ".join(str(i) for i in j.session_ids)
    held = ", ".join(str(i) for i in j.validation_session_ids)
    val = f", held-out {held}" if held else ""
    return (
        f"submitted job {j.id}: {j.method} on configuration {j.configuration_id}, "
        f"session{'s' if len(j.session_ids) != 1 else ''} {sessions}{val}: {j.status}; "
        f"follow it with: parcal jobs wait {j.id}"
    )


def job_cancelled(j: Any) -> str:
    """``job 9: cancel requested (running)`` or ``job 9: cancelled``."""
    if j.status == "cancelled":
        return f"job {j.id}: cancelled"
    if j.cancel_requested:
        return f"job {j.id}: cancel requested ({j.status}; it stops at its next iteration)"
    return f"job {j.id}: {j.status}, nothing to cancel"


def deployment(d: Any) -> str:
    """How deployment ``d`` stands, e.g. ``deployment 3: v2 deployed to hub:///pc.sock;
    controller's active model 1a2b3c4d5e6f (was 0f9e8d7c6b5a)``, ``deployment 4: v2 to
    hub:///pc.sock: pending; follow it with: parcal deploy show 4`` or ``deployment 5: v2 to
    hub:///pc.sock: rejected: <reason>``."""
    what = d.version_label or f"version {d.version_id}"
    if d.status == "deployed":
        was = f" (was {d.previous_hash[:12]})" if d.previous_hash else ""
        return (
            f"deployment {d.id}: {what} deployed to {d.controller}; controller's active model "
            f"{str(d.active_hash)[:12]}{was}"
        )
    head = f"deployment {d.id}: {what} to {d.controller}: {d.status}"
    if d.status in ("pending", "pushing"):
        return f"{head}; follow it with: parcal deploy show {d.id}"
    why = d.nack_reason or d.detail
    return f"{head}: {why}" if why else head


def alias_moved(a: Any) -> str:
    """``alias candidate of configuration 4 -> v2 (version id 12, etag ...)``."""
    return (
        f"alias {a.name} of configuration {a.configuration_id} -> {a.version} "
        f"(version id {a.version_id}, etag {a.etag})"
    )


def _every(s: Any) -> str:
    return f"cron '{s.cron}'" if s.cron else f"every {s.interval_seconds:g} s"


def schedule(s: Any, said: str = "") -> str:
    """``schedule 2 'hourly' on configuration 4: nonlinear every 3600 s, policy propose,
    enabled, next run 2026-...``; ``said`` (``created``, ...) goes first."""
    name = f" {s.name!r}" if s.name else ""
    state = "enabled" if s.enabled else "disabled"
    nxt = f", next run {s.next_run_at}" if s.enabled and s.next_run_at else ""
    head = f"{said} schedule" if said else "schedule"
    return (
        f"{head} {s.id}{name} on configuration {s.configuration_id}: {s.method} "
        f"{_every(s)}, policy {s.policy or 'propose'}, {state}{nxt}"
    )


def token_created(t: Any) -> str:
    """The new token with its secret (which the server shows only this once)."""
    return (
        f"created token {t.id} {t.name!r} (role {t.role}): {t.token}  "
        "(the secret is shown only this once: keep it now)"
    )


def me(t: Any) -> str:
    """``token 1 'bootstrap' (role admin)``."""
    return f"token {t.id} {t.name!r} (role {t.role})"


def health(doc: dict[str, Any]) -> str:
    """``ready: database ok (sqlite, 1.09 ms), broker not configured`` (or ``not ready: ...``)."""
    parts = []
    for name, check in (doc.get("checks") or {}).items():
        if not isinstance(check, dict):
            parts.append(f"{name} {check}")
            continue
        extra = [str(check[k]) for k in ("dialect", "error", "detail") if check.get(k)]
        if check.get("latency_ms") is not None:
            extra.append(f"{check['latency_ms']:g} ms")
        note = f" ({', '.join(extra)})" if extra else ""
        parts.append(f"{name} {check.get('status', '?')}{note}")
    head = "ready" if doc.get("status") == "ok" else f"not ready ({doc.get('status')})"
    return f"{head}: {', '.join(parts)}" if parts else head
