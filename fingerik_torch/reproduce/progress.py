"""A tiny progress bar on stderr, redrawn in place on a terminal, a few plain lines otherwise.

On a terminal a background thread redraws the bar twice a second, so that its clock runs on while
one long step (a whole learning run) is under way.
"""

from __future__ import annotations

import sys
import threading
import time
from types import TracebackType
from typing import TextIO

__all__ = ["Progress"]

_WIDTH = 30
_PLAIN_STEPS = 4  # lines written at 25 %, 50 %, 75 % and 100 % when stderr is not a terminal
_REDRAW_SECONDS = 0.5


class Progress:
    """``with Progress(total, "label") as bar: ... bar.advance(note="index")``.

    Args:
        total: the number of steps; the bar is full after ``total`` calls of ``advance``.
        label: shown before the bar.
        stream: where the bar is drawn (stderr by default).
        enabled: False draws nothing.
    """

    def __init__(self, total: int, label: str, stream: TextIO | None = None, enabled: bool = True) -> None:
        self.total, self.label, self.enabled = max(int(total), 1), label, enabled
        self.stream = sys.stderr if stream is None else stream
        self.done, self.note, self._plain_shown = 0, "", 0
        self._start = time.perf_counter()
        self._terminal = bool(getattr(self.stream, "isatty", lambda: False)())
        self._lock, self._stop = threading.Lock(), threading.Event()
        self._clock = threading.Thread(target=self._redraw, name="progress-clock", daemon=True)

    def __enter__(self) -> Progress:
        self._draw()
        if self.enabled and self._terminal:
            self._clock.start()
        return self

    def __exit__(
        self, kind: type[BaseException] | None, error: BaseException | None, traceback: TracebackType | None
    ) -> None:
        if self.enabled and self._terminal:
            self._stop.set()
            self._clock.join()
            self.stream.write("\n")
            self.stream.flush()

    def _redraw(self) -> None:
        while not self._stop.wait(_REDRAW_SECONDS):
            self._draw()

    def advance(self, steps: int = 1, note: str = "") -> None:
        """Count ``steps`` more steps done; ``note`` says what is running now."""
        self.done, self.note = min(self.done + steps, self.total), note
        self._draw()

    def line(self) -> str:
        """The bar as text: ``label [#####.....] 3/6 50% 1.2s note``."""
        filled = _WIDTH * self.done // self.total
        elapsed = time.perf_counter() - self._start
        percent = 100 * self.done // self.total
        bar = "#" * filled + "." * (_WIDTH - filled)
        return f"{self.label} [{bar}] {self.done}/{self.total} {percent:3d}% {elapsed:5.1f}s {self.note}".rstrip()

    def _draw(self) -> None:
        if not self.enabled:
            return
        with self._lock:
            if self._terminal:
                self.stream.write("\r\x1b[K" + self.line())
            else:
                reached = _PLAIN_STEPS * self.done // self.total
                if reached <= self._plain_shown:
                    return
                self._plain_shown = reached
                self.stream.write(self.line() + "\n")
            self.stream.flush()
