"""Turn foreign episode data into a native store (policy/episodes/store.py).

`import_to_store(path, out)` looks at what `path` is and calls one of:

- `import_lerobot`      LeRobot v3.0 folder (meta/info.json, data/chunk-XXX/file-XXX.parquet, videos/...)
- `import_dp_zarr`      Diffusion Policy replay-buffer zarr (data/{img,state,action}, meta/episode_ends), folder or .zip
- `import_robomimic`    robomimic HDF5 (data/demo_N/{actions,states,rewards,dones,obs/...})
- `import_video`        one video file (mp4, webm, ...) = one episode of frames
- `import_image_folder` a folder of images = one episode; a folder of such folders = one episode each
- `import_video_folder` a folder of video files = one episode each

Every importer writes through EpisodeWriter, so a failed import leaves no output folder, and every problem with
the input is an EpisodeFormatError naming the file. Every importer reads only inside what it was given
(policy/episodes/confine.py): no link in a folder may lead out of it, and an HDF5 file must be self-contained.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import zarr
from PIL import Image, UnidentifiedImageError

from policy.episodes.confine import IMAGE_FORMATS, check_hdf5, check_tree
from policy.episodes.errors import EpisodeFormatError
from policy.episodes.lerobot import import_lerobot
from policy.episodes.store import EpisodeStore, EpisodeWriter
from policy.episodes.video import VIDEO_SUFFIXES, read_video, video_fps

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".webp", ".tif", ".tiff")
HDF5_SUFFIXES = (".hdf5", ".h5", ".he5")

__all__ = [
    "detect_format",
    "import_dp_zarr",
    "import_image_folder",
    "import_lerobot",
    "import_robomimic",
    "import_to_store",
    "import_video",
    "import_video_folder",
]


def natural_key(name: str) -> list[Any]:
    """Sort key where 'frame_10' comes after 'frame_9'."""
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", name)]


def _source(fmt: str, path: Path, **extra: Any) -> dict[str, Any]:
    return {"format": fmt, "path": str(path.resolve()), **extra}


# -- dispatch ------------------------------------------------------------------------------------------------
def detect_format(path: str | Path) -> str:
    """One of 'lerobot', 'dp-zarr', 'robomimic', 'video', 'image-folder', 'video-folder'."""
    p = Path(path)
    if not p.exists():
        raise EpisodeFormatError(p, "does not exist")
    if p.is_file():
        suffix = p.suffix.lower()
        if suffix in HDF5_SUFFIXES:
            return "robomimic"
        if suffix in VIDEO_SUFFIXES:
            return "video"
        if suffix == ".zip":
            return "dp-zarr"
        raise EpisodeFormatError(p, f"unknown file type {suffix!r} (expected .hdf5, a video file or a zarr .zip)")
    if (p / "meta" / "info.json").is_file():
        return "lerobot"
    if any((p / name).exists() for name in (".zgroup", "zarr.json")) or (p / "meta" / "episode_ends").exists():
        return "dp-zarr"
    entries = [e for e in p.iterdir() if not e.name.startswith(".")]
    if any(e.is_file() and e.suffix.lower() in IMAGE_SUFFIXES for e in entries):
        return "image-folder"
    if any(e.is_file() and e.suffix.lower() in VIDEO_SUFFIXES for e in entries):
        return "video-folder"
    if any(e.is_dir() for e in entries):
        return "image-folder"
    raise EpisodeFormatError(p, "is an empty folder" if not entries else "holds no images, videos or episode data")


def import_to_store(path: str | Path, out: str | Path, *, format: str | None = None, **options: Any) -> EpisodeStore:
    """Import `path` (any supported format, detected unless `format` is given) into a new store at `out`."""
    fmt = format or detect_format(path)
    importers = {
        "lerobot": import_lerobot,
        "dp-zarr": import_dp_zarr,
        "robomimic": import_robomimic,
        "video": import_video,
        "image-folder": import_image_folder,
        "video-folder": import_video_folder,
    }
    if fmt not in importers:
        raise EpisodeFormatError(path, f"unknown format {fmt!r} (one of {sorted(importers)})")
    return importers[fmt](path, out, **options)


# -- Diffusion Policy zarr -----------------------------------------------------------------------------------
def _to_uint8_images(arr: np.ndarray, where: Path) -> np.ndarray:
    """DP's pusht zarr keeps frames as float32 0..255; anything else must already be uint8."""
    if arr.dtype == np.uint8:
        return arr
    if arr.dtype.kind != "f":
        raise EpisodeFormatError(where, f"images have dtype {arr.dtype}, expected uint8 or float 0..255")
    if not np.all(np.isfinite(arr)):
        raise EpisodeFormatError(where, "images hold NaN or infinite values")
    lo, hi = float(arr.min()), float(arr.max())
    if lo < -0.5 or hi > 255.5:
        raise EpisodeFormatError(where, f"float images must lie in 0..255, found {lo:.3g}..{hi:.3g}")
    return np.clip(np.rint(arr), 0, 255).astype(np.uint8)


