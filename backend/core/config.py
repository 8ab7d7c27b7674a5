"""All CrowdGrasp configuration, in one place.

Every value can be set with an environment variable ``CROWDGRASP_<NAME>`` (or a ``.env`` file).
Paths that are not given explicitly are derived from ``data_dir`` so that every command of one
install (server, worker, bridge, CLI) sees the same database, blobs and embedded broker.
"""

from __future__ import annotations

import secrets
from functools import lru_cache
from pathlib import Path

from pydantic import Field, computed_field
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="CROWDGRASP_", env_file=".env", extra="ignore")

    data_dir: Path = Field(Path("./var"), description="Holds the SQLite database, blobs and embedded broker.")
    database_url: str | None = Field(None, description="SQLAlchemy URL; default SQLite in data_dir.")
    broker_url: str | None = Field(None, description="Celery broker; default kombu's SQLite transport in data_dir.")
    result_backend: str | None = Field(None, description="Celery result backend; default SQLite in data_dir.")
    blob_dir: Path | None = Field(None, description="Content-addressed point-cloud store; default data_dir/blobs.")
    secret_key: str | None = Field(None, description="Signs session tokens; generated once into data_dir when unset.")

    api_prefix: str = "/api/v1"
    public_url: str = "http://127.0.0.1:8000"
    frontend_dist: Path = Field(Path(__file__).resolve().parents[2] / "frontend" / "dist")

    session_cookie_name: str = "crowdgrasp_session"
    cookie_secure: bool = False
    auth_token_ttl_minutes: int = 60 * 24 * 7

    login_max_failures_per_account: int = 5
    login_max_attempts_per_ip: int = 30
    login_window_seconds: int = 300

    max_upload_bytes: int = 32 * 1024 * 1024
    max_cloud_points: int = 2_000_000

    min_cloud_points: int = 10
    max_cloud_extent_m: float = 5.0

    queue_offer_seconds: int = Field(90, description="How long a participant at the head of the queue has to begin.")
    unlimited_session_default_minutes: int = Field(10, description="Wait estimate for studies with unlimited sessions.")
    unlimited_session_mac_minutes: int = Field(60, description="Robot access per MAC when a session has no end; re-issued on begin.")
    session_reaper_interval_seconds: float = 1.0
    capture_clock_skew_seconds: int = 5

    points_per_grasp: int = 10
    points_per_placement_hit: int = 5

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

    def signing_key(self) -> str:
        """The token-signing secret: configured, or created once and kept in data_dir."""
        if self.secret_key:
            return self.secret_key
        path = self.data_dir / "secret_key"
        if not path.exists():
            self.data_dir.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(".tmp")
            tmp.write_text(secrets.token_urlsafe(48))
            tmp.replace(path)
        self.secret_key = path.read_text().strip()
        return self.secret_key


@lru_cache
def get_settings() -> Settings:
    return Settings()
