"""The questions every kinematic model answers, whatever its structure.

A model maps the D independent joints q ``(..., D)`` to T tip positions ``(..., T, d)``. Coupled joints
(URDF ``<mimic>``, the paper's eq. 1) follow from q: the full joint vector is q_full = A q + b ``(..., n)``,
so the Jacobian in q is J_full(A q + b) A.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from torch import Tensor

__all__ = ["JacobianEntries", "KinematicModel"]


@runtime_checkable
class KinematicModel(Protocol):
    """A differentiable forward-kinematics model of a hand, a finger or any tree of links.

    Attributes:
        dof: D, the number of independent joints.
        joint_names: the D independent joints, in the order of q's last axis.
        full_joint_names: the n moving joints (independent and coupled), in the order of ``joints(q)``.
        tip_names: the T tip links, in the order of the tips axis.
        link_names: the L links, in the order of ``frames(q)``.
        limits: ``(D, 2)`` (lower, upper) of each independent joint, +-inf where none; a coupled joint's
            own limits narrow its leader's range.
    """

    dof: int
    joint_names: tuple[str, ...]
    full_joint_names: tuple[str, ...]
    tip_names: tuple[str, ...]
    link_names: tuple[str, ...]

    @property
    def limits(self) -> Tensor: ...

    def __call__(self, q: Tensor) -> Tensor:
        """Tip positions ``(..., T, d)`` for q ``(..., D)``."""
        ...

    def jacobian(self, q: Tensor) -> Tensor:
        """d tips / d q ``(..., T, d, D)``, the coupling included: J_full(A q + b) A."""
        ...

    def joints(self, q: Tensor) -> Tensor:
        """The full joint vector ``(..., n)`` = A q + b."""
        ...

    def frames(self, q: Tensor) -> Tensor:
        """Poses of all links ``(..., L, 4, 4)`` in the root frame, for drawing."""
        ...


@runtime_checkable
class JacobianEntries(Protocol):
    """Optional, for solvers: a model that gives its tips and the entries of its Jacobian that are not
    structurally zero in one pass (``solve_dls`` uses it where a model has it, else ``__call__`` and
    ``jacobian``).

    Attributes:
        jacobian_entries: ``(E,)`` long, the flat indices into ``(T, d, D)`` of those entries.
    """

    jacobian_entries: Tensor

    def tips_and_entries(self, q: Tensor) -> tuple[Tensor, Tensor]:
        """Tip positions ``(..., T, d)`` and the Jacobian's entries ``(..., E)`` at ``jacobian_entries``."""
        ...
