"""LeRobot dataset v3.0, read and written with pyarrow and PyAV (lerobot itself cannot be installed here).

Layout (lerobot's docs/source/lerobot-dataset-v3.mdx and src/lerobot/datasets/utils.py):
```
meta/info.json                               codebase_version "v3.0", fps, features, data_path, video_path, ...
meta/stats.json                              per-feature min/max/mean/std/count
meta/tasks.parquet                           task strings (index) -> task_index
meta/episodes/chunk-000/file-000.parquet     one row per episode: episode_index, tasks, length,
                                             data/chunk_index, data/file_index, dataset_from_index, dataset_to_index,
                                             videos/<key>/{chunk_index,file_index,from_timestamp,to_timestamp}
data/chunk-000/file-000.parquet              one row per step, many episodes per file
videos/<key>/chunk-000/file-000.mp4          one camera's frames, many episodes per file, back to back
```
Native <-> LeRobot names: state <-> observation.state, action <-> action, reward <-> next.reward,
success <-> next.success, img <-> observation.image, img_<cam> <-> observation.images.<cam>; other arrays keep
their names. The exporter also writes meta/dasip.json (store attrs and the key mapping) and a `dasip/info`
column (per-episode info as JSON) so that a round trip restores everything; other LeRobot readers ignore both.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from policy.atomic import atomic_path
from policy.episodes.confine import IMAGE_FORMATS, check_tree, fill_template, inside
from policy.episodes.errors import EpisodeFormatError
from policy.episodes.store import EpisodeStore, EpisodeWriter
from policy.episodes.video import DEFAULT_CODEC, DEFAULT_CRF, FrameCursor, write_video

CODEBASE_VERSION = "v3.0"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
TASKS_PATH = "meta/tasks.parquet"
DATA_FILE_MB = 100
VIDEO_FILE_MB = 500
CHUNKS_SIZE = 1000
INDEX_COLUMNS = ("timestamp", "frame_index", "episode_index", "index", "task_index")
_NATIVE_TO_LEROBOT = {
    "state": "observation.state",
    "action": "action",
    "reward": "next.reward",
    "success": "next.success",
    "img": "observation.image",
}
_LEROBOT_TO_NATIVE = {v: k for k, v in _NATIVE_TO_LEROBOT.items()} | {
    "next.done": "done",
    "observation.environment_state": "env_state",
}


@contextmanager
def _atomic_folder(out: Path, overwrite: bool) -> Iterator[Path]:
    """A temporary folder beside `out`, renamed to `out` if the block succeeds and removed if it fails."""
    if out.exists() and not overwrite:
        raise EpisodeFormatError(out, "already exists (pass overwrite=True to replace it)")
    with atomic_path(out, folder=True) as tmp:
        yield tmp


def _lerobot_name(key: str, is_image: bool) -> str:
    if key in _NATIVE_TO_LEROBOT:
        return _NATIVE_TO_LEROBOT[key]
    if is_image:
        return "observation.images." + key.removeprefix("img_")
    return key


def _native_name(feature: str, is_image: bool, main_camera: str | None) -> str:
    if is_image:
        if feature == main_camera:
            return "img"
        return "img_" + feature.rsplit(".", 1)[-1]
    if feature in _LEROBOT_TO_NATIVE:
        return _LEROBOT_TO_NATIVE[feature]
    return feature.replace(".", "_").replace("/", "_")


def _write_json(path: Path, obj: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=4))


# -- export --------------------------------------------------------------------------------------------------
def _stats(arr: np.ndarray) -> dict[str, Any]:
    a = arr.astype(np.float64).reshape(len(arr), -1)
    return {
        "min": a.min(0).tolist(),
        "max": a.max(0).tolist(),
        "mean": a.mean(0).tolist(),
        "std": a.std(0).tolist(),
        "count": [len(arr)],
    }


def _image_stats(store: EpisodeStore, key: str, max_frames: int = 500) -> dict[str, Any]:
    """Per-channel stats in 0..1, shape (3, 1, 1) as LeRobot keeps them, from an evenly spaced sample of frames.
    Computed from 256-bin histograms: exact for uint8 and far cheaper than float reductions over every pixel."""
    idx = np.unique(np.linspace(0, store.n_steps - 1, min(max_frames, store.n_steps)).astype(int))
    arr = store.array(key)
    hist = np.zeros((3, 256), np.int64)
    for i in idx:
        frame = np.asarray(arr[int(i)]).reshape(-1, 3)
        for c in range(3):
            hist[c] += np.bincount(frame[:, c], minlength=256)
    levels = np.arange(256) / 255.0
    total = hist.sum(1)
    mean = (hist * levels).sum(1) / total
    std = np.sqrt(np.maximum((hist * levels**2).sum(1) / total - mean**2, 0.0))
    lo = np.array([levels[np.flatnonzero(h)[0]] for h in hist])
    hi = np.array([levels[np.flatnonzero(h)[-1]] for h in hist])

    def shaped(v: np.ndarray) -> list:
        return v.reshape(3, 1, 1).tolist()

    return {"min": shaped(lo), "max": shaped(hi), "mean": shaped(mean), "std": shaped(std), "count": [int(len(idx))]}


def _frames(arr: Any, n: int, block: int = 64) -> Iterator[np.ndarray]:
    """Frames in order, read a block at a time (never the whole video in memory)."""
    for s in range(0, n, block):
        yield from np.asarray(arr[s : min(n, s + block)])


@dataclass
class _Export:
    """The store being exported and what every part of the dataset is written from."""

    st: EpisodeStore
    names: dict[str, str]  # native key -> LeRobot feature name
    lowdim: dict[str, np.ndarray]  # every non-image array, whole
    fps: float
    fps_json: float | int
    task: str
    starts: np.ndarray  # first step of each episode
    ends: np.ndarray  # one past its last step
    episode_index: np.ndarray  # per step
    frame_index: np.ndarray  # per step, from 0 in each episode


def export_lerobot(
    store: EpisodeStore | str | Path,
    out: str | Path,
    *,
    fps: float | None = None,
    task: str | None = None,
    robot_type: str | None = None,
    codec: str = DEFAULT_CODEC,
    crf: int = DEFAULT_CRF,
    overwrite: bool = False,
) -> Path:
    """Write `store` as a LeRobot v3.0 dataset folder at `out` (atomically). Image arrays become mp4 videos
    (lossy: see docs/episodes.md for the measured error), everything else goes into the data parquet."""
    st = store if isinstance(store, EpisodeStore) else EpisodeStore.open(store)
    out = Path(out)
    ex = _plan_export(st, fps, task)
    features = _features(ex, codec)
    with _atomic_folder(out, overwrite) as tmp:
        file_of_episode = _write_data(tmp, ex)
        for key in st.image_keys:  # one file per camera, episodes back to back (frame i of the file at i / fps)
            path = tmp / VIDEO_PATH.format(video_key=ex.names[key], chunk_index=0, file_index=0)
            path.parent.mkdir(parents=True, exist_ok=True)
            write_video(path, _frames(st.array(key), st.n_steps), ex.fps, codec=codec, crf=crf)
        _write_episodes(tmp, ex, file_of_episode)
        # tasks: the task string is the (pandas) index, as lerobot writes it with DataFrame.to_parquet
        import pandas as pd

        pd.DataFrame({"task_index": [0]}, index=pd.Index([ex.task], name="task")).to_parquet(tmp / TASKS_PATH)
        _write_meta(tmp, ex, features, robot_type)
    return out


def _plan_export(st: EpisodeStore, fps: float | None, task: str | None) -> _Export:
    fps = float(fps or st.attrs.get("fps") or 10)
    task = task if task is not None else str(st.attrs.get("task") or st.attrs.get("env") or "")
    image_keys = st.image_keys
    lowdim = st.load()
    names = {k: _lerobot_name(k, k in image_keys) for k in st.keys}
    if len(set(names.values())) != len(names):
        raise EpisodeFormatError(st.path, f"keys map to clashing LeRobot names: {names}")
    ends = st.episode_ends
    starts = np.concatenate([[0], ends[:-1]])
    return _Export(st=st, names=names, lowdim=lowdim, fps=fps,
                   fps_json=int(fps) if fps.is_integer() else fps,  # LeRobot writes an int
                   task=task, starts=starts, ends=ends,
                   episode_index=np.repeat(np.arange(st.n_episodes), ends - starts),
                   frame_index=np.arange(st.n_steps) - np.repeat(starts, ends - starts))


def _features(ex: _Export, codec: str) -> dict[str, Any]:
    """meta/info.json's features: videos, the low-dimensional arrays and the index columns."""
    features: dict[str, Any] = {}
    for key in ex.st.image_keys:
        h, w = ex.st.array(key).shape[1:3]
        features[ex.names[key]] = {
            "dtype": "video",
            "shape": [int(h), int(w), 3],
            "names": ["height", "width", "channels"],
            "info": {
                "video.height": int(h), "video.width": int(w), "video.codec": codec.removeprefix("lib"),
                "video.pix_fmt": "yuv420p", "video.is_depth_map": False, "video.fps": ex.fps_json,
                "video.channels": 3, "has_audio": False,
            },
        }
    for key, arr in ex.lowdim.items():
        features[ex.names[key]] = {"dtype": str(arr.dtype), "shape": list(arr.shape[1:]) or [1], "names": None}
    for col, dtype in zip(INDEX_COLUMNS, ("float32", "int64", "int64", "int64", "int64"), strict=True):
        features[col] = {"dtype": dtype, "shape": [1], "names": None}
    return features


