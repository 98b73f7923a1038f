"""Service settings from the environment (prefix ``PARCAL_``).

``PARCAL_DATABASE_URL`` selects the database (SQLite file in ``PARCAL_DATA_DIR``
by default, PostgreSQL via ``postgresql+psycopg://...``); the other knobs are
listed on :class:`Settings` and in docs/operations.md.
"""

from __future__ import annotations

from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    """Everything the service reads from its environment."""

    model_config = SettingsConfigDict(env_prefix="PARCAL_", extra="ignore")

    data_dir: Path = Field(default=Path("./parcal-data"), description="SQLite file, artefacts.")
    database_url: str | None = Field(
        default=None, description="SQLAlchemy URL; default sqlite:///<data_dir>/parcal.db."
    )
    broker_url: str | None = Field(default=None, description="Celery broker (Redis) URL.")
    result_backend_url: str | None = None
    controller_url: str | None = Field(default=None, description="PowerCube gateway address.")
    controllers: str | None = Field(
        default=None,
        description="Comma-separated controller bus URLs that requests may name (plus "
        "controller_url); unset: hub://<data_dir>/can.sock (the simulator of parcal serve "
        "--with-controller-sim); '*': any address (development only).",
    )
    deploy_deadline_s: float = Field(
        default=10.0,
        gt=0.0,
        description="One deadline for a whole deployment run: every gateway request "
        "retries (with backoff) until it (docs/deployments.md).",
    )
    collect_deadline_s: float | None = Field(
        default=None,
        gt=0.0,
        description="One deadline for a whole collection run; default 10 s + 5 s per pose.",
    )
    bootstrap_token: str | None = Field(
        default=None,
        description="Admin token installed at start (salted scrypt hash) if not yet stored, "
        "and again if no active admin token exists (docs/operations.md, Security).",
    )
    max_request_bytes: int = Field(default=16 * 1024 * 1024, ge=1024)
    body_timeout_seconds: float = Field(
        default=30.0, gt=0.0, description="Time to receive a request body, else 408."
    )
    max_poses: int = Field(default=10_000, ge=1, description="Poses per session / request.")
    max_kinematics_poses: int = Field(default=2_000, ge=1, description="Poses per FK/IK call.")
    max_page_size: int = Field(default=200, ge=1)
    log_format: str = Field(default="json", description="json or text.")
    log_level: str = "INFO"
    token_cache_seconds: float = Field(
        default=5.0, ge=0.0, description="How long a verified token is trusted without a lookup."
    )
    auth_failure_burst: int = Field(
        default=20,
        ge=0,
        description="Failed authentications a client address may make in a row before 429 "
        "(token bucket; 0 turns the limiter off).",
    )
    auth_failure_rate: float = Field(
        default=1.0, gt=0.0, description="Failed authentications per second an address regains."
    )
    version_labels_cache_seconds: float = Field(
        default=1.0,
        ge=0.0,
        description="How long GET /versions/{id} may reuse a version's aliases and tags; "
        "this process's own alias and tag changes take effect at once.",
    )
    db_pool_size: int = Field(default=10, ge=1, description="Pooled database connections.")
    db_max_overflow: int = Field(default=10, ge=0, description="Extra connections under load.")
    sql_echo: bool = False
    compute_workers: int = Field(
        default=2, ge=1, description="Processes for the FK/IK/workspace routes (busy: 503)."
    )
    compute_timeout_s: float = Field(
        default=60.0, gt=0.0, description="Time limit of one FK/IK/workspace request (504)."
    )
    compute_prewarm: bool = Field(
        default=True,
        description="Start the compute processes when the server starts (their imports take "
        "seconds), not on the first FK/IK/workspace request; tests turn it off.",
    )

    def resolved_database_url(self) -> str:
        """The database URL, defaulting to a SQLite file in the data directory."""
        if self.database_url:
            return self.database_url
        return f"sqlite:///{(self.data_dir / 'parcal.db').resolve()}"
