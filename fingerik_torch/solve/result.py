"""``IKResult`` and ``default_tolerance`` moved to ``fingerik_torch.result``; this name is kept for old imports."""

from ..result import IKResult, default_tolerance

__all__ = ["IKResult", "default_tolerance"]