def _column(arr: np.ndarray) -> Any:
    import pyarrow as pa

    if arr.ndim == 1:
        return pa.array(arr)
    flat = pa.array(np.ascontiguousarray(arr).reshape(-1))
    return pa.FixedSizeListArray.from_arrays(flat, int(np.prod(arr.shape[1:])))


def _data_files(ex: _Export) -> tuple[list[list[int]], list[int]]:
    """Episodes grouped into data files of about DATA_FILE_MB, never split inside an episode; and each
    episode's file."""
    row_bytes = sum(a.itemsize * int(np.prod(a.shape[1:])) for a in ex.lowdim.values()) + 36
    max_rows = max(1, DATA_FILE_MB * 1024 * 1024 // row_bytes)
    file_of_episode: list[int] = []
    file_idx, rows_in_file, groups = 0, 0, [[]]
    for i in range(ex.st.n_episodes):
        n = int(ex.ends[i] - ex.starts[i])
        if rows_in_file and rows_in_file + n > max_rows:
            file_idx, rows_in_file = file_idx + 1, 0
            groups.append([])
        groups[-1].append(i)
        file_of_episode.append(file_idx)
        rows_in_file += n
    return groups, file_of_episode


def _write_data(tmp: Path, ex: _Export) -> list[int]:
    """The data parquet files (one row per step); returns each episode's file."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    groups, file_of_episode = _data_files(ex)
    for f, eps in enumerate(groups):
        lo, hi = int(ex.starts[eps[0]]), int(ex.ends[eps[-1]])
        cols = {ex.names[k]: _column(a[lo:hi]) for k, a in ex.lowdim.items()}
        cols["timestamp"] = pa.array((ex.frame_index[lo:hi] / ex.fps).astype(np.float32))
        cols["frame_index"] = pa.array(ex.frame_index[lo:hi].astype(np.int64))
        cols["episode_index"] = pa.array(ex.episode_index[lo:hi].astype(np.int64))
        cols["index"] = pa.array(np.arange(lo, hi, dtype=np.int64))
        cols["task_index"] = pa.array(np.zeros(hi - lo, dtype=np.int64))
        path = tmp / DATA_PATH.format(chunk_index=f // CHUNKS_SIZE, file_index=f % CHUNKS_SIZE)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table(cols), path)
    return file_of_episode


def _write_episodes(tmp: Path, ex: _Export, file_of_episode: list[int]) -> None:
    """meta/episodes: one row per episode, where its steps and frames are, and this project's info."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    st, n, starts, ends = ex.st, ex.st.n_episodes, ex.starts, ex.ends
    ep_cols: dict[str, Any] = {
        "episode_index": pa.array(np.arange(n, dtype=np.int64)),
        "tasks": pa.array([[ex.task]] * n, type=pa.list_(pa.string())),
        "length": pa.array((ends - starts).astype(np.int64)),
        "data/chunk_index": pa.array([f // CHUNKS_SIZE for f in file_of_episode], type=pa.int64()),
        "data/file_index": pa.array([f % CHUNKS_SIZE for f in file_of_episode], type=pa.int64()),
        "dataset_from_index": pa.array(starts.astype(np.int64)),
        "dataset_to_index": pa.array(ends.astype(np.int64)),
    }
    for key in st.image_keys:
        pre = f"videos/{ex.names[key]}/"
        ep_cols[pre + "chunk_index"] = pa.array(np.zeros(n, dtype=np.int64))
        ep_cols[pre + "file_index"] = pa.array(np.zeros(n, dtype=np.int64))
        ep_cols[pre + "from_timestamp"] = pa.array(starts / ex.fps)
        ep_cols[pre + "to_timestamp"] = pa.array(ends / ex.fps)
    ep_cols["meta/episodes/chunk_index"] = pa.array(np.zeros(n, dtype=np.int64))
    ep_cols["meta/episodes/file_index"] = pa.array(np.zeros(n, dtype=np.int64))
    raw_infos = st.attrs.get("episodes") if isinstance(st.attrs.get("episodes"), list) else None
    ep_cols["dasip/info"] = pa.array(
        [json.dumps(raw_infos[i] if raw_infos and len(raw_infos) == n else {}) for i in range(n)]
    )
    path = tmp / EPISODES_PATH.format(chunk_index=0, file_index=0)
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.table(ep_cols), path)


def _write_meta(tmp: Path, ex: _Export, features: dict[str, Any], robot_type: str | None) -> None:
    """meta/stats.json, meta/info.json and meta/dasip.json (store attrs and the key mapping)."""
    st = ex.st
    stats = {ex.names[k]: _stats(a) for k, a in ex.lowdim.items()}
    for key in st.image_keys:
        stats[ex.names[key]] = _image_stats(st, key)
    _write_json(tmp / "meta/stats.json", stats)
    _write_json(
        tmp / "meta/info.json",
        {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": robot_type or st.attrs.get("env"),
            "total_episodes": st.n_episodes,
            "total_frames": st.n_steps,
            "total_tasks": 1,
            "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": DATA_FILE_MB,
            "video_files_size_in_mb": VIDEO_FILE_MB,
            "fps": ex.fps_json,
            "splits": {"train": f"0:{st.n_episodes}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if st.image_keys else None,
            "features": features,
        },
    )
    attrs = {k: v for k, v in st.attrs.items() if k != "episodes"}
    _write_json(tmp / "meta/dasip.json", {"attrs": attrs, "keys": {v: k for k, v in ex.names.items()}})


# -- import --------------------------------------------------------------------------------------------------
def _read_parquet(path: Path) -> Any:
    import pyarrow as pa
    import pyarrow.parquet as pq

    if not path.is_file():
        raise EpisodeFormatError(path, "parquet file does not exist")
    try:
        return pq.read_table(path)
    except (pa.ArrowException, OSError) as exc:
        raise EpisodeFormatError(path, f"cannot be read as parquet ({exc})") from None


def _column_numpy(table: Any, name: str, path: Path, shape: list[int]) -> np.ndarray:
    import pyarrow as pa

    col = table.column(name).combine_chunks()
    n = len(col)
    if pa.types.is_fixed_size_list(col.type) or pa.types.is_list(col.type) or pa.types.is_large_list(col.type):
        if col.null_count:
            raise EpisodeFormatError(path, f"column {name!r} has missing values")
        flat = col.flatten().to_numpy(zero_copy_only=False)
        width = int(np.prod(shape)) if shape else 1
        if flat.size != n * width:
            raise EpisodeFormatError(path, f"column {name!r} rows are not all of shape {shape}")
        return flat.reshape(n, *shape)
    arr = col.to_numpy(zero_copy_only=False)
    if arr.dtype == object:
        raise EpisodeFormatError(path, f"column {name!r} is not numeric ({col.type})")
    return arr


def _decode_image_column(table: Any, name: str, path: Path) -> np.ndarray:
    """LeRobot 'image' features: a struct {bytes, path} of PNG/JPEG bytes per row."""
    import io

    from PIL import Image

    frames = []
    for i, cell in enumerate(table.column(name).to_pylist()):
        data = cell.get("bytes") if isinstance(cell, dict) else None
        if not data:
            raise EpisodeFormatError(path, f"column {name!r} row {i} holds no image bytes")
        try:
            with Image.open(io.BytesIO(data), formats=IMAGE_FORMATS) as im:
                frames.append(np.asarray(im.convert("RGB")))
        except OSError as exc:
            raise EpisodeFormatError(path, f"column {name!r} row {i} is not a readable image ({exc})") from None
    return np.stack(frames)


@dataclass
class _Source:
    """A LeRobot dataset being imported: its meta/info.json and how its features map to this project's keys."""

    root: Path
    info_path: Path
    info: dict[str, Any]
    version: str
    fps: float
    features: dict[str, Any]
    dasip: dict[str, Any]  # meta/dasip.json of a dataset this project exported ({} otherwise)
    video_keys: list[str]
    image_keys: list[str]  # LeRobot "image" features (PNG/JPEG bytes in the data parquet)
    numeric: list[str]
    native: dict[str, str]  # feature -> native key


def import_lerobot(
    path: str | Path, out: str | Path, *, env: str | None = None, camera: str | None = None, overwrite: bool = False
) -> EpisodeStore:
    """Import a LeRobot v3.0 dataset folder. `camera` picks the feature that becomes `img` (default: the one
    this project exported as img, else observation.image, else the first camera in sorted order).

    Every file read lies inside `path` (policy/episodes/confine.py): no link under it may lead out, and the
    `data_path` / `video_path` templates of meta/info.json are filled by a parser of `{name:03d}` fields only."""
    src = _open_source(Path(path), camera)
    ep_rows = _episode_rows(src)
    fps = src.fps
    attrs: dict[str, Any] = dict(src.dasip.get("attrs", {}))
    source = {"format": "lerobot", "path": str(src.root.resolve()), "codebase_version": src.version}
    attrs.update({"fps": int(fps) if fps.is_integer() else fps, "source": source})
    if env is not None or "env" not in attrs:
        attrs["env"] = env or src.info.get("robot_type")
    data_cache: dict[Path, Any] = {}
    cursors: dict[Path, FrameCursor] = {}
    with EpisodeWriter(out, attrs=attrs, overwrite=overwrite) as w:
        for row in ep_rows:
            episode, data_path = _read_episode(src, row, data_cache, cursors)
            w.add_episode(episode, info=_episode_info(row, data_path))
    return EpisodeStore.open(out)


def _open_source(p: Path, camera: str | None) -> _Source:
    """meta/info.json (and meta/dasip.json) read and checked, the tree confined, the features sorted out."""
    info_path = p / "meta" / "info.json"
    if not info_path.is_file():
        raise EpisodeFormatError(p, "has no meta/info.json (not a LeRobot dataset)")
    check_tree(p)
    try:
        info = json.loads(info_path.read_text())
    except ValueError as exc:
        raise EpisodeFormatError(info_path, f"is not valid JSON ({exc})") from None
    version = str(info.get("codebase_version", ""))
    if not version.startswith("v3"):
        raise EpisodeFormatError(info_path, f"codebase_version is {version or 'missing'!r}; only v3.0 is supported")
    for field in ("fps", "features"):
        if field not in info:
            raise EpisodeFormatError(info_path, f"has no {field!r}")
    fps = float(info["fps"])
    features: dict[str, Any] = info["features"]
    dasip_path = p / "meta" / "dasip.json"
    try:
        dasip = json.loads(dasip_path.read_text()) if dasip_path.is_file() else {}
    except ValueError as exc:
        raise EpisodeFormatError(dasip_path, f"is not valid JSON ({exc})") from None
    key_map: dict[str, str] = dasip.get("keys", {})

    video_keys = sorted(k for k, ft in features.items() if ft.get("dtype") == "video")
    image_keys = sorted(k for k, ft in features.items() if ft.get("dtype") == "image")
    cameras = video_keys + image_keys
    main = camera
    if main is None:
        main = next((k for k, v in key_map.items() if v == "img"), None)
        main = main or ("observation.image" if "observation.image" in cameras else (sorted(cameras)[0] if cameras else None))
    elif main not in cameras:
        raise EpisodeFormatError(info_path, f"has no camera feature {camera!r} (has {cameras})")
    numeric = [
        k for k, ft in features.items()
        if ft.get("dtype") not in ("video", "image", "string") and k not in INDEX_COLUMNS
    ]
    native = {k: key_map.get(k) or _native_name(k, k in cameras, main) for k in numeric + cameras}
    return _Source(root=p, info_path=info_path, info=info, version=version, fps=fps, features=features,
                   dasip=dasip, video_keys=video_keys, image_keys=image_keys, numeric=numeric, native=native)


def _episode_rows(src: _Source) -> list[dict[str, Any]]:
    """meta/episodes' rows in episode order (stats columns left out), checked for the columns the import reads."""
    ep_files = sorted((src.root / "meta" / "episodes").glob("*/*.parquet"))
    if not ep_files:
        raise EpisodeFormatError(src.root / "meta" / "episodes", "holds no episode parquet files")
    ep_rows: list[dict[str, Any]] = []
    need = ["episode_index", "length", "data/chunk_index", "data/file_index"]
    need += [f"videos/{k}/{c}" for k in src.video_keys for c in ("chunk_index", "file_index", "from_timestamp")]
    for f in ep_files:
        table = _read_parquet(f)
        missing = [c for c in need if c not in table.column_names]
        if missing:
            raise EpisodeFormatError(f, f"missing columns {missing}")
        ep_rows.extend(table.select([c for c in table.column_names if not c.startswith("stats/")]).to_pylist())
    ep_rows.sort(key=lambda r: int(r["episode_index"]))
    if not ep_rows:
        raise EpisodeFormatError(src.root / "meta" / "episodes", "lists no episodes")
    return ep_rows


def _read_episode(src: _Source, row: dict[str, Any], data_cache: dict[Path, Any],
                  cursors: dict[Path, FrameCursor]) -> tuple[dict[str, np.ndarray], Path]:
    """One episode's arrays (its data rows in frame order, decoded images, its video frames) and its data file.
    ``data_cache`` keeps the last data table (files come in order), ``cursors`` one reader per video file."""
    e, length = int(row["episode_index"]), int(row["length"])
    data_tpl = src.info.get("data_path") or DATA_PATH
    data_path = _template_path(
        src.root, src.info_path, "data_path", data_tpl, e,
        chunk_index=int(row["data/chunk_index"]), file_index=int(row["data/file_index"]),
    )
    if data_path not in data_cache:
        data_cache.clear()  # files come in order: keep one table in memory
        table = _read_parquet(data_path)
        want = ["episode_index", "frame_index", *src.numeric, *src.image_keys]
        missing = [c for c in want if c not in table.column_names]
        if missing:
            raise EpisodeFormatError(data_path, f"missing columns {missing} (listed in meta/info.json)")
        data_cache[data_path] = table
    table = data_cache[data_path]
    rows = np.flatnonzero(table.column("episode_index").to_numpy() == e)
    if len(rows) != length:
        raise EpisodeFormatError(data_path, f"episode {e} has {len(rows)} rows, meta/episodes says {length}")
    sub = table.take(rows)
    sub = sub.take(np.argsort(sub.column("frame_index").to_numpy(), kind="stable"))
    episode: dict[str, np.ndarray] = {}
    for k in src.numeric:
        shape = [int(s) for s in src.features[k].get("shape", [1])]
        episode[src.native[k]] = _column_numpy(sub, k, data_path, [] if shape == [1] else shape)
    for k in src.image_keys:
        episode[src.native[k]] = _decode_image_column(sub, k, data_path)
    for k in src.video_keys:
        episode[src.native[k]] = _video_frames(src, row, k, e, length, cursors)
    return episode, data_path


def _video_frames(src: _Source, row: dict[str, Any], key: str, e: int, length: int,
                  cursors: dict[Path, FrameCursor]) -> np.ndarray:
    video_tpl = src.info.get("video_path") or VIDEO_PATH
    vpath = _template_path(
        src.root, src.info_path, "video_path", video_tpl, e, video_key=key,
        chunk_index=int(row[f"videos/{key}/chunk_index"]), file_index=int(row[f"videos/{key}/file_index"]),
    )
    cursor = cursors.get(vpath)
    if cursor is None:
        cursor = cursors[vpath] = FrameCursor(vpath, src.fps)
    start = round(float(row[f"videos/{key}/from_timestamp"]) * src.fps)
    return cursor.take(start, length)


def _template_path(root: Path, info_path: Path, what: str, template: Any, episode: int, **values: int | str) -> Path:
    """The file `template` (meta/info.json's `what`) names for one episode: filled without `str.format`, and
    refused unless it is a relative path that resolves inside the dataset folder."""
    rel = fill_template(template, values, info_path, what)
    return inside(root, root / rel, where=info_path, entry=f"{what} {template!r} for episode {episode} ({rel!r})")


def _episode_info(row: dict[str, Any], where: Path) -> dict[str, Any]:
    """This project's own info if the dataset came from export_lerobot, else what LeRobot records."""
    if row.get("dasip/info"):
        try:
            info = json.loads(row["dasip/info"])
        except ValueError:
            raise EpisodeFormatError(where, f"episode {row['episode_index']}: 'dasip/info' is not JSON") from None
        if isinstance(info, dict) and info:
            info.pop("length", None)
            return info
    info = {"lerobot_episode_index": int(row["episode_index"])}
    tasks = row.get("tasks")
    if tasks:
        info["task"] = tasks[0] if isinstance(tasks, list) else str(tasks)
    return info
