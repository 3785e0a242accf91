"""Progress bars: redrawn in place on a terminal, a few plain lines in a log."""

import io

from pcflow.progress import LOG_INTERVAL_S, progress_bar


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_a_log_gets_plain_lines_not_redrawn_frames():
    log = io.StringIO()
    bar = progress_bar(total=500, desc="train", unit="step", stream=log)
    for step in range(500):
        bar.update(1)
        bar.set_postfix({"loss": f"{1 / (step + 1):.4f}"}, refresh=False)
    bar.close()
    text = log.getvalue()
    assert "\r" not in text
    lines = text.splitlines()
    # a fast loop is well inside one LOG_INTERVAL_S: the first and the final state only
    assert 1 <= len(lines) <= 3, lines
    assert lines[-1].startswith("train: 100%") and "500/500" in lines[-1]
    assert LOG_INTERVAL_S >= 10


def test_a_terminal_gets_a_bar_redrawn_in_place():
    terminal = Terminal()
    for _ in progress_bar(range(50), desc="eval", stream=terminal):
        pass
    assert "\r" in terminal.getvalue()  # the bar is redrawn over itself
