"""URDF: reading any kinematic tree (``read_urdf``, ``load_hand``), the paper's fingers as files and back."""

from .load import load_hand, load_urdf, model_file, preset_names
from .read import URDFWarning, parse_urdf, read_urdf
from .write import FINGER_SPACING, finger_robot, finger_urdf, hand_robot, hand_urdf, robot_urdf

__all__ = [
    "FINGER_SPACING",
    "URDFWarning",
    "finger_robot",
    "finger_urdf",
    "hand_robot",
    "hand_urdf",
    "load_hand",
    "load_urdf",
    "model_file",
    "parse_urdf",
    "preset_names",
    "read_urdf",
    "robot_urdf",
]


def __getattr__(name: str) -> object:
    if name == "PlanarFinger":  # deprecated: load_urdf returns a CoupledFinger
        from . import load

        return load.PlanarFinger
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
