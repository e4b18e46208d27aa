"""DASIP_REQUEST_THREADS: the threads each server process gives the routes' blocking work, by database when unset."""

from __future__ import annotations

import dataclasses

import anyio.to_thread
import pytest
from starlette.testclient import TestClient

from app.core.config import Settings, SettingsError
from app.main import create_app


def test_the_default_depends_on_the_database(monkeypatch: pytest.MonkeyPatch, tmp_path) -> None:
    monkeypatch.delenv("DASIP_REQUEST_THREADS", raising=False)
    monkeypatch.setenv("DASIP_DATA_DIR", str(tmp_path))
    monkeypatch.setenv("DASIP_DATABASE_URL", f"sqlite:///{tmp_path / 'x.db'}")
    assert Settings.from_env().threads_per_process == 40
    monkeypatch.setenv("DASIP_DATABASE_URL", "postgresql+psycopg://u@h/db")
    assert Settings.from_env().threads_per_process == 8
    monkeypatch.setenv("DASIP_REQUEST_THREADS", "12")
    assert Settings.from_env().threads_per_process == 12
    for bad in ("-1", "lots", "5000"):
        monkeypatch.setenv("DASIP_REQUEST_THREADS", bad)
        with pytest.raises(SettingsError, match="DASIP_REQUEST_THREADS"):
            Settings.from_env()


def test_a_server_process_applies_it(settings: Settings) -> None:
    app = create_app(dataclasses.replace(settings, request_threads=6), run_migrations=False)
    with TestClient(app) as client:  # the lifespan runs on the client's event loop
        tokens = client.portal.call(lambda: anyio.to_thread.current_default_thread_limiter().total_tokens)
    assert tokens == 6
