"""All CrowdGrasp configuration, in one place.

Every value can be set with an environment variable ``CROWDGRASP_<NAME>`` (or a ``.env`` file).
Paths that are not given explicitly are derived from ``data_dir`` so that every command of one
install (server, worker, bridge, CLI) sees the same database, blobs and embedded broker.
"""

from __future__ import annotations

import ipaddress
from functools import lru_cache
from pathlib import Path
from typing import Annotated

from pydantic import Field, computed_field, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="CROWDGRASP_", env_file=".env", extra="ignore")

    data_dir: Path = Field(Path("./var"), description="Holds the SQLite database, blobs and embedded broker.")
    database_url: str | None = Field(None, description="SQLAlchemy URL; default SQLite in data_dir.")
    broker_url: str | None = Field(None, description="Celery broker; default kombu's SQLite transport in data_dir.")
    result_backend: str | None = Field(None, description="Celery result backend; default SQLite in data_dir.")
    blob_dir: Path | None = Field(None, description="Content-addressed point-cloud store; default data_dir/blobs.")

    api_prefix: str = Field("/api/v1", description="Where the REST API is mounted.")
    frontend_dist: Path = Field(Path(__file__).resolve().parents[2] / "frontend" / "dist",
                                description="The built frontend served at /.")

    session_cookie_name: str = Field("crowdgrasp_session", description="Name of the HttpOnly login cookie.")
    cookie_secure: bool = Field(False, description="Mark the cookie Secure (set true behind HTTPS).")
    auth_token_ttl_minutes: int = Field(60 * 24 * 7, description="Lifetime of a login (cookie and bearer token).")
    password_hash_time_cost: int = Field(
        3, ge=1, description="argon2id passes over memory per password hash (RFC 9106's second recommended setting: "
                             "3). With the memory cost it sets what a login or registration costs: about 0.1-0.2 s "
                             "of one core. Stored hashes keep their own parameters, so a change applies to new ones.")
    password_hash_memory_kib: int = Field(
        65536, ge=32, description="argon2id memory per password hash, in KiB (64 MiB, RFC 9106's second recommended "
                                  "setting; at least 32: 8 for each of its 4 lanes).")
    login_cache_seconds: float = Field(
        300.0, ge=0, description="How long (at most) an API process keeps a checked login in memory, so that a "
                                 "request costs no login query (0: never). It bounds nothing that matters: any "
                                 "change to an account or a login clears every process's cache at once, and a "
                                 "process that lost its change feed clears its own (backend/core/login_cache.py).")

    study_view_cache_seconds: float = Field(
        2.0, ge=0, description="How long an API process keeps the study list and study pages that every "
                               "participant sees (0: never). A change to a study or condition, from any process, "
                               "clears them at once; this bounds only a study that has just ended staying listed.")

    login_max_failures_per_account: int = Field(
        5, ge=1, description="Failed logins for one account from one client address within the window before that "
                             "address gets 429 for that account (the owner, logging in from elsewhere, is not "
                             "locked out).")
    login_max_attempts_per_ip: int = Field(30, ge=1, description="Login attempts per client address within the window "
                                                                 "before 429.")
    login_window_seconds: int = Field(300, ge=1, description="The login rate-limit window.")
    guest_max_per_ip: int = Field(20, ge=1, description="Guest accounts one client address may start within the guest "
                                                        "window before 429 (a lab behind one NAT shares an address).")
    guest_window_seconds: int = Field(600, ge=1, description="The guest rate-limit window.")

    trusted_proxies: Annotated[list[str], NoDecode] = Field(
        [], description="Reverse proxies whose X-Forwarded-For and X-Forwarded-Proto are believed: addresses or "
                        "networks, comma-separated (127.0.0.1,10.0.0.0/8). Default none: the client address is the "
                        "connection's peer. From a trusted peer the client is the rightmost address of "
                        "X-Forwarded-For that is not itself a trusted proxy (docs/deploy.md).")
    allowed_origins: Annotated[list[str], NoDecode] = Field(
        [], description="Origins (scheme://host[:port], comma-separated) besides the app's own whose pages may send "
                        "changes with the login cookie; any other page's are refused 403.")
    hsts_seconds: int = Field(31_536_000, ge=0, description="Strict-Transport-Security max-age sent with every answer "
                                                            "served over HTTPS (0: none).")

    max_upload_bytes: int = Field(32 * 1024 * 1024, description="Largest accepted cloud upload (413 above).")
    max_cloud_points: int = Field(2_000_000, description="Most points accepted in one cloud.")
    min_cloud_points: int = Field(10, description="Fewest points accepted in one cloud.")
    max_cloud_extent_m: float = Field(5.0, description="Widest accepted cloud, in metres (catches millimetres).")
    max_cloud_decoded_bytes: int = Field(
        256 * 1024 * 1024, ge=1, description="Most bytes a compressed cloud (PCD binary_compressed) may decompress to; "
                                             "its header must say so before anything is decompressed (422 above).")
    guest_upload_max_bytes: int = Field(
        256 * 1024 * 1024, ge=0, description="Most bytes of clouds one guest account may upload in all (recognitions), "
                                             "refused or not; beyond it uploads answer 403 until the guest registers.")
    max_dataset_rows: int = Field(100_000, ge=1, description="Most rows a dataset folder's manifest.csv may hold (import).")

    queue_offer_seconds: int = Field(90, description="How long a participant at the head of the queue has to begin.")
    unlimited_session_default_minutes: int = Field(10, description="Wait estimate for studies with unlimited sessions.")
    unlimited_session_mac_minutes: int = Field(60, description="Robot access per MAC when a session has no end; re-issued on begin.")
    session_reaper_interval_seconds: float = Field(1.0, description="How often the server ends sessions whose time is up.")
    capture_clock_skew_seconds: int = Field(5, description="Tolerance between a robot's and the server's clocks.")

    recognition_timeout_seconds: float = Field(30.0, description="How long POST /recognitions waits for a worker.")
    broker_visibility_timeout_seconds: float = Field(
        1800.0, gt=0, description="Redis broker: a task a worker took but never acknowledged (the worker died) goes "
                                  "back to the queue after this long. Keep it above the longest task (a model build's "
                                  "label): a task still running past it is delivered twice (stored once).")
    recognition_max_in_flight: int = Field(4, ge=1, description="Recognitions one API process waits on at once; "
                                                                "more answer 503 with Retry-After at once.")

    # Capacity of one API process. Every admitted request holds at most one pooled connection and one
    # thread at a time, so admitting fewer requests than there are connections means no thread ever
    # waits for a connection held by a request that is itself waiting for a thread.
    db_pool_size: int | None = Field(None, ge=1, description="Pooled database connections per process; "
                                                             "default 20 on SQLite, 10 on PostgreSQL.")
    db_max_overflow: int | None = Field(None, ge=0, description="Extra connections beyond the pool under load; "
                                                                "default 0 on SQLite, 10 on PostgreSQL.")
    db_pool_timeout_seconds: float = Field(5.0, gt=0, description="How long a request waits for a pooled "
                                                                  "connection before it answers 503.")
    web_max_concurrent_requests: int | None = Field(None, ge=1, description="API requests one process serves at "
                                                    "once; default the connections less a reserve of 6.")
    web_admission_wait_seconds: float = Field(5.0, ge=0, description="How long a request beyond that waits for "
                                                                     "its turn before it answers 503.")
    web_threads: int | None = Field(None, ge=1, description="Worker threads for sync routes per process; "
                                                            "default the admitted requests plus 8.")
    web_workers: int = Field(1, ge=1, description="Uvicorn worker processes of crowdgrasp serve.")
    serve_worker_nice: int = Field(10, ge=0, le=19, description="CPU niceness of the Celery worker that crowdgrasp serve "
                                                                "starts beside the API: on one machine, answering "
                                                                "participants comes before builds and recognitions.")
    web_access_log: bool = Field(True, description="Log every request (uvicorn's access log).")
    web_keep_alive_seconds: float = Field(75.0, gt=0, description="How long an idle client connection is kept open "
                                                                  "(uvicorn's --timeout-keep-alive). Longer than a "
                                                                  "reverse proxy's idle keep-alive (nginx: 60 s), so "
                                                                  "the client side closes first: uvicorn's own 5 s "
                                                                  "races a client reusing the connection.")

    points_per_grasp: int = Field(10, description="Score for each successful pickup.")
    points_per_placement_hit: int = Field(5, description="Score for placing the object in the highlighted section.")
    points_wanted_bonus: int = Field(5, description="Bonus for a pickup of an object the database needs most.")
    wanted_objects_max: int = Field(3, description="How many objects are marked wanted at a time.")

    @field_validator("trusted_proxies", mode="before")
    @classmethod
    def _proxy_networks(cls, value: object) -> object:
        entries = _comma_list(value)
        for entry in entries if isinstance(entries, list) else []:
            try:
                ipaddress.ip_network(entry, strict=False)
            except ValueError as exc:
                raise ValueError(f"trusted_proxies: {entry!r} is not an address or network") from exc
        return entries

    @field_validator("allowed_origins", mode="before")
    @classmethod
    def _origins(cls, value: object) -> object:
        entries = _comma_list(value)
        return [e.rstrip("/").lower() for e in entries] if isinstance(entries, list) else entries

    @computed_field  # type: ignore[prop-decorator]
    @property
    def sqlalchemy_url(self) -> str:
        return self.database_url or f"sqlite:///{(self.data_dir / 'crowdgrasp.db').resolve()}"

    @computed_field  # type: ignore[prop-decorator]
    @property
    def celery_broker_url(self) -> str:
        return self.broker_url or f"sqla+sqlite:///{(self.data_dir / 'celery-broker.db').resolve()}"

    @computed_field  # type: ignore[prop-decorator]
    @property
    def celery_result_backend(self) -> str:
        return self.result_backend or f"db+sqlite:///{(self.data_dir / 'celery-results.db').resolve()}"

    @computed_field  # type: ignore[prop-decorator]
    @property
    def blob_root(self) -> Path:
        return (self.blob_dir or self.data_dir / "blobs").resolve()

    @property
    def upload_root(self) -> Path:
        """Recognition uploads while a worker reads them (beside the blobs: every worker sees them)."""
        return self.blob_root / "uploads"

    @property
    def is_sqlite(self) -> bool:
        return self.sqlalchemy_url.startswith("sqlite")

    @property
    def pool_size(self) -> int:
        return self.db_pool_size or (20 if self.is_sqlite else 10)

    @property
    def pool_overflow(self) -> int:
        if self.db_max_overflow is not None:
            return self.db_max_overflow
        return 0 if self.is_sqlite else 10

    @property
    def admitted_requests(self) -> int:
        """Requests served at once: the connections less a reserve for the session reaper, queue
        streams and recognitions' checks, which take connections outside the admission limit."""
        return self.web_max_concurrent_requests or max(1, self.pool_size + self.pool_overflow - 6)

    @property
    def request_threads(self) -> int:
        return self.web_threads or self.admitted_requests + 8


def _comma_list(value: object) -> object:
    """A list setting from the environment is comma-separated text; in code it may be a list already."""
    if isinstance(value, str):
        return [item.strip() for item in value.split(",") if item.strip()]
    return value


@lru_cache
def get_settings() -> Settings:
    return Settings()
