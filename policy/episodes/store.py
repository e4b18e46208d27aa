"""The native episode store: a zarr group (format 2) in Diffusion Policy's replay-buffer layout.

```
DATASET/
  data/<key>          (T, ...) one array per per-step signal; all episodes concatenated along axis 0
  meta/episode_ends   (E,) int64, exclusive end of each episode
  .zattrs             {"dasip_format": 1, "phase_letters": ..., "episodes": [{...}, ...], ...}
```

Images (any `(T, H, W, 3)` uint8 array, `data/img` by convention) are stored one frame per chunk (Blosc zstd), so the web
app and the trainer can read one frame without decompressing its neighbours. Low-dim arrays are stored in
chunks of about 256 KiB and cached whole in memory on first use: they are small (a 15,000-step Push-T dataset's
state, action, reward, success and phase take well under 2 MB) and training reads them all anyway.
"""

from __future__ import annotations

import json
import math
import shutil
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import zarr
from numcodecs import Blosc

from policy.atomic import swap_in, temp_beside
from policy.episodes.errors import EpisodeFormatError

FORMAT_VERSION = 1
DEFAULT_PHASE_LETTERS = "INGSCE"

# dtypes of the keys the design card names; other keys keep the dtype they come with
_KNOWN_DTYPES: dict[str, np.dtype] = {
    "state": np.dtype(np.float32),
    "action": np.dtype(np.float32),
    "reward": np.dtype(np.float32),
    "success": np.dtype(bool),
    "phase": np.dtype(np.uint8),
}
# info fields EpisodeInfo has as attributes; everything else lands in EpisodeInfo.extra
_INFO_FIELDS = ("env", "seed", "expert", "success")
_LOWDIM_CHUNK_BYTES = 256 * 1024


def _image_compressor() -> Blosc:
    # zstd level 3 without shuffle: half the size of lz4 on rendered frames at the same random-read time
    # (bench/episode_store.py compares them); shuffling bytes of uint8 pixels only hurts
    return Blosc(cname="zstd", clevel=3, shuffle=Blosc.NOSHUFFLE)


def _lowdim_compressor() -> Blosc:
    # byte shuffle groups the float exponents together, which is what makes float arrays compress
    return Blosc(cname="zstd", clevel=3, shuffle=Blosc.SHUFFLE)


def is_image_array(shape: tuple[int, ...], dtype: np.dtype) -> bool:
    """A per-step array is an image array when each step is an (H, W, 3) uint8 picture."""
    return len(shape) == 4 and shape[-1] == 3 and np.dtype(dtype) == np.uint8


@dataclass(frozen=True)
class EpisodeInfo:
    """One episode's place in the store and its per-episode facts (from the root attrs)."""

    index: int
    start: int
    stop: int
    env: str | None = None
    seed: int | None = None
    expert: str | None = None
    success: bool | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def length(self) -> int:
        return self.stop - self.start


def _json_ready(value: Any, where: str, path: Path) -> Any:
    """Numpy scalars become plain Python; anything JSON cannot hold is refused now, not at close."""
    if isinstance(value, np.generic):
        value = value.item()
    elif isinstance(value, np.ndarray):
        value = value.tolist()
    try:
        json.dumps(value)
    except (TypeError, ValueError) as exc:
        raise EpisodeFormatError(path, f"{where} is not JSON-serialisable: {exc}") from None
    return value


