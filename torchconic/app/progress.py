"""A small progress bar on stderr showing frames/s (no dependency).

On a terminal the bar is redrawn in place after every frame; otherwise (a log file, a pipe)
a line is printed about every tenth of the work and at the end.

Example:
    >>> bar = ProgressBar("fit")
    >>> for done in range(1, 11):
    ...     bar(done, 10)
    >>> bar.close()
"""
from __future__ import annotations

import sys
import time
from typing import IO, Optional

__all__ = ["ProgressBar"]


class ProgressBar:
    """Call ``bar(done, total)`` as work progresses; the rate counts only work done since the first call."""

    def __init__(self, label: str = "", stream: Optional[IO[str]] = None, width: int = 24):
        self.label, self.width = label, width
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._start: Optional[float] = None
        self._first = 0
        self._printed = -1
        self._drawn = False

    def __call__(self, done: int, total: int) -> None:
        now = time.perf_counter()
        if self._start is None:
            self._start, self._first = now, done
        elapsed = now - self._start
        rate = (done - self._first) / elapsed if elapsed > 0 and done > self._first else None
        step = max(1, total // 10)
        if not self.tty and done != total and (done - self._first) // step == self._printed:
            return
        self._printed = (done - self._first) // step
        filled = self.width * done // total if total else self.width
        text = f"{self.label} {done}/{total} [{'#' * filled}{'.' * (self.width - filled)}]"
        if rate is not None:
            text += f" {rate:.2f} frames/s"
            if done < total:
                text += f", {(total - done) / rate:.0f} s left"
        if self.tty:
            self.stream.write("\r\033[K" + text)
            self._drawn = True
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def clear(self) -> None:
        """Erase the bar's line (before another message) on a terminal."""
        if self.tty and self._drawn:
            self.stream.write("\r\033[K")
            self.stream.flush()

    def close(self) -> None:
        """End the bar's line on a terminal."""
        if self.tty and self._drawn:
            self.stream.write("\n")
            self.stream.flush()
            self._drawn = False
