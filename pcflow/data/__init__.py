"""Episodes, the episode store, interop formats and torch datasets."""

from pcflow.data.episode import Episode

__all__ = ["Episode"]
