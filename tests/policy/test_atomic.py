"""The atomic-write helper of each package (policy, classifiers and app each keep one, the libraries share no
code): a write that fails leaves the old file or folder and no temporary; one that succeeds replaces it whole."""

from __future__ import annotations

from pathlib import Path

import pytest

import app.core.files
import classifiers.atomic
import policy.atomic

HELPERS = [policy.atomic, classifiers.atomic, app.core.files]


@pytest.mark.parametrize("mod", HELPERS, ids=lambda m: m.__name__)
def test_a_failed_write_keeps_the_old_file_and_leaves_nothing_beside_it(mod, tmp_path: Path) -> None:
    path = tmp_path / "out" / "result.json"
    mod.write_text_atomic(path, "old")
    with pytest.raises(RuntimeError), mod.atomic_path(path) as tmp:
        tmp.write_text("half")
        raise RuntimeError("the writer failed")
    assert path.read_text() == "old"
    assert sorted(p.name for p in path.parent.iterdir()) == ["result.json"]
    mod.write_text_atomic(path, "new")
    assert path.read_text() == "new" and sorted(p.name for p in path.parent.iterdir()) == ["result.json"]


@pytest.mark.parametrize("mod", HELPERS, ids=lambda m: m.__name__)
def test_a_folder_is_replaced_whole(mod, tmp_path: Path) -> None:
    dest = tmp_path / "ckpt"
    with mod.atomic_path(dest, folder=True) as tmp:
        (tmp / "a").write_text("1")
        (tmp / "b").write_text("1")
    with pytest.raises(RuntimeError), mod.atomic_path(dest, folder=True) as tmp:
        (tmp / "a").write_text("2")
        raise RuntimeError("the writer failed")
    assert sorted(p.name for p in dest.iterdir()) == ["a", "b"] and (dest / "a").read_text() == "1"
    with mod.atomic_path(dest, folder=True) as tmp:
        (tmp / "c").write_text("3")
    assert sorted(p.name for p in dest.iterdir()) == ["c"]  # nothing of the old folder mixed in
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt"]
