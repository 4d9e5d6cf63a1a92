"""Deprecated alias of ``fingerik_torch.bounded`` (learnable constrained quantities)."""

from ._deprecation import warn_renamed
from .bounded import LowerBounded

__all__ = ["LowerBounded"]

warn_renamed("fingerik_torch.geometry", "fingerik_torch.bounded")
