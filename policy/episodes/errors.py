"""The one error every reader, writer, importer and exporter of episodes raises for bad input."""

from __future__ import annotations

from pathlib import Path


class EpisodeFormatError(ValueError):
    """Bad episode data: names the file (or folder) and the problem, in one line."""

    def __init__(self, path: str | Path, problem: str) -> None:
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")
