"""Write a native store out in other layouts: LeRobot v3.0 (policy/episodes/lerobot.py) and a Diffusion Policy
replay-buffer zarr."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

from policy.episodes.errors import EpisodeFormatError
from policy.episodes.lerobot import export_lerobot
from policy.episodes.store import EpisodeStore, EpisodeWriter

__all__ = ["export_lerobot", "export_zarr"]


def export_zarr(
    store: EpisodeStore | str | Path,
    out: str | Path,
    *,
    keys: Iterable[str] | None = None,
    overwrite: bool = False,
) -> Path:
    """Copy `store` (or only `keys` of it) to a new zarr in DP's replay-buffer layout (zarr format 2), episode
    by episode, with per-episode info and attrs. DP's ReplayBuffer reads data/* and meta/episode_ends."""
    st = store if isinstance(store, EpisodeStore) else EpisodeStore.open(store)
    wanted = list(st.keys if keys is None else keys)
    unknown = [k for k in wanted if k not in st.keys]
    if unknown:
        raise EpisodeFormatError(st.path, f"has no arrays {unknown} (has {st.keys})")
    if not wanted:
        raise EpisodeFormatError(st.path, "no arrays chosen to export")
    attrs = {k: v for k, v in st.attrs.items() if k != "episodes"}
    raw = st.attrs.get("episodes") if isinstance(st.attrs.get("episodes"), list) else None
    with EpisodeWriter(out, attrs=attrs, overwrite=overwrite) as w:
        for i in range(st.n_episodes):
            info = dict(raw[i]) if raw and len(raw) == st.n_episodes else {}
            info.pop("length", None)
            w.add_episode(st.episode(i, wanted), info=info)
    return Path(out)
