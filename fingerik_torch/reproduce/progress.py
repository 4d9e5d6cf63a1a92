"""The progress bar moved to ``fingerik_torch.output``; this name is kept for old imports."""

from ..output import Progress

__all__ = ["Progress"]
