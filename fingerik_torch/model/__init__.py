"""Kinematic models over one protocol: the description of a tree, its coupling, its batched kernel."""

from .coupling import Coupling
from .description import Joint, Mimic, Robot
from .protocol import KinematicModel
from .tree import KinematicTree

__all__ = ["Coupling", "Joint", "KinematicModel", "KinematicTree", "Mimic", "Robot"]
