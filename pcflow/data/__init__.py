"""Episodes, the episode store, interop formats (the paper's, your own robot's recordings) and torch datasets.

Heavy parts load when used: zarr (the store), OpenCV (estimated flow, video),
tifffile / imageio-ffmpeg (the paper format), MuJoCo (``pcflow.sim``),
transformers (depth from a model, ``pcflow.data.recording``).
"""

from pcflow.data.batch import TransitionBatch
from pcflow.data.episode import Episode
from pcflow.data.recording import read_recording_episode, write_recording_episode
from pcflow.data.store import EpisodeStore, EpisodeStoreError
from pcflow.data.window import Window

__all__ = ["Episode", "EpisodeStore", "EpisodeStoreError", "TransitionBatch", "Window", "read_recording_episode",
           "write_recording_episode"]
