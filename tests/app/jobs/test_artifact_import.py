"""`dasip artifact import`: a committed artifact (checkpoints/lift_cnn) joins the registry, verified and copied;
bad folders are one-line errors that leave nothing behind."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from app.cli import root
from app.cli.groups import CliError
from app.core.config import Settings, get_settings
from app.core.db import Database
from app.services import artifacts as artifact_service
from tests.support.app import client_for, make_user
from tests.support.paths import ROOT


def _cli(settings: Settings, *args: str):  # type: ignore[no-untyped-def]
    get_settings.cache_clear()  # the CLI reads its settings from the environment given here, not a cached copy
    try:
        return CliRunner().invoke(root, ["artifact", *args], env={"DASIP_DATA_DIR": str(settings.data_dir),
                                                                "DASIP_DATABASE_URL": settings.database_url})
    finally:
        get_settings.cache_clear()


def test_import_registers_a_verified_copy_the_api_lists(settings: Settings, db: Database, app) -> None:  # type: ignore[no-untyped-def]
    result = _cli(settings, "import", str(ROOT / "checkpoints" / "lift_cnn"), "--name", "lift cnn (repo)")
    assert result.exit_code == 0, result.output
    art_id = result.output.split()[0]
    folder = settings.artifacts_dir / art_id
    assert (folder / "manifest.json").is_file() and (ROOT / "checkpoints" / "lift_cnn" / "manifest.json").is_file()
    listed = client_for(app, make_user(db, "rita", "researcher")).get("/api/artifacts").json()
    assert [a["id"] for a in listed] == [art_id] and listed[0]["name"] == "lift cnn (repo)"
    assert listed[0]["classes"] == ["I", "N", "G", "E"]
    assert art_id in _cli(settings, "list").output


@pytest.mark.parametrize("bad", ["checkpoints/lift_lowdim", "README.md", "no/such/folder"])
def test_bad_folders_are_refused_and_leave_nothing(settings: Settings, db: Database, bad: str) -> None:
    result = _cli(settings, "import", str(ROOT / bad))
    assert isinstance(result.exception, CliError), result.output
    assert artifact_service.list_artifacts(db) == []
    assert not settings.artifacts_dir.exists() or list(settings.artifacts_dir.iterdir()) == []