class EpisodeWriter:
    """Write episodes to a new store at `out`, atomically.

    Everything goes to a temporary folder beside `out` (same file system, so the final rename is atomic);
    on success it is renamed to `out`, on any error it is removed and `out` is left as it was.

    ```python
    with EpisodeWriter(out, attrs={"env": "pusht", "fps": 10}) as w:
        w.add_episode({"img": imgs, "state": s, "action": a}, info={"seed": 0, "expert": "scripted"})
    ```
    """

    def __init__(self, out: str | Path, attrs: Mapping[str, Any] | None = None, *, overwrite: bool = False) -> None:
        self.out = Path(out)
        self.attrs: dict[str, Any] = {
            k: _json_ready(v, f"attrs[{k!r}]", self.out) for k, v in dict(attrs or {}).items()
        }
        self.overwrite = overwrite
        self._tmp: Path | None = None
        self._root: zarr.Group | None = None
        self._spec: dict[str, tuple[tuple[int, ...], np.dtype]] | None = None
        self._lowdim: dict[str, list[np.ndarray]] = {}
        self._images: dict[str, zarr.Array] = {}
        self._ends: list[int] = []
        self._infos: list[dict[str, Any]] = []
        self._n_steps = 0

    # -- context manager -------------------------------------------------------------------------------
    def __enter__(self) -> EpisodeWriter:
        if self.out.exists() and not self.overwrite:
            raise EpisodeFormatError(self.out, "already exists (pass overwrite=True to replace it)")
        self.out.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = temp_beside(self.out)
        self._root = zarr.open_group(str(self._tmp), mode="w-", zarr_format=2)
        self._root.require_group("data")
        self._root.require_group("meta")
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if exc_type is not None:
            self._discard()
            return
        try:
            self._finish()
        except BaseException:
            self._discard()
            raise

    @property
    def n_episodes(self) -> int:
        return len(self._ends)

    # -- writing ---------------------------------------------------------------------------------------
    def add_episode(self, data: Mapping[str, Any], info: Mapping[str, Any] | None = None) -> int:
        """Append one episode (dict key -> per-step array, all the same length); returns its index."""
        if self._root is None:
            raise RuntimeError("EpisodeWriter.add_episode outside its `with` block")
        index = len(self._ends)
        where = f"episode {index}"
        if not data:
            raise EpisodeFormatError(self.out, f"{where} has no arrays")
        arrays: dict[str, np.ndarray] = {}
        for key, value in data.items():
            if not isinstance(key, str) or not key or "/" in key or key.startswith("."):
                raise EpisodeFormatError(self.out, f"{where}: bad array name {key!r}")
            arr = np.asarray(value)
            if arr.ndim == 0:
                raise EpisodeFormatError(self.out, f"{where}: {key!r} is a scalar, not a per-step array")
            want = _KNOWN_DTYPES.get(key)
            if arr.dtype.kind not in "biuf":
                raise EpisodeFormatError(self.out, f"{where}: {key!r} has unsupported dtype {arr.dtype}")
            if want is not None and arr.dtype != want:
                arr = arr.astype(want)  # the card fixes these dtypes, e.g. float64 actions become float32
            if key == "img" and not is_image_array(arr.shape, arr.dtype):
                raise EpisodeFormatError(
                    self.out, f"{where}: 'img' must be (T, H, W, 3) uint8, got shape {arr.shape} dtype {arr.dtype}"
                )
            arrays[key] = arr
        lengths = {k: a.shape[0] for k, a in arrays.items()}
        if len(set(lengths.values())) != 1:
            raise EpisodeFormatError(self.out, f"{where}: per-step arrays differ in length: {lengths}")
        length = next(iter(lengths.values()))
        if length == 0:
            raise EpisodeFormatError(self.out, f"{where} has no steps")
        if "phase" in arrays:
            letters = str(self.attrs.get("phase_letters", DEFAULT_PHASE_LETTERS))
            if int(arrays["phase"].max()) >= len(letters):
                raise EpisodeFormatError(
                    self.out, f"{where}: 'phase' holds index {int(arrays['phase'].max())}, phase_letters is {letters!r}"
                )
        self._check_spec(arrays, where)

        start = self._n_steps
        for key, arr in arrays.items():
            if key in self._images:
                img = self._images[key]
                img.resize((start + length, *arr.shape[1:]))
                img[start : start + length] = arr
            else:
                self._lowdim[key].append(np.ascontiguousarray(arr))
        self._n_steps += length
        self._ends.append(self._n_steps)

        record: dict[str, Any] = {"env": self.attrs.get("env")}
        for k, v in dict(info or {}).items():
            record[str(k)] = _json_ready(v, f"{where}: info[{k!r}]", self.out)
        if "success" not in record and "success" in arrays:
            record["success"] = bool(arrays["success"].any())
        record["length"] = int(length)
        self._infos.append(record)
        return index

    def _check_spec(self, arrays: dict[str, np.ndarray], where: str) -> None:
        spec = {k: (a.shape[1:], a.dtype) for k, a in arrays.items()}
        if self._spec is None:
            self._spec = spec
            assert self._root is not None
            data = self._root["data"]
            for key, (trailing, dtype) in spec.items():
                if is_image_array((0, *trailing), dtype):
                    self._images[key] = data.create_array(
                        key,
                        shape=(0, *trailing),
                        chunks=(1, *trailing),
                        dtype=dtype,
                        compressors=_image_compressor(),
                        fill_value=0,
                    )
                else:
                    self._lowdim[key] = []
            return
        if set(spec) != set(self._spec):
            missing = sorted(set(self._spec) - set(spec))
            added = sorted(set(spec) - set(self._spec))
            raise EpisodeFormatError(
                self.out, f"{where}: arrays differ from episode 0 (missing {missing}, unexpected {added})"
            )
        for key, (trailing, dtype) in spec.items():
            want_shape, want_dtype = self._spec[key]
            if trailing != want_shape:
                what = "image size" if key in self._images else "step shape"
                raise EpisodeFormatError(
                    self.out, f"{where}: {key!r} {what} {trailing} differs from episode 0's {want_shape}"
                )
            if dtype != want_dtype:
                raise EpisodeFormatError(
                    self.out, f"{where}: {key!r} dtype {dtype} differs from episode 0's {want_dtype}"
                )

    # -- closing ---------------------------------------------------------------------------------------
    def _finish(self) -> None:
        assert self._root is not None and self._tmp is not None
        if not self._ends:
            raise EpisodeFormatError(self.out, "no episodes were written")
        data = self._root["data"]
        for key, parts in self._lowdim.items():
            arr = np.concatenate(parts, axis=0)
            row_bytes = max(1, arr.itemsize * math.prod(arr.shape[1:]))
            rows = max(1024, _LOWDIM_CHUNK_BYTES // row_bytes)
            data.create_array(
                key,
                shape=arr.shape,
                chunks=(min(rows, arr.shape[0]), *arr.shape[1:]),
                dtype=arr.dtype,
                compressors=_lowdim_compressor(),
                fill_value=0,
            )[...] = arr
        self._root["meta"].create_array(
            "episode_ends", shape=(len(self._ends),), chunks=(max(1, len(self._ends)),), dtype=np.int64,
            compressors=None, fill_value=0,
        )[...] = np.asarray(self._ends, dtype=np.int64)

        attrs: dict[str, Any] = {"dasip_format": FORMAT_VERSION, "phase_letters": DEFAULT_PHASE_LETTERS}
        attrs.update(self.attrs)
        img = self._images.get("img") or next(iter(self._images.values()), None)
        if img is not None and "image_size" not in attrs:
            h, w = img.shape[1:3]
            attrs["image_size"] = int(h) if h == w else [int(h), int(w)]
        attrs["episodes"] = self._infos
        self._root.attrs.update(attrs)

        swap_in(self._tmp, self.out)  # an old store (overwrite) is moved aside first: never a half-old mix
        self._tmp = None

    def _discard(self) -> None:
        if self._tmp is not None:
            shutil.rmtree(self._tmp, ignore_errors=True)
            self._tmp = None


class EpisodeStore:
    """Read access to a store in the replay-buffer layout (ours, or any Diffusion Policy zarr)."""

    def __init__(self, path: Path, root: zarr.Group) -> None:
        self.path = path
        self._root = root
        self._data: zarr.Group = root["data"]
        self._arrays: dict[str, zarr.Array] = {k: self._data[k] for k in sorted(self._data.array_keys())}
        self._cache: dict[str, np.ndarray] = {}
        self._image_keys = [k for k, a in self._arrays.items() if is_image_array(a.shape, a.dtype)]
        self.episode_ends = np.asarray(root["meta/episode_ends"][...], dtype=np.int64)
        self.attrs: dict[str, Any] = dict(root.attrs)
        self.episodes = self._episode_infos()

    @classmethod
    def open(cls, path: str | Path) -> EpisodeStore:
        """Open a store; raises EpisodeFormatError if `path` is not a readable replay-buffer zarr."""
        p = Path(path)
        if not p.exists():
            raise EpisodeFormatError(p, "does not exist")
        try:
            root = zarr.open_group(str(p), mode="r")
        except Exception as exc:  # zarr raises several types for "not a group"
            raise EpisodeFormatError(p, f"not a zarr group ({type(exc).__name__}: {exc})") from None
        if "data" not in root or not isinstance(root["data"], zarr.Group):
            raise EpisodeFormatError(p, "has no 'data' group (expected the replay-buffer layout data/, meta/)")
        if "meta" not in root or "episode_ends" not in root["meta"]:
            raise EpisodeFormatError(p, "has no meta/episode_ends")
        try:
            store = cls(p, root)
        except EpisodeFormatError:
            raise
        except Exception as exc:
            raise EpisodeFormatError(p, f"unreadable ({type(exc).__name__}: {exc})") from None
        store._validate()
        return store

    def _validate(self) -> None:
        ends = self.episode_ends
        if ends.ndim != 1:
            raise EpisodeFormatError(self.path / "meta/episode_ends", f"must be 1-D, has shape {ends.shape}")
        if len(ends) and (ends[0] <= 0 or np.any(np.diff(ends) <= 0)):
            raise EpisodeFormatError(self.path / "meta/episode_ends", "must be strictly increasing and positive")
        if not self._arrays:
            raise EpisodeFormatError(self.path / "data", "holds no arrays")
        for key, arr in self._arrays.items():
            if arr.ndim == 0 or arr.shape[0] != self.n_steps:
                raise EpisodeFormatError(
                    self.path / "data" / key,
                    f"has {arr.shape[0] if arr.ndim else 0} steps, meta/episode_ends says {self.n_steps}",
                )

    def _episode_infos(self) -> list[EpisodeInfo]:
        recorded = self.attrs.get("episodes")
        if not isinstance(recorded, list) or len(recorded) != len(self.episode_ends):
            recorded = [{} for _ in self.episode_ends]  # a foreign zarr: positions only
        infos = []
        start = 0
        for i, (stop, rec) in enumerate(zip(self.episode_ends.tolist(), recorded, strict=True)):
            rec = dict(rec) if isinstance(rec, dict) else {}
            rec.pop("length", None)  # derived from episode_ends, never trusted twice
            known = {k: rec.pop(k, None) for k in _INFO_FIELDS}
            infos.append(
                EpisodeInfo(
                    index=i, start=start, stop=int(stop),
                    env=known["env"] if known["env"] is not None else self.attrs.get("env"),
                    seed=known["seed"], expert=known["expert"], success=known["success"], extra=rec,
                )
            )
            start = int(stop)
        return infos

    # -- shape of the store ----------------------------------------------------------------------------
    @property
    def n_episodes(self) -> int:
        return len(self.episode_ends)

    @property
    def n_steps(self) -> int:
        return int(self.episode_ends[-1]) if len(self.episode_ends) else 0

    @property
    def keys(self) -> list[str]:
        return list(self._arrays)

    @property
    def image_keys(self) -> list[str]:
        return list(self._image_keys)

    @property
    def lowdim_keys(self) -> list[str]:
        return [k for k in self._arrays if k not in self._image_keys]

    @property
    def phase_letters(self) -> str:
        return str(self.attrs.get("phase_letters", DEFAULT_PHASE_LETTERS))

    def __len__(self) -> int:
        return self.n_episodes

    def __repr__(self) -> str:
        return f"EpisodeStore({str(self.path)!r}, episodes={self.n_episodes}, steps={self.n_steps}, keys={self.keys})"

    # -- access ----------------------------------------------------------------------------------------
    def _episode(self, i: int) -> EpisodeInfo:
        if not -self.n_episodes <= i < self.n_episodes:
            raise IndexError(f"{self.path}: episode {i} out of range (store has {self.n_episodes})")
        return self.episodes[i]

    def _key(self, key: str) -> zarr.Array:
        try:
            return self._arrays[key]
        except KeyError:
            raise KeyError(f"{self.path}: no array {key!r} (has {self.keys})") from None

    def episode_slice(self, i: int) -> slice:
        ep = self._episode(i)
        return slice(ep.start, ep.stop)

    def array(self, key: str) -> zarr.Array:
        """The whole array of `key`, lazily (a zarr array: slice it to read)."""
        return self._key(key)

    def load(self, keys: Iterable[str] | None = None) -> dict[str, np.ndarray]:
        """Read whole arrays into memory in one call (default: every low-dim array), e.g. for training."""
        wanted = self.lowdim_keys if keys is None else list(keys)
        return {k: self._cached(k) for k in wanted}

    def _cached(self, key: str) -> np.ndarray:
        arr = self._cache.get(key)
        if arr is None:
            arr = np.asarray(self._key(key)[...])
            self._cache[key] = arr
        return arr

    def episode(self, i: int, keys: Iterable[str] | None = None) -> dict[str, np.ndarray]:
        """All arrays of episode `i` (or only `keys`), in memory."""
        sl = self.episode_slice(i)
        out = {}
        for k in self.keys if keys is None else list(keys):
            out[k] = self._cached(k)[sl] if k in self._cache else np.asarray(self._key(k)[sl])
        return out

    def frame(self, i: int, t: int, key: str = "img") -> np.ndarray:
        """Image `key` at step `t` of episode `i`: (H, W, 3) uint8."""
        ep = self._episode(i)
        if not 0 <= t < ep.length:
            raise IndexError(f"{self.path}: step {t} out of range for episode {ep.index} (length {ep.length})")
        arr = self._key(key)
        if key not in self._image_keys:
            raise KeyError(f"{self.path}: {key!r} is not an image array")
        return np.asarray(arr[ep.start + t])

    def window(self, key: str, i: int, start: int, length: int) -> np.ndarray:
        """Steps start .. start+length-1 of episode `i`; steps outside the episode repeat its first/last step.

        Policy training samples observation and action windows that may run off either end of an episode.
        """
        if length <= 0:
            raise ValueError(f"window length must be positive, got {length}")
        ep = self._episode(i)
        steps = np.clip(np.arange(start, start + length), 0, ep.length - 1) + ep.start
        lo, hi = int(steps[0]), int(steps[-1]) + 1
        if key not in self._image_keys:
            return self._cached(key)[steps]
        block = np.asarray(self._key(key)[lo:hi])
        return block[steps - lo]
