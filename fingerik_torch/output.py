"""What the applications (the command line, the reproduction, the benchmark) share: output files written
all or nothing, the progress bar on stderr, and the one-line errors of a command line.

Output files: each under a temporary name beside its destination, renamed at the end.

Inside ``with output_files() as files:`` every file written through this module (``write_atomic``,
``write_text``, ``write_json``, ``save_figure``, or a path from ``files.stage``) goes to a temporary
``.<name>.*.tmp`` beside its destination; when the block ends without an error every one is renamed
onto its destination (``os.replace`` within one folder: atomic on POSIX and Windows), and when it ends
with an error every temporary file is removed, so a failed run leaves the previous outputs as they
were and no file that looks like a result. Blocks nest: an inner one joins the outer one, and the
files are renamed when the outermost one ends. Outside any block each file is its own set.

An output whose destination is one of the run's inputs (the same path, a symbolic link to it, or a hard
link of it) is refused before anything is written, and the inputs are never written to: a renamed file
replaces a name in its folder, not the contents of a file another name still points to (a memory-mapped
input keeps the contents it had).
"""

from __future__ import annotations

import argparse
import contextlib
import contextvars
import json
import os
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from types import TracebackType
from typing import Any, BinaryIO, NoReturn, TextIO

__all__ = [
    "USAGE_ERROR",
    "OneLineErrorParser",
    "OutputError",
    "OutputFiles",
    "Progress",
    "discarded_note",
    "output_files",
    "prepare_output_dir",
    "save_figure",
    "write_atomic",
    "write_json",
    "write_text",
]

_ACTIVE: contextvars.ContextVar[OutputFiles | None] = contextvars.ContextVar("fingerik_output_files", default=None)
_DISCARDED = "_fingerik_discarded_outputs"  # set on an error that ended a set of outputs: what it discarded


class OutputError(Exception):
    """An output path that cannot be written; its message is one line for the command line."""


def prepare_output_dir(path: str | os.PathLike[str]) -> Path:
    """Create the folder ``path`` (and its parents) and check that a file can be written in it.

    Raises:
        OutputError: ``path`` is a file, lies under a file, or its folder is not writable.
    """
    folder = Path(path)
    if folder.exists() and not folder.is_dir():
        raise OutputError(f"output path {str(folder)!r} is a file, expected a folder")
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as error:
        reason = error.strerror or type(error).__name__
        raise OutputError(f"cannot write to output folder {str(folder)!r}: {reason}") from None
    return folder


class OutputFiles:
    """The outputs of one run: destinations, their temporary files, and the inputs they must not replace."""

    def __init__(self) -> None:
        self._staged: dict[Path, Path] = {}  # destination -> its temporary file beside it
        self._removed: list[Path] = []  # stale outputs of an earlier run, removed at commit
        self._inputs: list[Path] = []

    def add_inputs(self, paths: Iterable[str | os.PathLike[str]]) -> None:
        """Files the run reads: refused as destinations (checked against what is staged so far too)."""
        for path in paths:
            path = Path(path)
            self._inputs.append(path)
            for destination in (*self._staged, *self._removed):
                self._check(destination, [path])

    def stage(self, path: str | os.PathLike[str]) -> Path:
        """A new empty temporary file beside ``path`` that becomes ``path`` at commit; returns its path.

        Raises:
            OutputError: ``path`` is (or links to) an input of the run.
        """
        destination = Path(path)
        self._check(destination, self._inputs)
        if destination in self._staged:
            return self._staged[destination]
        handle, temporary = tempfile.mkstemp(dir=destination.parent, prefix=f".{destination.name}.", suffix=".tmp")
        os.close(handle)
        self._staged[destination] = Path(temporary)
        return self._staged[destination]

    def remove_at_commit(self, path: str | os.PathLike[str]) -> None:
        """Remove ``path`` (if present) when the outputs are committed: an earlier run's file that this run replaces
        by others, so that the folder holds one run's outputs."""
        destination = Path(path)
        self._check(destination, self._inputs)
        self._removed.append(destination)

    def write(self, path: str | os.PathLike[str], write: Callable[[BinaryIO], Any]) -> Path:
        """Call ``write(file)`` on the temporary file of ``path``; returns ``path``."""
        with open(self.stage(path), "wb") as file:
            write(file)
        return Path(path)

    @property
    def destinations(self) -> list[Path]:
        return list(self._staged)

    def _check(self, destination: Path, inputs: Iterable[Path]) -> None:
        for source in inputs:
            if _same_file(destination, source):
                raise OutputError(
                    f"output {str(destination)!r} is the input {str(source)!r} (or a link to it); "
                    "choose another output folder"
                )

    def commit(self) -> None:
        """Flush every temporary file to disk, then rename each onto its destination."""
        for temporary in self._staged.values():
            with open(temporary, "rb+") as file:
                os.fsync(file.fileno())
            os.chmod(temporary, 0o644)
        written = set(self._staged)
        while self._staged:  # a rename that fails leaves the rest staged, and discard() removes them
            destination, temporary = next(iter(self._staged.items()))
            os.replace(temporary, destination)
            del self._staged[destination]
        for stale in self._removed:
            if stale not in written:
                stale.unlink(missing_ok=True)

    def discard(self) -> list[Path]:
        """Remove every temporary file; returns the destinations that were left as they were."""
        for temporary in self._staged.values():
            temporary.unlink(missing_ok=True)
        left = list(self._staged)
        self._staged.clear()
        return left


