"""A journal of finished calibration runs, so that an interrupted calibration resumes where it stopped.

A calibration is a sequence of whole validation runs (minutes each; an hour or more in all) whose path is
fixed by their results: the same configuration on the same seeds gives the same runs, in the same order. The
journal is a JSON-lines file: the first line is the configuration's fingerprint, every further line one
finished run (its key: the mapping and the success count it needed; its result). A rerun with the same
fingerprint replays the recorded runs instead of running them; any other fingerprint starts the file afresh
(the old one is kept beside it as ``.stale``). A line cut short by a kill is ignored, and each line is flushed
and fsynced before the next run starts, so at most the run in progress is lost.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

FORMAT = "dasip-calibration-journal"


def run_key(mapping: Mapping[str, Any], need: int | None) -> str:
    """One run's identity: the label -> triple mapping it ran and the successes it needed (None: all episodes)."""
    return json.dumps({"mapping": {k: str(v) for k, v in sorted(mapping.items())}, "need": need}, sort_keys=True)


def tensor_digest(state: Mapping[str, Any]) -> str:
    """sha256 over a state dict's names, dtypes and values: the policy's identity, whatever folder it came from."""
    import torch

    h = hashlib.sha256()
    for name, value in sorted(state.items()):
        t = value.detach().cpu().contiguous()
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)}".encode())
        h.update((t.float() if t.dtype == torch.bfloat16 else t).numpy().tobytes())  # numpy has no bfloat16
    return h.hexdigest()


class RunJournal:
    """Replays and records the runs of one calibration configuration (see the module doc)."""

    def __init__(self, path: str | os.PathLike[str], fingerprint: Mapping[str, Any]) -> None:
        self.path = Path(path)
        self.fingerprint = json.loads(json.dumps(dict(fingerprint), sort_keys=True, default=str))
        self.recorded: dict[str, dict[str, Any]] = {}
        self.replayed = 0
        try:
            text = self.path.read_text() if self.path.is_file() else ""
        except UnicodeDecodeError:  # not a journal: set aside below like another configuration's
            text = None
        lines = text.splitlines() if text is not None else []
        header = _parse(lines[0]) if lines else None
        if header == {"format": FORMAT, "fingerprint": self.fingerprint}:
            assert text is not None
            if not text.endswith("\n"):  # a line cut by a kill: drop it, or the next record would extend it
                os.truncate(self.path, len(text[: text.rfind("\n") + 1].encode()))
                lines = lines[:-1]
            for line in lines[1:]:
                entry = _parse(line)
                if (isinstance(entry, dict) and isinstance(entry.get("key"), str)
                        and isinstance(entry.get("result"), dict)):
                    self.recorded[entry["key"]] = entry["result"]
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if text is None or lines:  # another configuration's runs, or not a journal: kept, never replayed
            os.replace(self.path, self.path.with_name(self.path.name + ".stale"))
        self._append({"format": FORMAT, "fingerprint": self.fingerprint})

    def get(self, key: str) -> dict[str, Any] | None:
        result = self.recorded.get(key)
        if result is not None:
            self.replayed += 1
        return result

    def record(self, key: str, result: Mapping[str, Any]) -> None:
        self.recorded[key] = dict(result)
        self._append({"key": key, "result": dict(result)})

    def _append(self, entry: Mapping[str, Any]) -> None:
        with self.path.open("a") as f:
            f.write(json.dumps(entry, sort_keys=True) + "\n")
            f.flush()
            os.fsync(f.fileno())


def _parse(line: str) -> Any:
    try:
        return json.loads(line)
    except json.JSONDecodeError:
        return None
