"""Service settings, read from the environment (``EXO_`` prefix) or passed to ``create_app``.

``EXO_DATABASE_URL`` (default: SQLite file under ``EXO_DATA_DIR``), ``EXO_SECRET_KEY`` (required
outside demo mode; refused when missing, short or a known default), ``EXO_DEVICE``,
``EXO_DATA_DIR``, ``EXO_DEMO``, ``EXO_ACCESS_TOKEN_EXPIRE_MINUTES``, ``EXO_CORS_ORIGINS`` (JSON
list, empty = CORS closed), ``EXO_LOGIN_RATE_LIMIT_PER_MINUTE``, ``EXO_PRINCIPAL_CACHE_S`` (how long a
token's user is cached for the hot reads, default 2 s), ``EXO_DB_READ_CONCURRENCY`` (worker
threads the hot reads use at once, default 4).
"""

from __future__ import annotations

import secrets
from pathlib import Path
from typing import Annotated

from pydantic import Field, SecretStr, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

#: Secrets that appear in examples and templates; never accepted outside demo mode.
KNOWN_DEFAULT_SECRETS: frozenset[str] = frozenset(
    {"changethis", "change-me", "changeme", "secret", "default", "password", "exoclinic"}
)
MIN_SECRET_LENGTH = 32


class InsecureSecretError(ValueError):
    """The secret key is missing, short or a known default while not in demo mode."""


class Settings(BaseSettings):
    """Everything the service reads from its environment."""

    model_config = SettingsConfigDict(env_prefix="EXO_", extra="ignore")

    database_url: str = Field(
        default="",
        description="SQLAlchemy URL; sqlite:///... or postgresql+psycopg://... "
        "(empty: SQLite file exoclinic.db under data_dir)",
    )
    secret_key: SecretStr | None = Field(default=None, description="JWT signing key")
    device: str = Field(default="sim", description="which ExoDevice backend runs sessions")
    data_dir: Path = Field(default=Path("data"), description="telemetry, exports, SQLite file")
    demo: bool = Field(default=False, description="demo mode: seeded users, generated secret")
    access_token_expire_minutes: int = Field(default=15, ge=1, le=24 * 60)
    jwt_algorithm: str = "HS256"
    cors_origins: Annotated[list[str], NoDecode] = Field(default_factory=list)
    login_rate_limit_per_minute: int = Field(default=10, ge=1, le=10_000)
    run_migrations: bool = Field(default=True, description="alembic upgrade head on start")
    start_runner: bool = Field(default=True, description="start the session runner on start")
    session_spare: bool = Field(
        default=True,
        description="keep one session's processes started and warmed ahead of the next start"
        " (EXO_SESSION_SPARE): its first live data comes 1–3 s sooner on a busy PC",
    )
    max_body_bytes: int = Field(default=1_048_576, ge=1024)
    db_read_concurrency: int = Field(
        default=4,
        ge=1,
        le=64,
        description="worker threads the hot read routes use at once (FIFO queue beyond)",
    )
    principal_cache_s: float = Field(
        default=2.0,
        ge=0.0,
        le=60.0,
        description="how long a bearer token's user (role, active) is cached for read routes; "
        "changes through this server apply at once, other processes' within this (0: off)",
    )

    @model_validator(mode="before")
    @classmethod
    def _split_origins(cls, values: object) -> object:
        # EXO_CORS_ORIGINS may be a JSON list or a comma-separated string.
        if isinstance(values, dict):
            raw = values.get("cors_origins")
            if isinstance(raw, str):
                text = raw.strip()
                if text.startswith("["):
                    import json

                    values["cors_origins"] = json.loads(text)
                else:
                    values["cors_origins"] = [o.strip() for o in text.split(",") if o.strip()]
        return values

    @model_validator(mode="after")
    def _check_secret(self) -> Settings:
        secret = self.secret_key.get_secret_value() if self.secret_key else ""
        insecure = (
            not secret or secret.lower() in KNOWN_DEFAULT_SECRETS or len(secret) < MIN_SECRET_LENGTH
        )
        if insecure:
            if not self.demo:
                raise InsecureSecretError(
                    "EXO_SECRET_KEY is missing, a known default or shorter than "
                    f"{MIN_SECRET_LENGTH} characters; set it (e.g. `python -c "
                    '"import secrets; print(secrets.token_urlsafe(48))"`) or use --demo'
                )
            # Demo mode: a fresh random key per start (tokens do not survive a restart).
            self.secret_key = SecretStr(secrets.token_urlsafe(48))
        return self

    @property
    def resolved_database_url(self) -> str:
        """The database URL, defaulting to a SQLite file under ``data_dir``."""
        if self.database_url:
            return self.database_url
        return f"sqlite:///{(self.data_dir / 'exoclinic.db').resolve()}"

    @property
    def secret(self) -> str:
        assert self.secret_key is not None  # guaranteed by _check_secret
        return self.secret_key.get_secret_value()


class DatabaseSettings(BaseSettings):
    """Only what the database commands need (no secret): ``exo db upgrade``, ``exo users``."""

    model_config = SettingsConfigDict(env_prefix="EXO_", extra="ignore")

    database_url: str = ""
    data_dir: Path = Path("data")

    @property
    def resolved_database_url(self) -> str:
        if self.database_url:
            return self.database_url
        return f"sqlite:///{(self.data_dir / 'exoclinic.db').resolve()}"


def load_settings(**overrides: object) -> Settings:
    """Settings from the environment, with explicit overrides (CLI flags) on top."""
    return Settings(**overrides)  # type: ignore[arg-type]
