"""`dasip suggestions ...`: a project's suggester from the shell (thin over app.services.suggestions and
app.services.difficulty_suggestions; the web page and the API do the same).

    dasip suggestions attach --project P --artifact ART [--display after] [--order uncertainty] [--inline]
    dasip suggestions import-difficulty --project P LABELS.json|LABELS.csv [--map C+=P,C-=C] [--display before]
    dasip suggestions refresh --project P [--inline]     recompute the artifact's suggestions (a suggest job)
    dasip suggestions show --project P [--limit 20] [--order uncertainty|margin|frame]
    dasip suggestions export --project P --out FILE.csv
    dasip suggestions detach --project P
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import typer

from app.cli.groups import CliError, check_output_file, database, suggestions
from app.core.config import Settings, get_settings
from app.core.db import Database
from app.models import SuggestionSource
from app.services import difficulty_suggestions as difficulty_service
from app.services import suggestions as suggestion_service
from app.services.projects import get_project

# app.jobs (huey, redis) is imported inside the commands that submit a job: `dasip --help` does not need it.

DISPLAY_HELP = "after (the default: once they voted), before (anchors them) or hidden"
ORDER_HELP = "queue order: breadth-first, uncertainty or margin"


def _state(db: Database, project: str) -> dict[str, Any]:
    with db.read() as session:
        return suggestion_service.suggester_dict(session, get_project(session, project))


def _what(state: dict[str, Any]) -> str:
    """The suggester in a few words: its artifact, or the difficulty file, or none."""
    if state["source"] == SuggestionSource.difficulty.value and state.get("difficulty"):
        d = state["difficulty"]  # a CSV file names neither its env nor its triples
        known = [f"env {d['env']}"] if d["env"] else []
        known += [f"{d['cheap']} vs {d['costly']}"] if d["cheap"] and d["costly"] else []
        return f"the policy's difficulty labels of {d['file'] or 'a file'}" + (f" ({', '.join(known)})" if known else "")
    art = state["artifact"]
    return "none" if art is None else f"artifact {art['id']} ({art['kind']}, {art['name']})"


def _compute(db: Database, settings: Settings, project: str, artifact: str, inline: bool, quiet: bool) -> None:
    """The artifact's suggestions: here with --inline, else a suggest job for a worker."""
    if inline:
        tell = None if quiet else (lambda f, m: typer.echo(f"  {100 * f:5.1f}%  {m}", err=True))
        done = suggestion_service.compute_suggestions(db, settings, project, artifact, progress=tell)
        if not done["written"]:
            raise CliError(f"project {project}: the suggester changed while computing; nothing written")
        typer.echo(f"{done['frames']} suggestions of {artifact} for project {done['project']} (mean confidence "
                   f"{done['mean_confidence']}, {_counts(done['by_label'])})")
        return
    from app.jobs import active_learning, service

    job_id = active_learning.refresh(db, settings, project, owner_id=None)
    job = service.get_job(db, job_id, log_after=None)
    typer.echo(f"job {job_id} queued on the {job['queue']} queue (suggest): follow it on /jobs/{job_id}")
    if not any(w["alive"] and job["queue"] in w["queues"] for w in service.workers(db, settings)):
        typer.echo(f"note: no worker is listening on the {job['queue']} queue now; start `dasip serve` or "
                   f"`dasip worker`, or use --inline", err=True)


def _counts(by_label: dict[str, int]) -> str:
    return " ".join(f"{k}={v}" for k, v in by_label.items()) or "no labels"


@suggestions.command("attach")
def attach_cmd(
    project: str = typer.Option(..., "--project"),
    artifact: str = typer.Option(..., "--artifact", help="artifact id (art-...) naming exactly the project's labels"),
    display: str = typer.Option(None, "--display", help=f"when annotators see it: {DISPLAY_HELP}"),
    order: str = typer.Option(None, "--order", help=ORDER_HELP),
    inline: bool = typer.Option(False, "--inline", help="compute the suggestions here (no worker needed)"),
    quiet: bool = typer.Option(False, "--quiet", help="no progress output"),
) -> None:
    """Make a classifier artifact the project's suggester and compute its label for every frame."""
    settings = get_settings()
    with database() as db:
        _row, changed = suggestion_service.update_suggester(db, settings, project, None, artifact=artifact,
                                                            display=display, queue_order=order)
        if not changed:
            typer.echo(f"{artifact} is the suggester of project {project} already "
                       "(`dasip suggestions refresh` recomputes its suggestions)")
            return
        _compute(db, settings, project, artifact, inline, quiet)


@suggestions.command("refresh")
def refresh_cmd(
    project: str = typer.Option(..., "--project"),
    inline: bool = typer.Option(False, "--inline", help="compute the suggestions here (no worker needed)"),
    quiet: bool = typer.Option(False, "--quiet", help="no progress output"),
) -> None:
    """Compute every frame's suggestion again with the project's suggester artifact."""
    settings = get_settings()
    with database() as db:
        state = _state(db, project)
        if state["source"] == SuggestionSource.difficulty.value:
            raise CliError(f"project {project} suggests from {_what(state)}, which no job computes: import the "
                           "labels file again (dasip suggestions import-difficulty) to change them")
        if state["artifact"] is None:
            raise CliError(f"project {project} has no suggester artifact "
                           f"(dasip suggestions attach --project {project} --artifact ART)")
        _compute(db, settings, project, state["artifact"]["id"], inline, quiet)


