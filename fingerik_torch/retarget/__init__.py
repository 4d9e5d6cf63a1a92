"""Retargeting human hand keypoints to robot hands: dex-retargeting's objectives on the bounded
least-squares core, online (``Retargeter.step``) and batched over whole recordings (``Retargeter.retarget``)."""

from .frame import to_operator_frame
from .human import HumanHand, HumanMotion, human_motion
from .objective import DexPilotObjective, Objective, PositionObjective, VectorObjective
from .retargeter import Retargeter, RetargetResult

__all__ = [
    "DexPilotObjective",
    "HumanHand",
    "HumanMotion",
    "Objective",
    "PositionObjective",
    "RetargetResult",
    "Retargeter",
    "VectorObjective",
    "human_motion",
    "to_operator_frame",
]
