"""Atomic output files: each is written under a temporary name in its own folder, then renamed.

``os.replace`` within one folder is atomic on POSIX and Windows, so an interrupted run leaves
either the previous file or the new one, never a half-written one (at most a stray ``.*.tmp``).
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

__all__ = ["OutputError", "prepare_output_dir", "write_atomic", "write_text", "write_json", "save_figure"]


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


def write_atomic(path: str | os.PathLike[str], write: Callable[[IO[bytes]], Any]) -> Path:
    """Call ``write(file)`` on a temporary file beside ``path``, then rename it to ``path``."""
    target = Path(path)
    handle, temporary = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
    try:
        with os.fdopen(handle, "wb") as file:
            write(file)
            file.flush()
            os.fsync(file.fileno())
        os.chmod(temporary, 0o644)
        os.replace(temporary, target)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
    return target


def write_text(path: str | os.PathLike[str], text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    return write_atomic(path, lambda file: file.write(text.encode("utf-8")))


def write_json(path: str | os.PathLike[str], value: Any) -> Path:
    """Write ``value`` as indented JSON with sorted keys (the same value gives the same bytes)."""
    return write_text(path, json.dumps(value, indent=2, sort_keys=True) + "\n")


def save_figure(figure: Any, path: str | os.PathLike[str], dpi: int = 100) -> Path:
    """Save a matplotlib figure as PNG to ``path`` atomically, without a timestamp in its metadata."""
    return write_atomic(path, lambda file: figure.savefig(file, format="png", dpi=dpi, metadata={"Software": None}))
