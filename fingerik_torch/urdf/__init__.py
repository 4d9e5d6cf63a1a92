"""URDF: reading any kinematic tree (``read_urdf``, ``load_hand``), the paper's fingers as files and back."""

from .load import PlanarFinger, load_hand, load_urdf, model_file, preset_names
from .read import URDFWarning, parse_urdf, read_urdf
from .write import FINGER_SPACING, finger_robot, finger_urdf, hand_robot, hand_urdf, robot_urdf

__all__ = [
    "FINGER_SPACING",
    "PlanarFinger",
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
