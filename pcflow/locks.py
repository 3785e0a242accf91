"""One writer per folder: the exclusive lock every job that writes a folder holds while it writes.

A job takes ``writer_lock`` on its output folder (a store, a run, a report) once it has checked
that it may write there and before it writes anything; a second job that asks for the same folder is
refused at once with ``FolderLockedError``, naming the folder and the process
that holds it. Readers (``pcflow eval`` reading a run or a store, ``pcflow view``) take no lock: what
they read is written atomically (whole episodes and checkpoints are renamed into place).

The lock is an OS file lock (``flock``) on ``FOLDER/.pcflow.lock``. The kernel drops it when the
process ends, however it ends (a crash, ``kill -9``), so a killed job never leaves a stale lock:
the file stays behind, and a later job simply locks it again. On network file systems ``flock`` is
as good as the server's locking: Linux NFS clients emulate it with POSIX byte-range locks, which
NFSv4 servers (and v3 servers running lockd) honour across machines; where the server does not
lock (some FUSE and object-store mounts), two machines are not kept apart, only the processes on
one of them.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import socket
import sys
import time
from collections.abc import Iterator
from pathlib import Path

from pcflow.errors import FolderLockedError

__all__ = ["LOCK_NAME", "folder_entries", "lock_holder", "writer_lock"]

LOCK_NAME = ".pcflow.lock"


def folder_entries(folder: str | Path) -> list[Path]:
    """The entries of ``folder`` besides its writer lock (what "is this folder empty?" checks look at)."""
    return sorted(p for p in Path(folder).iterdir() if p.name != LOCK_NAME)


def lock_holder(folder: str | Path) -> dict | None:
    """What ``FOLDER/.pcflow.lock`` says about its last holder (``pid``, ``job``, ``host``, ``started``), or
    None when there is no readable record. It does not tell whether the lock is held."""
    try:
        return json.loads((Path(folder) / LOCK_NAME).read_text())
    except (OSError, ValueError):
        return None


def _describe(holder: dict | None) -> str:
    if not holder:
        return "another process"
    started = holder.get("started")
    when = time.strftime(" since %Y-%m-%d %H:%M:%S", time.localtime(started)) if started else ""
    return f"{holder.get('job', 'a pcflow job')} (pid {holder.get('pid', '?')} on {holder.get('host', '?')}{when})"


@contextlib.contextmanager
def writer_lock(folder: str | Path, job: str | None = None) -> Iterator[Path]:
    """Hold the exclusive writer lock of ``folder`` (created if missing) for the ``with`` block.

    ``job`` names the writer for the message a second writer gets (default: this command line). Raises
    ``FolderLockedError`` at once when another process holds it. A job that fails
    (refuses its options, say) takes back what the lock added: the lock file it created, and the
    folder, when the lock created it and it is still empty. Take it once per job (it is not re-entrant).
    """
    folder = Path(folder)
    new_folder = not folder.exists()
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / LOCK_NAME
    new_file = not path.exists()
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    locked = False
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            if e.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise
            raise FolderLockedError(
                f"{folder} is being written by {_describe(lock_holder(folder))}: one writer at a time, or their "
                "files would interleave; wait for it to finish (or stop it: what it finished is kept) and run "
                "this command again", folder) from None
        record = {"pid": os.getpid(), "job": job or "pcflow " + " ".join(sys.argv[1:2]).strip(),
                  "host": socket.gethostname(), "started": time.time()}
        locked = True
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(record) + "\n").encode(), 0)
        yield folder
    except BaseException:
        if locked and new_file:
            path.unlink(missing_ok=True)
            if new_folder and not any(folder.iterdir()):
                folder.rmdir()
        raise
    finally:
        os.close(fd)  # closing the descriptor drops the lock
