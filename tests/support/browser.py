"""The live studio the browser tests drive (tests/browser/conftest.py starts it): its address, data and people."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from app.core.config import Settings

PASSWORD = "browser-test-pw"  # every person of PEOPLE logs in with it
PEOPLE = {
    "admin": "admin", "rita": "researcher", "ann": "annotator", "bob": "annotator", "cleo": "annotator", "dave": "annotator",
}
SIMULATED = ("sim-a", "sim-b", "sim-c")


@dataclass
class Live:
    base_url: str
    data_dir: Path
    log_path: Path
    project: str = "pusht"
    tiny: str = "tiny"
    episodes: list[int] = field(default_factory=list)  # episode ids of `project`, in order
    review_frames: list[int] = field(default_factory=list)  # frames put in review by the fixture
    upload_zip: Path | None = None  # a zipped one-episode episode store, for the import page
    tiny_store: Path | None = None  # that episode store itself, for tests that import it into their own project
    settings: Settings | None = None  # the server's: a test may start a job worker on them

    def log_tail(self, n: int = 40) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return ""