def parse_map(text: str | None) -> dict[str, str] | None:
    if not text:
        return None
    out = {}
    for item in text.replace(" ", ",").split(","):
        if not item:
            continue
        key, sep, letter = item.partition("=")
        if not sep or not key or not letter:
            raise CliError(f"--map {text!r}: expected KEY=LETTER[,KEY=LETTER...], e.g. C+=P,C-=C")
        out[key.upper()] = letter.upper()
    return out


@suggestions.command("import-difficulty")
def import_difficulty_cmd(
    file: Path = typer.Argument(..., help="labels file of `dasip difficulty label`: OUT.json or OUT.csv"),
    project: str = typer.Option(..., "--project"),
    map_text: str = typer.Option(None, "--map", help="file key -> project letter (keys: L, H, or a phase_budget "
                                 "such as C+); default L=L,H=H"),
    display: str = typer.Option(None, "--display", help=f"when annotators see it: {DISPLAY_HELP}"),
) -> None:
    """Make the policy's difficulty labels the project's suggester: rows matched to frames by episode and step,
    confidence = the share of the replayed seeds that agree; an attached artifact is detached."""
    import_difficulty_file(file, project, parse_map(map_text), display)


def import_difficulty_file(file: Path, project: str, mapping: dict[str, str] | None, display: str | None) -> None:
    """Read a labels file and make it the project's suggester; prints what matched (also `dasip difficulty label
    --project`, right after it wrote the file)."""
    from policy.runtime.difficulty import read_labels

    try:
        doc = read_labels(file)
    except (ValueError, csv.Error) as exc:  # DifficultyError is a ValueError; so is a file that is not UTF-8
        raise CliError(str(exc) if str(file) in str(exc) else f"{file}: {exc}") from None
    with database() as db:
        r = difficulty_service.import_difficulty(db, project, doc, user_id=None, file_name=file.name,
                                                 mapping=mapping, display=display)
    unmapped = f", {r['unmapped']} not mapped" if r["unmapped"] else ""
    typer.echo(f"{file.name}: {r['matched']} of {r['rows']} rows matched a frame of project {r['project']} "
               f"({r['unmatched']} did not{unmapped}); {r['written']} of {r['frames']} frames suggest the policy's "
               f"difficulty label ({_counts(r['by_label'])}, mean confidence {r['mean_confidence']})")


def _table(rows: list[list[str]]) -> str:
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in rows)


@suggestions.command("show")
def show_cmd(
    project: str = typer.Option(..., "--project"),
    limit: int = typer.Option(20, "--limit", min=1, max=100_000, help="rows to show"),
    order: str = typer.Option("uncertainty", "--order", help="uncertainty (lowest confidence first), margin "
                              "(smallest margin first) or frame"),
) -> None:
    """The suggester, then its least certain frames: frame, episode, step, suggestion, confidence, votes."""
    with database() as db:
        t = suggestion_service.suggestion_table(db, project, limit=limit, order=order)
    typer.echo(f"project {t['project']}: suggester {_what(t)}; display {t['display']}, queue order "
               f"{t['queue_order']}; {t['suggestions']} of {t['frames']} frames have a suggestion")
    if not t["rows"]:
        return
    lines = [["frame", "episode", "step", "suggestion", "confidence", "margin", "votes", "consensus"]]
    for r in t["rows"]:
        consensus = r["consensus"] or ("in review" if r["consensus_status"] == "review" else "-")
        lines.append([str(r["frame_id"]), r["episode"], str(r["step"]), r["label"], f"{r['confidence']:.3f}",
                      f"{r['margin']:.3f}", f"{r['votes']}/{r['k']}", consensus])
    typer.echo(_table(lines))


@suggestions.command("export")
def export_cmd(
    project: str = typer.Option(..., "--project"),
    out: Path = typer.Option(..., "--out", help="CSV file: one row per frame with a suggestion"),
) -> None:
    """Every suggestion of the project's suggester as CSV (frame order, p_<letter> per label, votes, consensus)."""
    check_output_file(out, "--out")
    with database() as db:
        done = suggestion_service.export_suggestions(db, project, out)
    typer.echo(f"{done['count']} suggestions ({_what(done)}) -> {done['path']}")


@suggestions.command("detach")
def detach_cmd(project: str = typer.Option(..., "--project")) -> None:
    """Detach the project's suggester (an artifact or the difficulty labels); its suggestions are removed."""
    settings = get_settings()
    with database() as db:
        state = _state(db, project)
        if state["source"] == SuggestionSource.difficulty.value:
            difficulty_service.remove_difficulty(db, project, user_id=None)
        elif state["artifact"] is not None:
            suggestion_service.update_suggester(db, settings, project, None, artifact=None)
        else:
            typer.echo(f"project {project} has no suggester: nothing to detach")
            return
    typer.echo(f"detached {_what(state)} from project {project} ({state['suggestions']} suggestions removed)")
