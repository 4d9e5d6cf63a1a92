"""``load_hand``: any URDF tree as a ``KinematicTree``; ``load_urdf``: the paper's finger of one, a ``CoupledFinger``.

Bundled models load by name from any folder (``load_hand("index")``, ``load_hand("coupled_hand")``).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from pathlib import Path

import torch

from ..finger import CoupledFinger
from ..models import model_names, model_path
from ..spec import FingerSpec
from ..tree.coupling import coupled_limits
from ..tree.description import Joint, Robot
from ..tree.tree import KinematicTree
from .read import read_urdf

__all__ = ["load_hand", "load_urdf", "model_file", "preset_names"]


def preset_names() -> list[str]:
    """Names of the bundled URDF models, e.g. ``"index"``, ``"hand"``, ``"coupled_hand"``."""
    return model_names(".urdf")


def model_file(path_or_preset: str | Path) -> Path:
    """The file of a bundled model named ``path_or_preset`` (a ``str`` without a suffix), else the path itself."""
    if isinstance(path_or_preset, str) and path_or_preset in preset_names():
        return model_path(f"{path_or_preset}.urdf")
    if isinstance(path_or_preset, str) and not Path(path_or_preset).suffix and not Path(path_or_preset).exists():
        raise ValueError(f"{path_or_preset!r} is neither a file nor a bundled model; the models are {preset_names()}")
    return Path(path_or_preset)


def load_hand(
    path_or_preset: str | Path,
    tips: Sequence[str] | str | None = None,
    learnable: bool = False,
    dtype: torch.dtype = torch.float64,
    *,
    root: str | None = None,
) -> KinematicTree:
    """Load a URDF kinematic tree (a hand, a finger, an arm) with its ``<mimic>`` couplings.

    Args:
        path_or_preset: a URDF file, or the name of a bundled model (``preset_names()``).
        tips: the links whose positions the model returns (default: the leaf links that end a branch of
            moving joints; a leaf fixed to a body that carries moving joints, such as an IMU on the palm or an
            ``ee_link`` on the root, is no tip).
        learnable: hold the mimic multipliers and offsets as ``nn.Parameter``s, to identify the coupling.
        dtype: storage dtype; float32 and float64 inputs are served either way.
        root: the link whose frame positions are in (default: the file's root link).

    Raises:
        ValueError: naming the file and the problem (unreadable, malformed or refused XML, unprocessed
            xacro, a number that is not finite, a zero axis, links that are not one tree, a ``<mimic>`` of a
            missing joint, in a loop or overflowing float32 along its chain, an unknown tip, ``tips=[]``).
        TypeError: ``tips`` neither a link name nor a sequence of them; ``dtype`` not float32 or float64.

    Warns:
        URDFWarning: once per file, naming the elements and attributes URDF does not define where they
            stand (an ``<origin>`` under a ``<link>``, an unknown tag, an extra attribute); they are ignored.
    """
    return KinematicTree(read_urdf(model_file(path_or_preset)), tips, root, learnable, dtype)


# the paper's finger -------------------------------------------------------------------------------
def __getattr__(name: str) -> type:
    if name == "PlanarFinger":
        warnings.warn(
            "PlanarFinger is deprecated: load_urdf returns a CoupledFinger; use fingerik_torch.CoupledFinger",
            DeprecationWarning,
            stacklevel=2,
        )
        return CoupledFinger
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _path_to(robot: Robot, link: str) -> list[Joint]:
    """The joints from the root link down to ``link``."""
    by_child = {joint.child: joint for joint in robot.joints}
    path: list[Joint] = []
    while link in by_child:
        path.insert(0, by_child[link])
        link = path[0].parent
    return path


def _finger_joints(robot: Robot, tip_link: str) -> list[Joint]:
    """MCP, PIP and DIP on the chain to ``tip_link``, checked to be the paper's planar coupled finger."""
    moving = [joint for joint in _path_to(robot, tip_link) if joint.moving]
    for joint in moving:
        if joint.kind == "prismatic":
            robot.fail(f"joint {joint.name!r} on the chain to {tip_link!r} is prismatic; expected revolute joints")
    independent = [joint for joint in moving if joint.mimic is None]
    names = [joint.name for joint in moving]
    if len(moving) == len(independent) == 3:
        robot.fail(
            f"the chain to {tip_link!r} has no <mimic>; expected the DIP joint ({names[2]!r}) to mimic "
            f"the PIP joint ({names[1]!r})"
        )
    if len(moving) != 3 or len(independent) != 2:
        robot.fail(
            f"expected a revolute chain to {tip_link!r} of MCP, PIP and a DIP that mimics the PIP "
            f"(2 independent + 1 mimic joint), got {len(independent)} independent + "
            f"{len(moving) - len(independent)} mimic: {names}"
        )
    mcp, pip, dip = moving
    if dip.mimic is None or dip.mimic.leader != pip.name:
        robot.fail(f"expected the DIP joint ({dip.name!r}) to mimic the PIP joint ({pip.name!r}) on the chain")
    path = _path_to(robot, tip_link)
    for joint in path[path.index(mcp) :]:
        off_z = joint.axis[:2] != (0.0, 0.0) or joint.axis[2] == 0.0
        if joint.rpy[:2] != (0.0, 0.0) or (joint.moving and off_z):
            robot.fail(
                f"joint {joint.name!r} leaves the x-y plane (rpy={joint.rpy}, axis={joint.axis}); "
                "load_urdf expects a planar finger turning about z"
            )
    return moving


def _finger_spec(robot: Robot, name: str, tip_link: str, joints: list[Joint]) -> FingerSpec:
    """The ``FingerSpec`` of the planar chain MCP, PIP, DIP to ``tip_link`` (``_finger_joints``): each link along
    +x of its joint (the paper's convention), its length the distance to the next joint or to the tip."""
    mcp, pip, dip = joints
    path = _path_to(robot, tip_link)
    below = path[path.index(mcp) :]
    for joint in below:
        if joint.rpy[2] != 0.0 or (joint.moving and joint.axis[2] < 0.0):
            robot.fail(
                f"joint {joint.name!r} turns its frame (rpy={joint.rpy}, axis={joint.axis}); load_urdf expects "
                "the paper's finger: each joint about +z, each link along +x of its joint at theta = 0 "
                "(load_hand loads any tree)"
            )
    if mcp.xyz[:2] != (0.0, 0.0):
        robot.fail(
            f"the MCP joint {mcp.name!r} sits at xyz={mcp.xyz} in its parent link {mcp.parent!r}; load_urdf expects "
            "it at the base link's origin in the x-y plane (load_hand loads any tree)"
        )
    lengths = []  # from each moving joint to the next, and from the DIP joint to the tip
    for first, last in ((mcp, pip), (pip, dip), (dip, None)):
        links = below[below.index(first) + 1 : below.index(last) + 1 if last else None]
        x, y = sum(joint.xyz[0] for joint in links), sum(joint.xyz[1] for joint in links)
        if y != 0.0 or not x > 0.0:
            robot.fail(
                f"from {first.name!r} to {last.name if last else tip_link!r} the offset in the x-y plane is "
                f"({x}, {y}); load_urdf expects the paper's finger, each link a positive length along +x "
                "(load_hand loads any tree)"
            )
        lengths.append(x)
    mimic = dip.mimic
    if mimic is None or mimic.offset != 0.0 or not mimic.multiplier > -1.0:
        robot.fail(
            f"the <mimic> of {dip.name!r} is {mimic}; load_urdf expects the paper's theta3 = lambda theta2 (eq. 1): "
            "offset 0 and multiplier lambda > -1 (load_hand loads any coupling)"
        )
    theta1, theta2 = coupled_limits(robot, joints, (mcp.name, pip.name)).tolist()
    limits = ((theta1[0], theta1[1]), (theta2[0], theta2[1]))
    limited = any(math.isfinite(value) for pair in limits for value in pair)
    return FingerSpec(name, (lengths[0], lengths[1], lengths[2]), mimic.multiplier, limits if limited else None)


def load_urdf(
    path: str | Path, tip_link: str | None = None, learnable: bool = False, dtype: torch.dtype = torch.float64
) -> CoupledFinger:
    """Load the paper's coupled finger from a URDF as a ``CoupledFinger`` of the file's lengths, lambda and limits.

    Args:
        path: a URDF file or a bundled model, e.g. ``"index"`` or ``models/index.urdf``.
        tip_link: the fingertip link. ``None`` takes the file's only leaf link; a hand URDF
            (``"hand"``) has one per finger, so name one, e.g. ``"index_tip"``.
        learnable, dtype: as for ``CoupledFinger``.

    The chain from the finger's base link (the parent of its first moving joint) to ``tip_link`` must be
    the paper's finger (eq. 1, Fig. 1): three revolute or continuous joints, MCP, PIP and DIP, each turning
    about +z, the DIP joint mimicking the PIP joint with offset 0 and multiplier lambda > -1, the MCP joint
    at the base link's origin and each link along +x of its joint (lengths l1, l2, l3: the x offsets to the
    next joint and to the tip; offsets along z are dropped, the fingertip is its projection on the base's
    x-y plane). The limits are the MCP's and the PIP's, narrowed by the DIP's own through lambda. The
    finger's name is the robot's name for a single-leaf file, else ``tip_link``. Any other tree loads with
    ``load_hand``; ``CoupledFinger.to_tree()`` is this finger as a tree again.

    Raises:
        ValueError: naming the file and the problem: as ``load_hand``, and an unknown or ambiguous tip
            link, a wrong number or kind of joints on the chain, no ``<mimic>`` or one with an offset, a
            chain that leaves the x-y plane, or links not along +x of their joints.
    """
    robot = read_urdf(model_file(path))
    leaves = robot.leaves()
    if tip_link is None:
        if len(leaves) != 1:
            robot.fail(f"has {len(leaves)} tip links {leaves}; choose one with tip_link=")
        tip_link = leaves[0]
    elif tip_link not in robot.links or tip_link == robot.root:
        robot.fail(f"tip_link {tip_link!r} is not a child link of any joint; the tip links are {leaves}")
    joints = _finger_joints(robot, tip_link)
    base = joints[0].parent
    below = set(robot.descendants(base))
    moving = [joint.name for joint in robot.joints if joint.moving and joint.parent in below]
    if set(moving) != {joint.name for joint in joints}:
        robot.fail(f"the finger's base link {base!r} carries other moving joints: {moving}")
    name = robot.name if leaves == [tip_link] else tip_link
    return CoupledFinger(_finger_spec(robot, name, tip_link, joints), learnable, dtype)
