"""pcflow's user errors: one base class, ``PcflowError``, for input the user can fix.

A ``PcflowError`` means "this file, folder, checkpoint or option cannot be
used as it is", never "pcflow has a bug". Its message names the file (or
option), says what is wrong and what arrived, and ends with the likely fix.
``pcflow`` (the command line) prints such errors as one line and exits with
status 2; every other exception keeps its traceback (see
``docs/reliability.md``, "Files and checkpoints").

It subclasses ``ValueError``, so code that caught ``ValueError`` around
pcflow's readers keeps working. The subclasses say which kind of thing is bad:

* ``EpisodeStoreError``: an episode store or a
  paper-format folder (defined beside the store; a subclass of this class);
* ``CheckpointError``: a world-model or trainer checkpoint;
* ``OutputFolderError``: a job's ``--out`` that it must not write into;
* ``FolderLockedError``: a folder another job is writing (``pcflow.locks``);
* ``DiskFullError``: a write that failed for want of space, quota or a writable file system.

This module imports nothing heavy: ``import pcflow.errors`` stays cheap.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["PcflowError", "CheckpointError", "DiskFullError", "FolderLockedError", "OutputFolderError", "file_message"]


class PcflowError(ValueError):
    """Input the user can fix (a file, folder, checkpoint or option); the message names it and the fix.

    ``path`` (optional) is the file or folder at fault.
    """

    def __init__(self, message: str, path: str | Path | None = None) -> None:
        super().__init__(message)
        self.path = None if path is None else Path(path)


class CheckpointError(PcflowError):
    """A world-model or trainer checkpoint that cannot be loaded: damaged, truncated, hand-edited or foreign."""


class OutputFolderError(PcflowError):
    """A job's output folder it refuses to write into (a file, or a folder holding someone else's files)."""


class FolderLockedError(PcflowError):
    """A folder another process is writing: a second writer would interleave its files with the first's."""


class DiskFullError(PcflowError):
    """A job's write failed for want of space (``ENOSPC``), quota (``EDQUOT``) or a writable file system
    (``EROFS``); the message says what was finished and kept, and how to resume."""


def file_message(path: str | Path, problem: str, fix: str) -> str:
    """The one layout of file errors: ``"<path> <problem>: <fix>"``.

    ``problem`` says what is wrong and what arrived (``"is not valid JSON (...)"``),
    ``fix`` what to do about it (``"re-save the checkpoint"``).
    """
    return f"{path} {problem}: {fix}"
