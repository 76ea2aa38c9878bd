"""ropotter_core.data: the episode schema, the zarr store, the recorder and headless replay."""

from ropotter_core.data.recorder import EpisodeInfo, Recorder
from ropotter_core.data.store import EpisodeStore, StoreError

__all__ = ["EpisodeInfo", "EpisodeStore", "Recorder", "StoreError"]
