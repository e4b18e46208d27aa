"""Settings from the environment, with defaults that work on an empty machine."""

from __future__ import annotations

import ipaddress
import os
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path


class SettingsError(ValueError):
    """An environment variable holds a value the studio cannot use (the CLI prints it as one line)."""


def _env(name: str, default: str | None = None) -> str | None:
    value = os.environ.get(name)
    return value if value not in (None, "") else default


def _env_int(name: str, default: int, minimum: int, maximum: int | None = None) -> int:
    text = _env(name, str(default))
    try:
        value = int(str(text))
    except ValueError:
        raise SettingsError(f"{name}: {text!r} is not an integer") from None
    if value < minimum or (maximum is not None and value > maximum):
        upper = f" to {maximum}" if maximum is not None else " or more"
        raise SettingsError(f"{name}: {value} is out of range ({minimum}{upper})")
    return value


def _env_list(name: str) -> tuple[str, ...]:
    return tuple(part.strip() for part in str(_env(name, "")).split(",") if part.strip())


def _env_proxies(name: str) -> tuple[str, ...]:
    """Comma-separated IP addresses or networks (127.0.0.1, 10.0.0.0/8); "*" is refused: it trusts anyone."""
    out = _env_list(name)
    for item in out:
        try:
            ipaddress.ip_network(item, strict=False)
        except ValueError:
            raise SettingsError(f"{name}: {item!r} is not an IP address or network") from None
    return out


def _env_origins(name: str) -> tuple[str, ...]:
    out = tuple(o.rstrip("/") for o in _env_list(name))
    for item in out:
        scheme, sep, rest = item.partition("://")
        if scheme not in ("http", "https") or not sep or not rest or "/" in rest:
            raise SettingsError(f"{name}: {item!r} is not an origin like https://studio.example")
    return out


@dataclass(frozen=True)
class Settings:
    data_dir: Path
    database_url: str
    queue_url: str
    admin_password: str | None
    host: str
    port: int
    vlm_path: str | None
    demo: bool
    session_days: int = 14
    login_failures_allowed: int = 10
    login_window_s: int = 15 * 60
    upload_max_bytes: int = 2 * 1024**3  # DASIP_UPLOAD_MAX_BYTES: largest dataset upload (and its unpacked size)
    body_max_bytes: int = 1024**2  # DASIP_BODY_MAX_BYTES: largest request body of every route but the uploads
    # DASIP_TRUSTED_PROXIES: addresses / networks of reverse proxies whose X-Forwarded-For and X-Forwarded-Proto
    # are believed; empty (the default): the TCP peer is the client, forwarded headers are ignored.
    trusted_proxies: tuple[str, ...] = ()
    # DASIP_ORIGINS: origins besides the request's own host that may send a login (e.g. https://studio.example
    # when a proxy rewrites the Host header).
    origins: tuple[str, ...] = ()
    # DASIP_REQUEST_THREADS: threads per server process for the routes' blocking work (database transactions);
    # 0 (the default): 40 on SQLite (anyio's default; its writers queue on a lock anyway), 8 on PostgreSQL,
    # where 40 concurrent transactions per process cost more in contention than they win (docs/results.md).
    request_threads: int = 0
    extra: dict[str, str] = field(default_factory=dict)

    @property
    def frames_dir(self) -> Path:
        return self.data_dir / "frames"

    @property
    def artifacts_dir(self) -> Path:
        return self.data_dir / "artifacts"

    @property
    def datasets_dir(self) -> Path:
        return self.data_dir / "datasets"

    @property
    def jobs_dir(self) -> Path:
        return self.data_dir / "jobs"

    @property
    def uploads_dir(self) -> Path:
        return self.data_dir / "uploads"

    @property
    def is_sqlite(self) -> bool:
        return self.database_url.startswith("sqlite")

    @property
    def threads_per_process(self) -> int:
        return self.request_threads or (40 if self.is_sqlite else 8)

    @classmethod
    def from_env(cls) -> Settings:
        data_dir = Path(_env("DASIP_DATA_DIR", "./dasip-data")).expanduser().resolve()
        database_url = _env("DASIP_DATABASE_URL", f"sqlite:///{data_dir / 'dasip.db'}")
        queue_url = _env("DASIP_QUEUE_URL", f"sqlite:///{data_dir / 'queue.db'}")
        return cls(
            data_dir=data_dir,
            database_url=database_url,
            queue_url=queue_url,
            admin_password=_env("DASIP_ADMIN_PASSWORD"),
            host=_env("DASIP_HOST", "127.0.0.1"),
            port=_env_int("DASIP_PORT", 8000, 1, 65535),
            vlm_path=_env("DASIP_VLM_PATH"),
            demo=_env("DASIP_DEMO", "1") not in ("0", "false", "no"),
            upload_max_bytes=_env_int("DASIP_UPLOAD_MAX_BYTES", 2 * 1024**3, 1),
            body_max_bytes=_env_int("DASIP_BODY_MAX_BYTES", 1024**2, 1024),
            trusted_proxies=_env_proxies("DASIP_TRUSTED_PROXIES"),
            origins=_env_origins("DASIP_ORIGINS"),
            request_threads=_env_int("DASIP_REQUEST_THREADS", 0, 0, 1000),
        )


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    return Settings.from_env()


def reset_settings_cache() -> None:
    """Tests change the environment between apps; forget the cached settings."""
    get_settings.cache_clear()
