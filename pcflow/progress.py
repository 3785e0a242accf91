"""Progress that reads well in a terminal and in a log.

On a terminal, jobs show a tqdm bar redrawn in place. Anywhere else (output
redirected to a file, CI, a notebook's captured stream) a redrawn bar becomes
hundreds of carriage-return frames in the log; there the same bar prints one
plain line at most every ``LOG_INTERVAL_S`` seconds (and its last state),
so a log of an hour-long run holds a few hundred readable lines.
"""

from __future__ import annotations

import sys
from typing import IO

__all__ = ["LOG_INTERVAL_S", "progress_bar"]

#: seconds between progress lines when the output is not a terminal
LOG_INTERVAL_S = 30.0


class _Lines:
    """A stream for tqdm that turns each redraw into one line (tqdm starts redraws with ``\\r``)."""

    def __init__(self, stream: IO[str]) -> None:
        self.stream = stream

    def write(self, text: str) -> None:
        line = text.replace("\r", "").strip()
        if line:
            self.stream.write(line + "\n")

    def flush(self) -> None:
        self.stream.flush()


def progress_bar(iterable=None, *, total: int | None = None, initial: int = 0, desc: str = "", unit: str = "it",
                 disable: bool = False, stream: IO[str] | None = None):
    """A ``tqdm`` bar over ``iterable`` (or updated by hand with ``total``) that suits where it is shown.

    ``stream`` defaults to stderr. On a terminal: a bar redrawn in place. Otherwise: a line every
    ``LOG_INTERVAL_S`` seconds. Call ``set_postfix(..., refresh=False)`` on it, so that a postfix
    does not force a line per step.
    """
    from tqdm import tqdm

    stream = sys.stderr if stream is None else stream
    if stream.isatty():
        return tqdm(iterable, total=total, initial=initial, desc=desc, unit=unit, disable=disable, file=stream,
                    dynamic_ncols=True)
    return tqdm(iterable, total=total, initial=initial, desc=desc, unit=unit, disable=disable, file=_Lines(stream),
                mininterval=LOG_INTERVAL_S, maxinterval=LOG_INTERVAL_S, ncols=120, ascii=True)
