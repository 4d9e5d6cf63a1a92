"""fingerik-torch: differentiable inverse kinematics of coupled humanoid fingers in PyTorch.

The finger model is imported eagerly; the solvers, the learner, the URDF loaders and the tree model
load on first use.
"""

from importlib import import_module
from typing import Any

from .finger import CoupledFinger, PlanarFingers, PlanarHand
from .spec import INDEX, LITTLE, MIDDLE, PRESETS, RING, FingerSpec, get_spec
from .status import Status

_LAZY = {
    "load_urdf": "urdf",
    "load_hand": "urdf",
    "KinematicTree": "tree",
    "KinematicModel": "tree",
    "PlanarClosedForm": "model",
    "PaperMLP": "learn.mlp",
    "paper_gradients": "learn.gradients",
    "AdaptiveLR": "learn.adaptive_lr",
    "solve_online": "learn.online",
    "OnlineResult": "learn.online",
    "paper_trajectory": "learn.trajectory",
    "IKResult": "result",
    "solve_exact": "solve.exact",
    "solve_dls": "solve.dls",
    "AmortizedIK": "solve.amortized",
    "Retargeter": "retarget",
    "draw_hand": "draw",
}

__all__ = [
    "FingerSpec",
    "INDEX",
    "MIDDLE",
    "RING",
    "LITTLE",
    "PRESETS",
    "get_spec",
    "PlanarFingers",
    "CoupledFinger",
    "PlanarHand",
    "Status",
    *_LAZY,
]

__version__ = "0.1.0"


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(import_module(f".{_LAZY[name]}", __name__), name)
        globals()[name] = value
        return value
    if name in ("Hand", "CoupledChain"):  # renamed in this release: a DeprecationWarning, then the new class
        return getattr(import_module(".finger", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
