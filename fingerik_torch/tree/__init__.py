"""Kinematic models over one protocol: the description of a tree, its coupling, its batched kernel.

The protocols are imported eagerly (the paper's finger implements them); the tree and its parts load on
first use.
"""

from importlib import import_module
from typing import Any

from .protocol import JacobianEntries, KinematicModel, PlanarClosedForm, has_closed_forms, implements

_LAZY = {
    "Coupling": "coupling",
    "Joint": "description",
    "Mimic": "description",
    "Robot": "description",
    "KinematicTree": "tree",
}

__all__ = ["JacobianEntries", "KinematicModel", "PlanarClosedForm", "has_closed_forms", "implements", *_LAZY]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(import_module(f".{_LAZY[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
