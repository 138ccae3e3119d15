"""A progress bar on stderr showing frames/s: a thin adapter over tqdm (``tqdm.auto``).

The application reports progress as ``progress(done, total)`` calls (see
:func:`~torchconic.app.tracking.track_folder`); :class:`ProgressBar` turns them into a tqdm bar.
On a terminal the bar is redrawn in place; in a notebook it is tqdm's widget (when ipywidgets is
installed); otherwise (a log file, a pipe) a plain line is printed about every tenth of the work
and at the end, instead of tqdm's carriage-return redraws that a log would pile onto one line.

Example:
    >>> bar = ProgressBar("fit")
    >>> for done in range(1, 11):
    ...     bar(done, 10)
    >>> bar.close()
"""
from __future__ import annotations

import sys
from typing import IO, Optional

from tqdm import autonotebook, std
from tqdm.auto import tqdm

__all__ = ["ProgressBar"]


class _Lines:
    """A stream for tqdm that turns each redraw (``"\\r" + text + padding``) into one line of text."""

    def __init__(self, stream: IO[str]):
        self.stream = stream

    def write(self, text: str) -> None:
        line = text.replace("\r", "").rstrip()
        if line:  # tqdm's erasing writes (spaces, "\r", the final "\n") leave nothing
            self.stream.write(line + "\n")

    def flush(self) -> None:
        self.stream.flush()


class ProgressBar:
    """Call ``bar(done, total)`` as work progresses; the rate counts only work done since the first call.

    Args:
        label: shown before the counts, e.g. ``"fit 3/8 [######..] 2.50 frames/s, 00:02 left"``.
        stream: where to draw (default: ``sys.stderr`` at the first call).
        width: the bar's width in characters.
    """

    def __init__(self, label: str = "", stream: Optional[IO[str]] = None, width: int = 24):
        self.label, self.width, self.stream = label, width, stream
        self._bar: Optional[tqdm] = None

    def _open(self, done: int, total: int) -> tqdm:
        stream = self.stream if self.stream is not None else sys.stderr
        # A notebook's tqdm draws a widget, so only the console's needs the line-per-update form.
        lines = not getattr(stream, "isatty", lambda: False)() and autonotebook.tqdm is std.tqdm
        return tqdm(
            total=total, initial=done, file=_Lines(stream) if lines else stream, ascii=".#",
            # rate_noinv: frames/s even below 1 frame/s (tqdm's rate_fmt would switch to s/frame)
            bar_format=f"{self.label} {{n_fmt}}/{{total_fmt}} [{{bar:{self.width}}}] {{rate_noinv_fmt}}, "
                       "{remaining} left",
            unit=" frames", smoothing=0,  # smoothing 0: the mean rate since the first call, not a moving one
            # In a log, about ten lines: every tenth of the work; no time-based redraws (tqdm's monitor
            # thread would otherwise print every frame once a frame takes longer than maxinterval).
            mininterval=0 if lines else 0.1, miniters=max(1, (total - done) // 10) if lines else None,
            maxinterval=float("inf") if lines else 10.0,
            leave=not lines)  # a log's last line is already the final count; nothing to erase or repeat

    def __call__(self, done: int, total: int) -> None:
        if self._bar is None:
            self._bar = self._open(done, total)
            return
        if total != self._bar.total:
            self._bar.total = total
        if not self._bar.update(done - self._bar.n) and done >= total:
            self._bar.refresh()  # the final count is always shown, whatever the redraw interval skipped

    def clear(self) -> None:
        """Erase the bar's line (before another message) on a terminal; it is redrawn at the next call."""
        if self._bar is not None:
            self._bar.clear()

    def close(self) -> None:
        """End the bar (its line stays on a terminal); calling it again does nothing."""
        if self._bar is not None:
            self._bar.close()