def _is_image_like(shape: tuple[int, ...]) -> bool:
    return len(shape) == 4 and shape[-1] == 3


def import_dp_zarr(
    path: str | Path, out: str | Path, *, env: str | None = None, fps: float | None = None, overwrite: bool = False
) -> EpisodeStore:
    """Import a Diffusion Policy replay buffer (zarr folder or .zip). Float images (0..255) become uint8;
    every other array under data/ is kept under its own name."""
    p = Path(path)
    if p.is_file():
        try:
            root = zarr.open_group(zarr.storage.ZipStore(str(p), mode="r"), mode="r")
        except Exception as exc:
            raise EpisodeFormatError(p, f"not a zipped zarr group ({type(exc).__name__}: {exc})") from None
    else:
        check_tree(p)  # zarr opens the files under the folder itself
        try:
            root = zarr.open_group(str(p), mode="r")
        except Exception as exc:
            raise EpisodeFormatError(p, f"not a zarr group ({type(exc).__name__}: {exc})") from None
    if "meta" not in root or "episode_ends" not in root["meta"]:
        raise EpisodeFormatError(p, "has no meta/episode_ends (not a replay buffer)")
    if "data" not in root or not list(root["data"].array_keys()):
        raise EpisodeFormatError(p, "has no arrays under data/")
    ends = np.asarray(root["meta/episode_ends"][...]).astype(np.int64)
    data = root["data"]
    arrays = {k: data[k] for k in sorted(data.array_keys())}
    n_steps = int(ends[-1]) if len(ends) else 0
    if len(ends) == 0:
        raise EpisodeFormatError(p / "meta/episode_ends", "is empty: no episodes")
    if ends.ndim != 1 or ends[0] <= 0 or np.any(np.diff(ends) <= 0):
        raise EpisodeFormatError(p / "meta/episode_ends", "must be strictly increasing and positive")
    for key, arr in arrays.items():
        if arr.ndim == 0 or arr.shape[0] < n_steps:
            raise EpisodeFormatError(
                p / "data" / key, f"has {arr.shape[0] if arr.ndim else 0} steps, meta/episode_ends needs {n_steps}"
            )
    src_attrs = dict(root.attrs)
    attrs = {k: v for k, v in src_attrs.items() if k != "episodes"}
    attrs.update({"source": _source("dp-zarr", p)})
    if env is not None:
        attrs["env"] = env
    if fps is not None:
        attrs["fps"] = fps
    recorded = src_attrs.get("episodes") if isinstance(src_attrs.get("episodes"), list) else None
    with EpisodeWriter(out, attrs=attrs, overwrite=overwrite) as w:
        start = 0
        for i, stop in enumerate(ends.tolist()):
            episode = {}
            for key, arr in arrays.items():
                block = np.asarray(arr[start:stop])
                if _is_image_like(block.shape):
                    block = _to_uint8_images(block, p / "data" / key)
                episode[key] = block
            info = dict(recorded[i]) if recorded and len(recorded) == len(ends) else {"source_index": i}
            info.pop("length", None)
            w.add_episode(episode, info=info)
            start = stop
    return EpisodeStore.open(out)


# -- robomimic HDF5 ------------------------------------------------------------------------------------------
def _demo_number(name: str) -> int:
    m = re.fullmatch(r"demo_(\d+)", name)
    return int(m.group(1)) if m else -1


