"""`dasip suggestions ...`: attach an artifact (computed here with --inline, or a queued suggest job), show the
least certain frames, export them as CSV, import the policy's difficulty labels (JSON or CSV), detach; bad input
is one `error: ...` line and exit 2."""

from __future__ import annotations

import csv
from collections.abc import Iterator
from pathlib import Path

import pytest
from sqlmodel import select
from typer.testing import CliRunner

from app.core.config import Settings, reset_settings_cache
from app.core.db import Database
from app.models import Job
from app.services import projects
from app.services.artifacts import import_artifact
from app.services.imports import import_path
from policy.runtime.difficulty import write_labels
from tests.support.cli import assert_one_line, run_main
from tests.support.difficulty import toy_labels

ROOT = Path(__file__).resolve().parents[2]
PUSHT_CNN = ROOT / "checkpoints" / "pusht_cnn"  # classes I N C E


@pytest.fixture
def cli_env(settings: Settings, monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """The `dasip` commands on this test's data dir and database."""
    monkeypatch.setenv("DASIP_DATA_DIR", str(settings.data_dir))
    monkeypatch.setenv("DASIP_DATABASE_URL", settings.database_url)
    monkeypatch.setenv("DASIP_QUEUE_URL", settings.queue_url)
    reset_settings_cache()
    yield
    reset_settings_cache()


@pytest.fixture
def two_projects(db: Database, settings: Settings, toy_store: Path) -> str:
    """"ince" (the committed CNN's labels I N C E) and "lh" (L, H), each the toy store's 18 frames; the artifact id."""
    for name, letters in (("ince", "INCE"), ("lh", "LH")):
        projects.create_project(db, name, labels=[{"letter": x} for x in letters], k=3)
        import_path(db, settings, name, toy_store, every=5, adaptive=False)
    return import_artifact(db, settings, PUSHT_CNN, name="pusht cnn")["id"]


def dasip(*args: str) -> str:
    from app.cli import root

    r = CliRunner().invoke(root, list(args))
    assert r.exit_code == 0, (args, r.output, r.exception)
    return r.output


def _table(out: str) -> list[list[str]]:
    """The rows under the `frame episode step ...` header of `show`."""
    lines = out.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("frame "))
    return [line.split() for line in lines[start + 1:] if line.strip()]


def test_attach_show_export_refresh_detach(db, two_projects, cli_env, tmp_path) -> None:  # type: ignore[no-untyped-def]
    art = two_projects
    assert "suggester none" in dasip("suggestions", "show", "--project", "ince")
    out = dasip("suggestions", "attach", "--project", "ince", "--artifact", art, "--inline", "--quiet",
                "--display", "before")
    assert out.startswith(f"18 suggestions of {art} for project ince")
    out = dasip("suggestions", "show", "--project", "ince", "--limit", "5")
    assert f"suggester artifact {art}" in out and "display before" in out and "18 of 18 frames" in out
    rows = _table(out)
    assert len(rows) == 5 and all(r[3] in "INCE" and r[6] == "0/3" and r[7] == "-" for r in rows)
    confidence = [float(r[4]) for r in rows]
    assert confidence == sorted(confidence)  # least confident first
    margins = [float(r[5]) for r in _table(dasip("suggestions", "show", "--project", "ince", "--order", "margin"))]
    assert margins == sorted(margins) and len(margins) == 18  # all of them: fewer than --limit's 20
    frame_order = _table(dasip("suggestions", "show", "--project", "ince", "--order", "frame", "--limit", "3"))
    assert [(r[1], r[2]) for r in frame_order] == [("toy-store/ep0000", "0"), ("toy-store/ep0000", "5"),
                                                     ("toy-store/ep0000", "10")]
    assert "is the suggester of project ince already" in dasip(
        "suggestions", "attach", "--project", "ince", "--artifact", art)

    out_csv = tmp_path / "out" / "suggestions.csv"
    assert f"18 suggestions (artifact {art}" in dasip("suggestions", "export", "--project", "ince", "--out", str(out_csv))
    with open(out_csv, newline="") as f:
        exported = list(csv.DictReader(f))
    assert len(exported) == 18 and [p.name for p in out_csv.parent.iterdir()] == ["suggestions.csv"]
    first = exported[0]
    assert (first["episode"], first["step"], first["source"], first["artifact_id"]) == ("toy-store/ep0000", "0",
                                                                                         "artifact", art)
    assert sum(float(first[f"p_{x}"]) for x in "INCE") == pytest.approx(1.0, abs=1e-3)
    assert first["votes"] == "0" and first["k"] == "3" and first["consensus_status"] == "open"

    out = dasip("suggestions", "refresh", "--project", "ince")
    assert "queued on the cpu queue (suggest)" in out
    with db.read() as session:
        assert [j.kind for j in session.exec(select(Job)).all()] == ["suggest"]
    assert f"detached artifact {art}" in dasip("suggestions", "detach", "--project", "ince")
    assert "suggester none" in dasip("suggestions", "show", "--project", "ince")
    assert "nothing to detach" in dasip("suggestions", "detach", "--project", "ince")


