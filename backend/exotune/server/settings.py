"""One typed configuration object; nothing else in the server reads ``os.environ``."""

from __future__ import annotations

import ipaddress
from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    """Server settings, from ``EXOTUNE_*`` environment variables or explicit arguments.

    The embedded default needs nothing: SQLite in ``data_dir``, in-process jobs.
    """

    model_config = SettingsConfigDict(env_prefix="EXOTUNE_", extra="forbid")

    data_dir: Path = Field(default=Path("data"), description="Where the embedded database lives.")
    database_url: str | None = Field(
        default=None,
        description="SQLAlchemy URL; default: SQLite file exotune.db in data_dir.",
    )
    # Connection pool of each process on PostgreSQL (docs/deployment.md, "PostgreSQL")
    db_pool_size: int = Field(
        default=5,
        ge=1,
        description="PostgreSQL connections each process keeps open (uvicorn worker, Celery "
        "job process); SQLite ignores the pool settings.",
    )
    db_max_overflow: int = Field(
        default=15,
        ge=0,
        description="Connections a process may open beyond db_pool_size under load; "
        "processes × (size + overflow) must stay below PostgreSQL's max_connections. "
        "Keep size + overflow above ingest_max_inflight, so that every admitted chunk "
        "upload finds a connection and other requests still do.",
    )
    db_pool_timeout_s: float = Field(
        default=30.0,
        gt=0,
        description="How long a request waits for a free pooled connection before it fails.",
    )
    db_pool_recycle_s: int = Field(
        default=1800,
        ge=0,
        description="Connections older than this are replaced (before a proxy or firewall "
        "drops idle ones); 0: never.",
    )
    db_pool_pre_ping: bool = Field(
        default=True,
        description="Test a pooled connection before use, so a PostgreSQL restart or "
        "failover costs a reconnect, not a failed request.",
    )
    host: str = "127.0.0.1"
    port: int = Field(default=8000, ge=1, le=65535)
    max_body_bytes: int = Field(default=8 * 1024 * 1024, ge=1024)
    session_ttl_s: int = Field(
        default=12 * 3600, ge=60, description="Lifetime of a browser session (cookie)."
    )
    token_ttl_s: int = Field(
        default=24 * 3600, ge=60, description="Lifetime of a bearer token from /auth/token."
    )
    # The failed-login throttle (services/login_throttle.py; docs/api.md, Authentication)
    login_max_failures: int = Field(
        default=5,
        ge=1,
        description="Failed logins of one email from one client address (the pair) in one "
        "run before that pair waits login_lockout_base_s; each further failure doubles the wait.",
    )
    login_max_failures_per_client: int = Field(
        default=20,
        ge=1,
        description="Failed logins per client address within login_window_s, whatever the "
        "emails, before that address is refused until fewer remain in the window.",
    )
    login_max_failures_per_account: int = Field(
        default=50,
        ge=1,
        description="Failed logins of one email from all addresses together in one run before "
        "every address waits (growing as for a pair): slows a guesser with many addresses, "
        "at the price that such a guesser can also keep the account's owner out.",
    )
    login_lockout_base_s: int = Field(
        default=30,
        ge=1,
        description="The first wait once a pair or an account reaches its limit; each further "
        "failure doubles it, up to login_window_s.",
    )
    login_window_s: int = Field(
        default=15 * 60,
        ge=1,
        description="The per-client window and the longest wait; twice this without a "
        "failure ends a run of failures.",
    )
    password_max_age_days: int = Field(
        default=0,
        ge=0,
        le=3650,
        description="A password older than this many days must be changed before anything "
        "else; 0: passwords never expire (NIST SP 800-63B advises against periodic changes: "
        "they make people choose weaker, predictable passwords).",
    )
    allow_self_approval: bool = Field(
        default=False,
        description="Let a clinician approve a threshold set they proposed (a manual set, or "
        "the result of a tuning job they started). Off: a second clinician signs (four eyes).",
    )
    exploration_trials: bool = Field(
        default=False,
        description="Let a clinician sign a proposed set for one exploration trial only "
        "(POST /threshold-sets/{id}/explore; docs/personalization.md, Exploration trials). Off: "
        "a candidate never reaches a device.",
    )
    exploration_pending_ttl_s: int = Field(
        default=1800,
        ge=60,
        le=12 * 3600,
        description="An exploration grant not bound to a trial within this many seconds of its "
        "signature expires (stored per grant as bind_before when it is signed).",
    )
    job_workers: int = Field(
        default=1, ge=1, le=64, description="Tuning jobs run at once by the local job queue."
    )
    job_pool: Literal["process", "thread"] = Field(
        default="process",
        description="Where the local job queue runs jobs: worker processes or server threads.",
    )
    job_stale_s: float = Field(
        default=60.0,
        gt=0,
        description="A running job whose heartbeat is older than this is re-queued "
        "(checked at start-up and every job_stale_s / 2).",
    )
    # Tuning jobs on Celery workers (docs/deployment.md, "Workers")
    job_backend: Literal["local", "celery"] = Field(
        default="local",
        description="Where tuning jobs run: the server's own pool (local) or Celery workers "
        "started with `exotune worker` (celery; needs a Redis URL).",
    )
    redis_url: str | None = Field(
        default=None,
        description="Redis, redis://[:password@]host[:port][/db] (or rediss://): the Celery "
        "broker and result backend unless these are set apart, and the fan-out of live trial "
        "events and device-twin wake-ups across API processes (pub/sub).",
    )
    celery_broker_url: str | None = Field(
        default=None, description="Broker of the Celery job backend; default: redis_url."
    )
    celery_result_backend: str | None = Field(
        default=None,
        description="Result backend of Celery (jobs keep their results in the database; "
        "Celery's own results are not stored); default: redis_url.",
    )
    celery_queue: str = Field(
        default="exotune-tuning",
        min_length=1,
        description="The Celery queue tuning jobs go to and `exotune worker` consumes.",
    )
    celery_visibility_timeout_s: float = Field(
        default=3600.0,
        gt=0,
        description="A job message a worker took but never acknowledged (the worker died) "
        "is delivered again after this long.",
    )
    cookie_secure: bool | None = Field(
        default=None,
        description="Secure flag of the session cookie; default: set when the request is https.",
    )
    api_max_inflight_per_caller: int = Field(
        default=10,
        ge=1,
        description="API requests one caller (a token, a session, or else a client address) "
        "may have in hand at once in this process; more get 429 with Retry-After.",
    )
    api_max_concurrent: int | None = Field(
        default=None,
        ge=1,
        description="API requests this process handles at once (each may hold a database "
        "connection); default: db_pool_size + db_max_overflow - 2. Others wait "
        "api_admission_wait_s, then get 503 with Retry-After.",
    )
    api_admission_wait_s: float = Field(
        default=10.0,
        gt=0,
        description="How long a request waits for one of the api_max_concurrent places.",
    )

    trusted_proxies: str = Field(
        default="",
        description="Comma-separated addresses or networks of the reverse proxies whose "
        "X-Forwarded-For / X-Forwarded-Proto are believed (e.g. 172.28.0.10 or 10.0.0.0/24); "
        "default: none, the peer's own address is the client (login limits, audit log).",
    )

    ingest_max_inflight: int = Field(
        default=16,
        ge=1,
        description="Chunk uploads handled at once by this process; more get 503 at once.",
    )
    ingest_max_chunks_per_s_per_device: float = Field(
        default=50.0,
        gt=0,
        description="Chunk uploads per second one device may make (bursts of one second's "
        "worth); faster gets 429.",
    )
    ingest_lock_timeout_s: float = Field(
        default=5.0,
        gt=0,
        description="How long a chunk write waits for a database lock before 503.",
    )
    # Observability (docs/deployment.md, "Observability")
    log_format: Literal["text", "json"] = Field(
        default="text",
        description="Log lines of `exotune serve`: uvicorn's text, or one JSON object per line "
        "with the request id and route template (and our access line instead of uvicorn's).",
    )
    # The PDF report (docs/report.md)
    chromium_path: str | None = Field(
        default=None,
        description="The Chromium that prints the PDF report (headless); default: chromium, "
        "chromium-browser or google-chrome on PATH. Without one, report.pdf is 503.",
    )
    metrics_enabled: bool = Field(
        default=True,
        description="Serve Prometheus metrics at /metrics (no login: keep it off the public "
        "network); false: /metrics is 404.",
    )

    @field_validator("database_url")
    @classmethod
    def _known_backend(cls, value: str | None) -> str | None:
        if value is None:
            return None
        if not value.startswith(("sqlite", "postgresql")):
            raise ValueError("EXOTUNE_DATABASE_URL must be a sqlite:// or postgresql:// URL")
        if value.startswith("postgresql://"):
            # psycopg 3 is the driver we ship (extra "postgres").
            value = "postgresql+psycopg://" + value.removeprefix("postgresql://")
        return value

    @field_validator("trusted_proxies")
    @classmethod
    def _proxy_addresses(cls, value: str) -> str:
        for item in _split_list(value):
            try:
                ipaddress.ip_network(item, strict=False)
            except ValueError:
                raise ValueError(
                    f"EXOTUNE_TRUSTED_PROXIES: {item!r} is not an IP address or network "
                    "(e.g. 172.28.0.10 or 10.0.0.0/24); '*' is refused, since any client "
                    "could then forge its address"
                ) from None
        return value

    @property
    def trusted_proxy_list(self) -> list[str]:
        """The trusted proxies' addresses and networks (empty: trust no forwarding header)."""
        return _split_list(self.trusted_proxies)

    @field_validator("redis_url")
    @classmethod
    def _redis_scheme(cls, value: str | None) -> str | None:
        if value is not None and not value.startswith(("redis://", "rediss://", "unix://")):
            raise ValueError("EXOTUNE_REDIS_URL must be a redis://, rediss:// or unix:// URL")
        return value

    @model_validator(mode="after")
    def _celery_needs_a_broker(self) -> Settings:
        if self.job_backend == "celery" and self.effective_celery_broker_url is None:
            raise ValueError(
                "EXOTUNE_JOB_BACKEND=celery needs a broker: set EXOTUNE_REDIS_URL "
                "(e.g. redis://127.0.0.1:6379/0) or EXOTUNE_CELERY_BROKER_URL"
            )
        return self

    @property
    def effective_celery_broker_url(self) -> str | None:
        """The Celery broker: ``celery_broker_url``, else ``redis_url``."""
        return self.celery_broker_url or self.redis_url

    @property
    def effective_celery_result_backend(self) -> str | None:
        """The Celery result backend: ``celery_result_backend``, else ``redis_url``."""
        return self.celery_result_backend or self.redis_url

    @model_validator(mode="after")
    def _absolute_data_dir(self) -> Settings:
        self.data_dir = self.data_dir.expanduser().resolve()
        return self

    @property
    def job_heartbeat_s(self) -> float:
        """How often a running job stamps its heartbeat: a quarter of ``job_stale_s``."""
        return self.job_stale_s / 4

    @property
    def effective_database_url(self) -> str:
        """The database URL in use (the embedded SQLite file unless configured)."""
        return self.database_url or f"sqlite:///{self.data_dir / 'exotune.db'}"

    @property
    def is_embedded(self) -> bool:
        """True for the embedded default (SQLite in the data directory)."""
        return self.database_url is None

    # Device channel (docs/device-channel.md)
    signing_key_file: Path | None = Field(
        default=None,
        description="Ed25519 private key (PEM) that signs threshold documents; default: "
        "signing-key.pem in data_dir, generated (mode 0600) on first start if absent.",
    )
    twin_watch_s: float = Field(
        default=1.0,
        gt=0,
        le=60,
        description="How often each API process reads the audit log for changes of what "
        "devices are served that it was not told of (the command line, another process "
        "without Redis): such a change reaches the devices within about this long.",
    )
    twin_cache_max_age_s: float = Field(
        default=60.0,
        gt=0,
        le=3600,
        description="A device's twin kept in memory is read from the database again after "
        "this long even if no change was heard of (a change made outside the audit log).",
    )
    mqtt_url: str | None = Field(
        default=None,
        description="MQTT broker for pushing desired device state, mqtt://[user:pass@]host[:port] "
        "(or mqtts://); unset: devices long-poll only.",
    )

    mqtt_accept_reports: bool = Field(
        default=False,
        description="Store device reports published on exotune/devices/<serial>/reported. "
        "Turn on only when the broker authenticates devices and its ACL lets each write "
        "its own topic alone (deploy/mosquitto); else anyone could report for any device.",
    )

    mqtt_accept_chunks: bool = Field(
        default=False,
        description="Store sample chunks devices publish on exotune/devices/<serial>/chunks/"
        "<trial_id>/<seq> (a shared subscription: several API processes split them) and "
        "acknowledge each on exotune/devices/<serial>/acks. As for reports, turn on only when "
        "the broker authenticates devices and its ACL lets each write its own topics alone.",
    )

    mqtt_share_group: str = Field(
        default="exotune",
        description="The shared subscription's group ($share/<group>/…): the API processes of "
        "one deployment share one group, and each chunk goes to one of them.",
        pattern=r"^[A-Za-z0-9_.-]{1,64}$",
    )

    @field_validator("mqtt_url")
    @classmethod
    def _mqtt_scheme(cls, value: str | None) -> str | None:
        if value is not None and not value.startswith(("mqtt://", "mqtts://")):
            raise ValueError("EXOTUNE_MQTT_URL must be an mqtt:// or mqtts:// URL")
        return value

    @property
    def effective_signing_key_file(self) -> Path:
        """The signing key's path (``signing-key.pem`` in the data directory unless configured)."""
        if self.signing_key_file is None:
            return self.data_dir / "signing-key.pem"
        return self.signing_key_file.expanduser().resolve()


def _split_list(value: str) -> list[str]:
    """The non-empty items of a comma-separated setting."""
    return [item.strip() for item in value.split(",") if item.strip()]
