"""Motion context: the moments around a frame, from the episode store's every step, at the recorded rate.

A phase depends on motion (is the disk pushing the T, or a gap away?), which a still cannot show. The labelling
page plays the steps within +-`seconds` of the frame; they come from the import's own episode store
(`datasets/<store_dir>`, all steps, not only the sampled frames), encoded like frame images (PNG up to 256 px,
JPEG above). Nothing here runs on the queue's path: the page asks for a clip only when the annotator plays it.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from app.core.config import Settings
from app.core.db import Database
from app.models import Dataset, Episode
from app.services import images
from app.services.errors import NotFound

SECONDS_DEFAULT = 1.0
SECONDS_MAX = 5.0
MAX_STEPS = 101  # a clip's length cap, whatever the rate
DEFAULT_FPS = 10.0
_OPEN_STORES = 8  # episode stores kept open (zarr metadata is read once per store)


@dataclass(frozen=True)
class EpisodeRef:
    """Where an episode's steps are: its store, its number there, its length and rate, the image array."""

    store: Path
    source_index: int
    length: int
    fps: float
    image_key: str


_stores: OrderedDict[Path, Any] = OrderedDict()
_stores_lock = threading.Lock()


def _open(path: Path) -> Any:
    from policy.episodes import EpisodeStore  # zarr stays out of processes that never play a clip

    with _stores_lock:
        store = _stores.get(path)
        if store is not None:
            _stores.move_to_end(path)
            return store
    store = EpisodeStore.open(path)
    with _stores_lock:
        _stores[path] = store
        while len(_stores) > _OPEN_STORES:
            _stores.popitem(last=False)
    return store


def episode_ref(db: Database, settings: Settings, episode_id: int) -> EpisodeRef:
    """The episode's store facts (cached per database: an imported store never changes)."""
    cache = db.cache.setdefault("episode_refs", {})
    hit = cache.get(episode_id)
    if hit is not None:
        return hit
    with db.read() as session:
        episode = session.get(Episode, episode_id)
        if episode is None:
            raise NotFound(f"no episode with id {episode_id}")
        dataset = session.get(Dataset, episode.dataset_id)
    path = settings.datasets_dir / dataset.store_dir  # a generated folder name, never from the request
    if not path.is_dir():
        raise NotFound(f"the episode store of episode {episode_id} is missing on the server")
    store = _open(path)
    keys = store.image_keys
    if not keys:
        raise NotFound(f"episode {episode_id} has no images in its store")
    ref = EpisodeRef(path, episode.source_index, episode.length or store.episodes[episode.source_index].length,
                     float(store.attrs.get("fps") or DEFAULT_FPS), "img" if "img" in keys else keys[0])
    cache[episode_id] = ref
    if len(cache) > 20_000:
        cache.clear()
    return ref


def step_url(episode_id: int, t: int) -> str:
    return f"/api/episodes/{episode_id}/steps/{t}/image"


def clip(db: Database, settings: Settings, episode_id: int, center: int, seconds: float = SECONDS_DEFAULT) -> dict[str, Any]:
    """The steps within +-seconds of `center` (at the recorded rate, cut at the episode's ends)."""
    ref = episode_ref(db, settings, episode_id)
    if not 0 <= center < ref.length:
        raise NotFound(f"episode {episode_id} has no step {center} (it has {ref.length})")
    half = min(round(ref.fps * seconds), MAX_STEPS // 2)
    start, stop = max(0, center - half), min(ref.length - 1, center + half)
    return {
        "episode_id": episode_id, "fps": ref.fps, "center": center, "start": start, "stop": stop,
        "steps": [{"index": t, "image_url": step_url(episode_id, t), "offset_s": round((t - center) / ref.fps, 3)}
                  for t in range(start, stop + 1)],
    }


def step_image(db: Database, settings: Settings, episode_id: int, t: int) -> tuple[bytes, str]:
    """(encoded image, media type) of step `t` of the episode."""
    ref = episode_ref(db, settings, episode_id)
    if not 0 <= t < ref.length:
        raise NotFound(f"episode {episode_id} has no step {t} (it has {ref.length})")
    data, ext = images.encode(_open(ref.store).frame(ref.source_index, t, ref.image_key))
    return data, images.EXTENSIONS[ext]
