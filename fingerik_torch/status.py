"""Per-target outcome codes shared by every solver."""

from __future__ import annotations

from enum import IntEnum

__all__ = ["Status"]

_EXPLANATIONS = {
    "SOLVED": "every weighted fingertip within the tolerance",
    "UNREACHABLE": (
        "no joint values inside the limits reach the target; theta is the least-squares best found "
        "inside the limits (targets are in metres)"
    ),
    "INVALID": "a non-finite target; theta is 0 (projected onto the joint limits)",
    "NOT_CONVERGED": "the iteration cap was hit before the tolerance",
}


class Status(IntEnum):
    """Outcome of one target, stored as an ``int8`` tensor beside the solution.

    SOLVED: within tolerance. UNREACHABLE: outside the workspace (or, for an iterative solver, at a
    least-squares minimum above the tolerance); the solution is the best reachable point's.
    INVALID: a non-finite target; the solution is zeros. NOT_CONVERGED: an iterative solver hit its
    iteration cap before the tolerance. A member prints as its name (``str``, ``format``).
    """

    SOLVED = 0
    UNREACHABLE = 1
    INVALID = 2
    NOT_CONVERGED = 3

    @property
    def explanation(self) -> str:
        """One sentence on what the status means and what the solution is."""
        return _EXPLANATIONS[self.name]

    def __str__(self) -> str:
        return self.name

    def __format__(self, spec: str) -> str:
        return format(self.name, spec)