def _same_file(destination: Path, source: Path) -> bool:
    if os.path.realpath(destination) == os.path.realpath(source):
        return True
    try:
        return os.path.samefile(destination, source)  # hard links
    except OSError:  # either one missing
        return False


@contextlib.contextmanager
def output_files(inputs: Iterable[str | os.PathLike[str]] = ()) -> Iterator[OutputFiles]:
    """Collect the outputs written inside the block and rename them all when it ends without an error.

    Args:
        inputs: files the run reads; an output onto one of them is refused (``OutputError``).

    An error that ends the block removes every temporary file and carries the destinations left as
    they were (``discarded_note(error)`` says so in words).
    """
    outer = _ACTIVE.get()
    if outer is not None:  # join the enclosing set: it renames everything at its end
        outer.add_inputs(inputs)
        yield outer
        return
    files = OutputFiles()
    files.add_inputs(inputs)
    token = _ACTIVE.set(files)
    try:
        yield files
    except BaseException as error:
        left = files.discard()
        with contextlib.suppress(AttributeError, TypeError):
            setattr(error, _DISCARDED, left)
        raise
    finally:
        _ACTIVE.reset(token)
    try:
        files.commit()
    except BaseException as error:
        files.discard()
        with contextlib.suppress(AttributeError, TypeError):
            setattr(error, _DISCARDED, files.destinations)
        raise


def discarded_note(error: BaseException) -> str:
    """``""``, or a sentence saying that the run ``error`` ended wrote none of its outputs (for its message)."""
    left = getattr(error, _DISCARDED, None)
    if left is None:
        return ""
    if not left:
        return "; no output was written"
    folders = sorted({str(path.parent) for path in left})
    names = ", ".join(sorted(path.name for path in left)[:4]) + (", ..." if len(left) > 4 else "")
    return (
        f"; no output was written ({names} in {', '.join(repr(folder) for folder in folders)}: "
        "any earlier files of these names are untouched)"
    )


def write_atomic(path: str | os.PathLike[str], write: Callable[[BinaryIO], Any]) -> Path:
    """Call ``write(file)`` on a temporary file beside ``path``; it becomes ``path`` when the outputs are committed
    (at once outside an ``output_files`` block)."""
    with output_files() as files:
        return files.write(path, write)


def write_text(path: str | os.PathLike[str], text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    return write_atomic(path, lambda file: file.write(text.encode("utf-8")))


def write_json(path: str | os.PathLike[str], value: Any) -> Path:
    """Write ``value`` as indented JSON with sorted keys (the same value gives the same bytes)."""
    return write_text(path, json.dumps(value, indent=2, sort_keys=True) + "\n")


def save_figure(figure: Any, path: str | os.PathLike[str], dpi: int = 100) -> Path:
    """Save a matplotlib figure as PNG to ``path`` atomically, without a timestamp in its metadata."""
    return write_atomic(path, lambda file: figure.savefig(file, format="png", dpi=dpi, metadata={"Software": None}))


# The progress bar ------------------------------------------------------------------------------------
# On a terminal a background thread redraws the bar twice a second, so that its clock runs on while one
# long step (a whole learning run) is under way; otherwise a few plain lines.

_BAR_WIDTH = 30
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
        filled = _BAR_WIDTH * self.done // self.total
        elapsed = time.perf_counter() - self._start
        percent = 100 * self.done // self.total
        bar = "#" * filled + "." * (_BAR_WIDTH - filled)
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


# The command line's errors ---------------------------------------------------------------------------

USAGE_ERROR = 2
"""The exit status of bad command-line input (as argparse's own)."""


class OneLineErrorParser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors are one line (no usage block), exit status ``USAGE_ERROR``."""

    def error(self, message: str) -> NoReturn:
        self.exit(USAGE_ERROR, f"{self.prog}: error: {message} (see {self.prog} --help)\n")
