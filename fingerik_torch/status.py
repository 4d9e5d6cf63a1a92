"""Per-target outcome codes shared by every solver."""

from __future__ import annotations

from enum import IntEnum

__all__ = ["Status"]

_EXPLANATIONS = {
    "SOLVED": "every weighted fingertip within the tolerance",
    "UNREACHABLE": (
        "proven outside the workspace: no joint values reach the target (the paper's finger: outside its "
        "workspace by its closed form; a whole-hand model: a tip's target farther from its chain's first "
        "moving joint than the chain's greatest reach); theta is the least-squares best found inside the "
        "limits (targets are in metres)"
    ),
    "INVALID": "a non-finite target; theta is 0 (projected onto the joint limits)",
    "NOT_CONVERGED": "the iteration cap was hit before the tolerance",
    "LOCAL_MINIMUM": (
        "the solver stopped at a least-squares minimum inside the limits above the tolerance, and the target "
        "is not proven unreachable: a local minimum of a reachable target, or a target outside the workspace "
        "that no bound proves so; theta is the best found (more restarts may solve it)"
    ),
}


class Status(IntEnum):
    """Outcome of one target, stored as an ``int8`` tensor beside the solution.

    SOLVED: within tolerance. UNREACHABLE: proven outside the workspace (see ``explanation``); the
    solution is the best reachable point's found. INVALID: a non-finite target; the solution is zeros.
    NOT_CONVERGED: an iterative solver hit its iteration cap before the tolerance. LOCAL_MINIMUM: an
    iterative solver stopped at a least-squares minimum above the tolerance without a proof that the
    target is unreachable. A member prints as its name (``str``, ``format``).
    """

    SOLVED = 0
    UNREACHABLE = 1
    INVALID = 2
    NOT_CONVERGED = 3
    LOCAL_MINIMUM = 4

    @property
    def explanation(self) -> str:
        """One sentence on what the status means and what the solution is."""
        return _EXPLANATIONS[self.name]

    def __str__(self) -> str:
        return self.name

    def __format__(self, spec: str) -> str:
        return format(self.name, spec)