def import_robomimic(
    path: str | Path,
    out: str | Path,
    *,
    camera: str | None = None,
    state_keys: Sequence[str] | None = None,
    flip_vertical: bool = False,
    env: str | None = None,
    overwrite: bool = False,
) -> EpisodeStore:
    """Import a robomimic HDF5 file, demos in numeric order (demo_2 before demo_10).

    - `obs/<camera>` (default `agentview_image` if present, else the first `*_image` key) -> `img`; other
      cameras -> `img_<name without _image>`.
    - low-dim `obs/*` keys (`state_keys`, default all, sorted) concatenated -> `state`.
    - `actions` -> `action`, `rewards` -> `reward`, `dones` -> `success`, `states` (simulator) -> `sim_state`.
    - `flip_vertical=True` turns robosuite's upside-down renders upright.
    """
    import h5py

    p = Path(path)
    if not p.is_file():
        raise EpisodeFormatError(p, "does not exist")
    try:
        f = h5py.File(str(p), "r")
    except OSError as exc:
        raise EpisodeFormatError(p, f"cannot be opened as HDF5, truncated or corrupt? ({exc})") from None
    with f:
        check_hdf5(f, p)  # before anything is read: external links, external storage and VDS read other files
        if "data" not in f or not isinstance(f["data"], h5py.Group):
            raise EpisodeFormatError(p, "has no 'data' group (not a robomimic file)")
        data = f["data"]
        names = sorted((n for n in data if _demo_number(n) >= 0), key=_demo_number)
        if not names:
            raise EpisodeFormatError(p, "has no data/demo_N groups")
        attrs: dict[str, Any] = {"source": _source("robomimic", p)}
        env_args = data.attrs.get("env_args")
        if env_args is not None:
            try:
                parsed = json.loads(env_args)
                attrs["env_args"] = parsed
                attrs["env"] = env or parsed.get("env_name")
            except (TypeError, ValueError):
                raise EpisodeFormatError(p, "data.attrs['env_args'] is not JSON") from None
        if env is not None:
            attrs["env"] = env
        with EpisodeWriter(out, attrs=attrs, overwrite=overwrite) as w:
            for name in names:
                w.add_episode(
                    *_robomimic_demo(p, data[name], name, camera, state_keys, flip_vertical)
                )
    return EpisodeStore.open(out)