def test_import_difficulty_json_and_csv(db, two_projects, cli_env, tmp_path) -> None:  # type: ignore[no-untyped-def]
    json_path, csv_path = write_labels(toy_labels(), tmp_path / "labels")
    out = dasip("suggestions", "import-difficulty", "--project", "lh", str(json_path), "--display", "hidden")
    assert out.strip() == ("labels.json: 18 of 80 rows matched a frame of project lh (62 did not); 18 of 18 frames "
                           "suggest the policy's difficulty label (H=6 L=12, mean confidence 0.8333)")  # steps 15, 25, 30: 0.5
    out = dasip("suggestions", "show", "--project", "lh", "--limit", "40")
    assert "the policy's difficulty labels of labels.json (env toy, 1:euler:ode vs 25:euler:ode:euler)" in out
    assert "display hidden" in out
    rows = _table(out)
    assert len(rows) == 18 and {r[3] for r in rows} == {"L", "H"} and rows[0][4] == "0.500"
    assert "difficulty" in dasip("suggestions", "export", "--project", "lh", "--out", str(tmp_path / "lh.csv"))
    with open(tmp_path / "lh.csv", newline="") as f:
        assert {r["source"] for r in csv.DictReader(f)} == {"difficulty"}
    out = dasip("suggestions", "import-difficulty", "--project", "lh", str(csv_path))
    assert out.startswith("labels.csv: 18 of 80 rows matched")
    # on the phase project, only with a map; C+ -> C leaves the other rows unmapped
    out = dasip("suggestions", "import-difficulty", "--project", "ince", str(json_path), "--map", "c+=c")
    assert "(62 did not, 12 not mapped); 6 of 18 frames" in out
    assert dasip("suggestions", "detach", "--project", "lh").strip() == (
        "detached the policy's difficulty labels of labels.csv from project lh (18 suggestions removed)")


def test_difficulty_label_imports_into_a_project(db, two_projects, cli_env, tmp_path, monkeypatch,
                                                 capsys) -> None:  # type: ignore[no-untyped-def]
    """`dasip difficulty label --project P`: the labels written, then P's suggester, in one command. The replays
    are tests/policy/runtime/test_difficulty.py's; here the measurement is the toy store's labels document."""
    from policy.runtime import difficulty

    measured: list[str] = []
    monkeypatch.setattr(difficulty, "measure_difficulty", lambda *a, **k: measured.append("run") or toy_labels())
    label = ["difficulty", "label", "--ckpt", str(tmp_path / "ckpt"), "--store", str(tmp_path / "rec"), "--quiet"]
    out = dasip(*label, "--out", str(tmp_path / "labels"), "--project", "lh", "--display", "hidden")
    assert out.splitlines()[-1] == ("labels.json: 18 of 80 rows matched a frame of project lh (62 did not); 18 of "
                                    "18 frames suggest the policy's difficulty label (H=6 L=12, mean confidence "
                                    "0.8333)")
    show = dasip("suggestions", "show", "--project", "lh")
    assert "the policy's difficulty labels of labels.json" in show and "display hidden" in show
    assert "suggest the policy's difficulty label" in dasip(*label, "--out", str(tmp_path / "ince"), "--project",
                                                              "ince", "--map", "c+=c")
    # refused before any replay: an unknown project, a map or display the import cannot use, or no project
    for extra, fragment in ((["--project", "nope"], "no project named 'nope'"),
                            (["--project", "ince"], "the difficulty labels are L and H"),
                            (["--project", "lh", "--map", "c+=q"], "not one of the project's letters"),
                            (["--project", "lh", "--display", "sometimes"], "display: 'sometimes'"),
                            (["--map", "c+=c"], "give --project too")):
        code, err = run_main(monkeypatch, capsys, *label, "--out", str(tmp_path / "refused"), *extra)
        assert code == 2, (extra, err)
        assert_one_line(err, fragment)
    assert len(measured) == 2 and not (tmp_path / "refused.json").exists()


def test_bad_input_is_one_line_and_exit_2(db, two_projects, cli_env, tmp_path, monkeypatch, capsys) -> None:  # type: ignore[no-untyped-def]
    json_path, _ = write_labels(toy_labels(), tmp_path / "labels")
    pusht, _ = write_labels(toy_labels(env="pusht"), tmp_path / "pusht")
    not_utf8 = tmp_path / "bad.csv"
    not_utf8.write_bytes(b"\xff\xfe\x00garbage")
    cases = [
        (["show", "--project", "nope"], "no project named 'nope'"),
        (["show", "--project", "ince", "--order", "random"], "order: 'random' is not one of"),
        (["attach", "--project", "ince", "--artifact", "../etc"], "not an artifact id"),
        (["attach", "--project", "lh", "--artifact", two_projects], "exactly the project's labels"),
        (["attach", "--project", "ince", "--artifact", two_projects, "--display", "sometimes"], "display"),
        (["refresh", "--project", "ince"], "has no suggester artifact"),
        (["import-difficulty", "--project", "lh", str(tmp_path / "missing.json")], "no such labels file"),
        (["import-difficulty", "--project", "lh", str(not_utf8)], "bad.csv"),
        (["import-difficulty", "--project", "lh", str(pusht)], "measured on env 'pusht'"),
        (["import-difficulty", "--project", "ince", str(json_path)], "the difficulty labels are L and H"),
        (["import-difficulty", "--project", "ince", str(json_path), "--map", "C+"], "expected KEY=LETTER"),
        (["export", "--project", "ince", "--out", str(tmp_path)], "is a folder"),
    ]
    for args, fragment in cases:
        code, err = run_main(monkeypatch, capsys, "suggestions", *args)
        assert code == 2, (args, err)
        assert_one_line(err, fragment)
    dasip("suggestions", "import-difficulty", "--project", "lh", str(json_path))
    code, err = run_main(monkeypatch, capsys, "suggestions", "refresh", "--project", "lh")
    assert code == 2
    assert_one_line(err, "the policy's difficulty labels of labels.json", "import the labels file again")
