"""Per-target outcome codes shared by every solver."""

from __future__ import annotations

from enum import IntEnum

__all__ = ["Status"]


class Status(IntEnum):
    """Outcome of one target, stored as an ``int8`` tensor beside the solution.

    SOLVED: within tolerance. UNREACHABLE: outside the workspace; the solution is that of the
    nearest reachable point. INVALID: a non-finite target; the solution is zeros.
    NOT_CONVERGED: an iterative solver hit its iteration cap before the tolerance.
    """

    SOLVED = 0
    UNREACHABLE = 1
    INVALID = 2
    NOT_CONVERGED = 3