def _robomimic_demo(
    p: Path, demo: Any, name: str, camera: str | None, state_keys: Sequence[str] | None, flip: bool
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    where = f"data/{name}"
    try:
        if "actions" not in demo:
            raise EpisodeFormatError(p, f"{where} has no 'actions'")
        episode: dict[str, np.ndarray] = {"action": np.asarray(demo["actions"][()], dtype=np.float32)}
        if "rewards" in demo:
            episode["reward"] = np.asarray(demo["rewards"][()], dtype=np.float32)
        if "dones" in demo:
            episode["success"] = np.asarray(demo["dones"][()]).astype(bool)
        if "states" in demo:
            episode["sim_state"] = np.asarray(demo["states"][()], dtype=np.float32)
        obs = demo.get("obs", {})
        image_keys = sorted(k for k in obs if k.endswith("_image") or _is_image_like(obs[k].shape))
        main = camera or ("agentview_image" if "agentview_image" in image_keys else (image_keys[0] if image_keys else None))
        if camera is not None and camera not in image_keys:
            raise EpisodeFormatError(p, f"{where}/obs has no camera {camera!r} (has {image_keys})")
        for key in image_keys:
            img = np.asarray(obs[key][()])
            if not _is_image_like(img.shape):
                raise EpisodeFormatError(p, f"{where}/obs/{key} has shape {img.shape}, expected (T, H, W, 3)")
            img = _to_uint8_images(img, p)
            if flip:
                img = np.ascontiguousarray(img[:, ::-1])
            episode["img" if key == main else "img_" + key.removesuffix("_image")] = img
        lowdim = [k for k in (state_keys if state_keys is not None else sorted(obs)) if k not in image_keys]
        if lowdim:
            parts = []
            for key in lowdim:
                if key not in obs:
                    raise EpisodeFormatError(p, f"{where}/obs has no {key!r}")
                arr = np.asarray(obs[key][()], dtype=np.float32)
                parts.append(arr.reshape(arr.shape[0], -1))
            try:
                episode["state"] = np.concatenate(parts, axis=1)
            except ValueError:
                raise EpisodeFormatError(p, f"{where}/obs arrays differ in length") from None
        info: dict[str, Any] = {"demo": name}
        n = demo.attrs.get("num_samples")
        if n is not None and int(n) != len(episode["action"]):
            raise EpisodeFormatError(p, f"{where}: num_samples says {int(n)}, actions has {len(episode['action'])}")
    except OSError as exc:  # h5py's error for a data block cut off by truncation
        raise EpisodeFormatError(p, f"{where} cannot be read, truncated or corrupt? ({exc})") from None
    return episode, info


# -- video files -----------------------------------------------------------------------------------------------
def import_video(
    path: str | Path, out: str | Path, *, env: str | None = None, overwrite: bool = False
) -> EpisodeStore:
    """One video file becomes one episode with frames only (`img`)."""
    p = Path(path)
    frames = read_video(p)
    attrs: dict[str, Any] = {"source": _source("video", p)}
    fps = video_fps(p)
    if fps:
        attrs["fps"] = fps
    if env is not None:
        attrs["env"] = env
    with EpisodeWriter(out, attrs=attrs, overwrite=overwrite) as w:
        w.add_episode({"img": frames}, info={"file": p.name})
    return EpisodeStore.open(out)


def import_video_folder(
    path: str | Path, out: str | Path, *, env: str | None = None, overwrite: bool = False
) -> EpisodeStore:
    """Each video file in the folder (natural order) becomes one episode; all must share one frame size."""
    p = Path(path)
    if not p.is_dir():
        raise EpisodeFormatError(p, "is not a folder")
    check_tree(p)
    files = sorted(
        (e for e in p.iterdir() if e.is_file() and e.suffix.lower() in VIDEO_SUFFIXES), key=lambda e: natural_key(e.name)
    )
    if not files:
        raise EpisodeFormatError(p, "holds no video files")
    attrs: dict[str, Any] = {"source": _source("video-folder", p)}
    fps = video_fps(files[0])
    if fps:
        attrs["fps"] = fps
    if env is not None:
        attrs["env"] = env
    with EpisodeWriter(out, attrs=attrs, overwrite=overwrite) as w:
        size = None
        for f in files:
            frames = read_video(f)
            if size is not None and frames.shape[1:3] != size:
                raise EpisodeFormatError(f, f"frame size {frames.shape[2]}x{frames.shape[1]} differs from {size[1]}x{size[0]}")
            size = frames.shape[1:3]
            w.add_episode({"img": frames}, info={"file": f.name})
    return EpisodeStore.open(out)


# -- image folders ---------------------------------------------------------------------------------------------
def _image_files(folder: Path) -> list[Path]:
    return sorted(
        (e for e in folder.iterdir() if e.is_file() and e.suffix.lower() in IMAGE_SUFFIXES and not e.name.startswith(".")),
        key=lambda e: natural_key(e.name),
    )


def _read_images(files: list[Path], size: tuple[int, int] | None) -> Iterator[np.ndarray]:
    for f in files:
        try:
            with Image.open(f, formats=IMAGE_FORMATS) as im:
                arr = np.asarray(im.convert("RGB"))
        except (UnidentifiedImageError, OSError) as exc:
            raise EpisodeFormatError(f, f"cannot be read as an image ({exc})") from None
        if size is not None and arr.shape[:2] != size:
            raise EpisodeFormatError(
                f, f"image is {arr.shape[1]}x{arr.shape[0]}, the others are {size[1]}x{size[0]} (mixed sizes)"
            )
        size = arr.shape[:2]
        yield arr


def import_image_folder(
    path: str | Path, out: str | Path, *, env: str | None = None, fps: float | None = None, overwrite: bool = False
) -> EpisodeStore:
    """A folder of images is one episode (natural order: 2.png before 10.png); a folder of image folders is one
    episode per sub-folder (natural order). All images must share one size."""
    p = Path(path)
    if not p.is_dir():
        raise EpisodeFormatError(p, "is not a folder")
    check_tree(p)
    top = _image_files(p)
    if top:
        episodes = [(p, top)]
    else:
        subdirs = sorted((e for e in p.iterdir() if e.is_dir() and not e.name.startswith(".")), key=lambda e: natural_key(e.name))
        if not subdirs:
            raise EpisodeFormatError(p, "is an empty folder (no images, no episode folders)")
        episodes = []
        for d in subdirs:
            files = _image_files(d)
            if not files:
                raise EpisodeFormatError(d, "episode folder holds no images")
            episodes.append((d, files))
    attrs: dict[str, Any] = {"source": _source("image-folder", p)}
    if env is not None:
        attrs["env"] = env
    if fps is not None:
        attrs["fps"] = fps
    with EpisodeWriter(out, attrs=attrs, overwrite=overwrite) as w:
        size: tuple[int, int] | None = None
        for folder, files in episodes:
            frames = np.stack(list(_read_images(files, size)))
            size = frames.shape[1:3]
            w.add_episode({"img": frames}, info={"folder": folder.name, "files": [f.name for f in files]})
    return EpisodeStore.open(out)
