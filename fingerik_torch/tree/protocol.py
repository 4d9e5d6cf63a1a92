"""The questions every kinematic model answers, whatever its structure, and the closed forms some add.

A model maps the D independent joints q ``(..., D)`` to T tip positions ``(..., T, d)``. Coupled joints
(URDF ``<mimic>``, the paper's eq. 1) follow from q: the full joint vector is q_full = A q + b ``(..., n)``,
so the Jacobian in q is J_full(A q + b) A. Every solver takes a ``KinematicModel``; the exact solver and
the planar fast path of ``solve_dls`` also need ``PlanarClosedForm``, the geometry of the paper's finger.

A class declares the protocols it implements with ``@implements(...)`` (``PlanarFingers``, ``KinematicTree``):
``isinstance`` then holds by the class on every Python version, and ``has_closed_forms``, which the solvers
ask, decides by a look at its MRO. Without that, ``isinstance`` checks the members by name (structurally),
which from Python 3.12 on does not see an ``nn.Module``'s buffers and parameters, and before it costs about
0.1 ms a call. (Subclassing a protocol would declare it too, but makes every ``isinstance`` against the class
a Python-level check, some 4 us.)
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol, TypeGuard, TypeVar, runtime_checkable

import torch
from torch import Tensor

__all__ = ["JacobianEntries", "KinematicModel", "PlanarClosedForm", "has_closed_forms", "implements"]

_Class = TypeVar("_Class", bound=type)
_DECLARED: dict[type, frozenset[type]] = {}
"""Class -> the protocols it declares (``implements``)."""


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

    A ``PlanarClosedForm`` model (the paper's fingers) takes q and gives its tips in its ``event_shape``
    instead: q ``(..., 2)`` and tips ``(..., 2)`` for one finger, ``(..., F, 2)`` both for F fingers side by
    side (D = 2 F, q flattened in the order of ``joint_names``), its Jacobian per finger ``(..., [F,] 2, 2)``
    and its joints ``(..., [F,] 3)``.
    """

    dof: int
    joint_names: tuple[str, ...]
    full_joint_names: tuple[str, ...]
    tip_names: tuple[str, ...]
    link_names: tuple[str, ...]
    limits: Tensor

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
class PlanarClosedForm(KinematicModel, Protocol):
    """Optional: a model of the paper's planar coupled fingers (theta3 = lambda theta2, eqs 1-5), whose
    geometry the closed forms read: ``solve_exact`` needs it; ``solve_dls`` reads it for its start, its reach test and
    its units (each finger two joints of the one least-squares core).

    Each finger has two independent joints theta = (theta1, theta2) and its fingertip (x, y) moves in its
    base's x-y plane, l1, l2 and l3 along its links, from its MCP joint at the origin.

    Attributes:
        event_shape: ``(2,)`` for one finger, ``(F, 2)`` for F fingers: the shape of theta and of the tips.
        lengths: ``(*fingers, 3)`` (l1, l2, l3) in metres.
        coupling: ``(*fingers)`` lambda of eq. 1.
        device: where the geometry lives (and the inputs must).

    ``limits`` ``(D, 2)`` per finger is ``limits.reshape(*event_shape, 2)``: rows theta1, theta2 of each.
    """

    event_shape: tuple[int, ...]

    @property
    def lengths(self) -> Tensor: ...

    @property
    def coupling(self) -> Tensor: ...

    @property
    def device(self) -> torch.device: ...

    def check_targets(self, targets: object) -> Tensor:
        """``targets`` as a floating tensor ``(..., *event_shape)`` on ``device``, else a ``ValueError`` or
        ``TypeError`` naming what was expected."""
        ...


def implements(*protocols: type) -> Callable[[_Class], _Class]:
    """Class decorator: the class (and its subclasses) implements ``protocols``, each of which registers it as a
    virtual subclass."""

    def declare(cls: _Class) -> _Class:
        for protocol in protocols:
            protocol.register(cls)  # type: ignore[attr-defined]  # a Protocol is an ABC
        _DECLARED[cls] = frozenset(protocols)
        return cls

    return declare


def has_closed_forms(model: object) -> TypeGuard[PlanarClosedForm]:
    """Whether ``model`` is a ``PlanarClosedForm``, as the solvers decide it: by the nearest class of its MRO that
    declares its protocols (``implements``), else by ``isinstance``'s check of the members by name (a duck-typed
    model).

    ``isinstance`` on a runtime protocol collects and checks its members at every call (about 0.1 ms before
    Python 3.12), too slow for a solver's entry; a declared class costs a look at its MRO.
    """
    for cls in type(model).__mro__:
        if cls in _DECLARED:
            return PlanarClosedForm in _DECLARED[cls]
    return isinstance(model, PlanarClosedForm)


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
