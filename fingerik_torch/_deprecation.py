"""Deprecation warnings for the public names renamed in this release (their old names go in the next one)."""

from __future__ import annotations

import warnings

__all__ = ["warn_renamed"]


def warn_renamed(old: str, new: str) -> None:
    """Warn that ``old`` (a dotted name) is deprecated in favour of ``new``."""
    message = f"{old} is deprecated and will be removed in the next release; use {new}"
    warnings.warn(message, DeprecationWarning, stacklevel=3)
