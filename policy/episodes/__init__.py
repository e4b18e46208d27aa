"""The episode store (zarr, Diffusion Policy's replay-buffer layout), importers, exporters, frame extraction.

See docs/episodes.md.
"""

from policy.episodes.errors import EpisodeFormatError
from policy.episodes.store import EpisodeInfo, EpisodeStore, EpisodeWriter

__all__ = ["EpisodeFormatError", "EpisodeInfo", "EpisodeStore", "EpisodeWriter"]
