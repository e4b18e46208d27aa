"""Keep every file an importer opens inside the dataset it was given.

A dataset is often an upload, so its metadata is hostile input: a path template, a link or a reference in it
must never make the importer read some other file the process can read. The rules, used by every importer:

- `inside(root, path)`: a path built from metadata must resolve (symbolic links followed) inside `root`.
- `check_tree(root)`: no symbolic link anywhere under a dataset folder may resolve outside it (libraries such
  as zarr open files under the folder by themselves, so the folder itself must be closed).
- `fill_template(template, values)`: LeRobot's `data_path` / `video_path` are filled by a small parser that
  accepts only `{name}` and `{name:03d}` fields of known names, never `str.format` (which evaluates
  `{x.__class__}` and `{x[0]}`).
- `check_hdf5(file)`: an HDF5 file must be self-contained: no external links, no external raw storage, no
  virtual datasets (HDF5 follows each of these to other files on the reading machine). Soft links stay
  inside the file and are allowed.

Videos are the video module's part (policy/episodes/video.py): FFmpeg may only use single-file demuxers, so a
playlist cannot list other files. Each refusal is an EpisodeFormatError naming the offending entry.
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from pathlib import Path
from string import Formatter
from typing import Any

from policy.episodes.errors import EpisodeFormatError

_FIELD_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
_INT_SPEC = re.compile(r"0?[1-9]?d")  # "", "d", "3d", "03d": a zero-padded width of at most 9
_MAX_TEMPLATE = 500


def _within(root: Path, path: Path) -> bool:
    """Whether `path`, with every link followed, lies in the (resolved) folder `root`; a link loop does not."""
    try:
        target = path.resolve()
    except (OSError, RuntimeError):  # a loop of links (RuntimeError before Python 3.13)
        return False
    return target == root or root in target.parents


def inside(root: str | Path, path: str | Path, *, where: str | Path, entry: str) -> Path:
    """`path` unchanged if it resolves (links followed, missing parts allowed) inside `root`; otherwise an
    EpisodeFormatError at `where` (the metadata file) saying that `entry` points outside the dataset."""
    if not _within(Path(root).resolve(), Path(path)):
        raise EpisodeFormatError(where, f"{entry} points outside the dataset folder")
    return Path(path)


def _relative_name(root: Path, path: Path) -> str:
    try:
        return repr(path.relative_to(root).as_posix())
    except ValueError:
        return repr(path.name)


def check_tree(root: str | Path) -> None:
    """Refuse a dataset folder holding a symbolic link (to a file or a folder) that resolves outside it.
    Links that stay inside are fine; links are not followed while walking, so every one is looked at once."""
    root = Path(root)
    root_r = root.resolve()
    stack = [root]
    while stack:
        folder = stack.pop()
        try:
            entries = list(os.scandir(folder))
        except OSError as exc:
            raise EpisodeFormatError(folder, f"cannot be listed ({exc.strerror or exc})") from None
        for entry in entries:
            if entry.is_symlink():
                if not _within(root_r, Path(entry.path)):
                    raise EpisodeFormatError(
                        root, f"{_relative_name(root, Path(entry.path))} is a symbolic link to outside the dataset folder"
                    )
            elif entry.is_dir(follow_symlinks=False):
                stack.append(Path(entry.path))


def fill_template(template: Any, values: Mapping[str, int | str], where: str | Path, what: str) -> str:
    """`template` with each `{name}` / `{name:03d}` field replaced by `values[name]`. Anything else in a field
    (attribute or index access, a conversion, a nested field, an unknown name, a format spec other than an
    integer width) is an EpisodeFormatError at `where` naming `what` (the metadata entry, e.g. 'data_path')."""
    if not isinstance(template, str) or not template:
        raise EpisodeFormatError(where, f"{what} must be a non-empty string, not {template!r}")
    if len(template) > _MAX_TEMPLATE:
        raise EpisodeFormatError(where, f"{what} is longer than {_MAX_TEMPLATE} characters")
    try:
        parts = list(Formatter().parse(template))
    except ValueError as exc:
        raise EpisodeFormatError(where, f"{what} {template!r} is not a valid path template ({exc})") from None
    names = ", ".join(sorted(values))
    out: list[str] = []
    for literal, field, spec, conversion in parts:
        out.append(literal)
        if field is None:
            continue
        value = values.get(field) if _FIELD_NAME.fullmatch(field) else None
        spec_ok = not spec or (not isinstance(value, str) and _INT_SPEC.fullmatch(spec) is not None)
        if value is None or conversion is not None or not spec_ok:
            shown = "{" + field + (f"!{conversion}" if conversion else "") + (f":{spec}" if spec else "") + "}"
            raise EpisodeFormatError(
                where, f"{what} {template!r}: field {shown} is not allowed (only {{name}} or {{name:03d}}, "
                f"name one of {names})"
            )
        out.append(format(value, spec) if spec else str(value))
    return "".join(out)


def check_hdf5(f: Any, where: str | Path) -> None:
    """Refuse an open h5py File that can make HDF5 read other files: an external link anywhere (or any link
    type other than hard and soft), a dataset with external raw storage, a virtual dataset. Walks the links
    with the low-level API, which never follows external links."""
    from h5py import h5d, h5l, h5o

    def look(name: bytes, info: Any) -> str | None:
        shown = name.decode("utf-8", "replace")
        if info.type == h5l.TYPE_SOFT:
            return None
        if info.type == h5l.TYPE_EXTERNAL:
            return f"{shown} is an external link to another file"
        if info.type != h5l.TYPE_HARD:
            return f"{shown} is a user-defined link (type {info.type})"
        obj = h5o.open(f.id, name)
        try:
            if isinstance(obj, h5d.DatasetID):
                plist = obj.get_create_plist()
                if plist.get_external_count() > 0:
                    return f"{shown} keeps its data in an external file"
                if plist.get_layout() == h5d.VIRTUAL:
                    return f"{shown} is a virtual dataset (its data lies in other files)"
        finally:
            obj.close()
        return None

    try:
        problem = f.id.links.visit(look, info=True)
    except (OSError, KeyError, RuntimeError, ValueError) as exc:
        raise EpisodeFormatError(where, f"cannot be read, truncated or corrupt? ({exc})") from None
    if problem:
        raise EpisodeFormatError(where, f"{problem}; only self-contained HDF5 files are imported")


# Raster formats an importer decodes. PIL picks a decoder by content, not by name, and some (EPS through
# Ghostscript) run external programs: an uploaded file is opened with these only.
IMAGE_FORMATS = ("PNG", "JPEG", "BMP", "WEBP", "TIFF")
