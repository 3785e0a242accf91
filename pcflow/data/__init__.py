"""Episodes, the episode store, interop formats and torch datasets."""

from pcflow.data.batch import TransitionBatch
from pcflow.data.episode import Episode

__all__ = ["Episode", "TransitionBatch"]
