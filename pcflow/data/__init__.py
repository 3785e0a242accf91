"""Episodes, the episode store, interop formats and torch datasets.

Heavy parts load when used: zarr (the store), OpenCV (estimated flow, video),
tifffile / imageio-ffmpeg (the paper format), MuJoCo (``pcflow.sim``).
"""

from pcflow.data.batch import TransitionBatch
from pcflow.data.episode import Episode
from pcflow.data.store import EpisodeStore, EpisodeStoreError
from pcflow.data.window import Window

__all__ = ["Episode", "EpisodeStore", "EpisodeStoreError", "TransitionBatch", "Window"]
