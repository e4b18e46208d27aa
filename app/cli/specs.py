"""Classifier artifacts named on the command line ('PATH' or 'NAME=PATH'), loaded into the runtime's
ClassifierSpecs (`dasip rollout`, `dasip calibrate` and their local shard processes)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from app.cli.groups import CliError


def _parse_classifier(text: str) -> tuple[str | None, Path]:
    # NAME=PATH names the classifier in the results; a bare PATH is named after its folder
    name, sep, path = text.partition("=")
    if sep and name and os.sep not in name:
        return name, Path(path)
    return None, Path(text)


def classifier_specs(items: list[str]) -> list[Any]:
    """Load artifacts ('PATH' or 'NAME=PATH') into ClassifierSpecs with their manifest mappings."""
    from classifiers.artifact import ArtifactError, load_artifact, read_manifest
    from policy.runtime import ClassifierSpec

    specs: list[ClassifierSpec] = []
    used: set[str] = set()
    for item in items:
        name, path = _parse_classifier(item)
        try:
            manifest = read_manifest(path)
            clf = load_artifact(path)
        except ArtifactError as exc:
            raise CliError(f"--classifier {item}: {exc}") from None
        base = name or path.resolve().name
        name, i = base, 2
        while name in used:
            name, i = f"{base}-{i}", i + 1
        used.add(name)
        specs.append(ClassifierSpec(name, clf, dict(manifest.mapping), source=str(path), kind=manifest.kind,
                                    env=manifest.env,
                                    info={"mapping_version": manifest.mapping_version,
                                          "snapshot": manifest.snapshot}))
    return specs
