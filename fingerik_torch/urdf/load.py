"""``load_hand``: any URDF tree as a ``KinematicTree``; ``load_urdf``: the paper's planar finger view of one.

Bundled models load by name from any folder (``load_hand("index")``, ``load_hand("coupled_hand")``).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch
from torch import Tensor, nn

from .._checks import check_points
from ..model.description import Joint, Robot
from ..model.tree import KinematicTree
from ..models import model_names, model_path
from .read import read_urdf

__all__ = ["PlanarFinger", "load_hand", "load_urdf", "model_file", "preset_names"]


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


# the planar finger view --------------------------------------------------------------------------
class PlanarFinger(nn.Module):
    """A coupled finger read from a URDF, used like ``CoupledFinger``: ``event_shape = (2,)``.

    ``finger(theta)`` maps theta (..., 2) = (theta1, theta2), the two independent joints, to the fingertip
    (..., 2) = (x, y) in metres in the finger's base link (the parent link of the MCP joint);
    ``finger.jacobian(theta)`` gives (..., 2, 2) and ``finger.joints(theta)`` the full joint vector (..., 3).
    It is a view of ``to_tree()``, a ``KinematicTree`` whose fingertip moves in the base link's x-y plane.
    Build one with ``load_urdf``.

    Attributes:
        limits: ``(2, 2)`` of (theta1, theta2), +-inf where none.
        lengths: ``(3,)`` distances in the x-y plane between the joint axes and from the DIP axis to the tip.
        coupling: ``()`` the DIP joint's mimic multiplier (lambda of eq. 1).
    """

    event_shape = (2,)

    def __init__(self, tree: KinematicTree, name: str, axis_links: Sequence[str]) -> None:
        super().__init__()
        self.tree = tree
        self.names = (name,)
        self.joint_names, self.full_joint_names, self.tip_names = (
            tree.joint_names,
            tree.full_joint_names,
            tree.tip_names,
        )
        self.base_link, self.tip_link = tree.root_name, tree.tip_names[0]
        links = [tree.link_names.index(link) for link in axis_links]  # MCP, PIP, DIP child links and the tip
        origins = tree.frames(torch.zeros(2, dtype=tree.limits.dtype, device=tree.device))[links, :2, 3]  # (4, 2)
        self.register_buffer("lengths", torch.linalg.vector_norm(origins.diff(dim=0), dim=-1))
        self.register_buffer("coupling", tree.coupling.multiplier[0].detach().clone())

    @property
    def limits(self) -> Tensor:
        return self.tree.limits

    @property
    def device(self) -> torch.device:
        return self.tree.device

    def to_tree(self) -> KinematicTree:
        return self.tree

    def check_theta(self, theta: object) -> Tensor:
        return check_points(theta, "theta", self.event_shape, "(theta1, theta2)", self.device)

    def check_targets(self, targets: object) -> Tensor:
        return check_points(targets, "targets", self.event_shape, "(x, y) in metres", self.device)

    def forward(self, theta: Tensor) -> Tensor:
        """Fingertip (..., 2) = (x, y) in metres."""
        return self.tree(self.check_theta(theta))[..., 0, :2]

    def jacobian(self, theta: Tensor) -> Tensor:
        """Jacobian (..., 2, 2) of the fingertip: J_full(A theta + b)[(x, y) rows] @ A."""
        return self.tree.jacobian(self.check_theta(theta))[..., 0, :2, :]

    def joints(self, theta: Tensor) -> Tensor:
        """Full joint vector (..., 3) = A theta + b, in the order of ``full_joint_names``."""
        return self.tree.joints(self.check_theta(theta))

    def extra_repr(self) -> str:
        lengths = ", ".join(f"{v:.4g}" for v in self.lengths.tolist())
        return (
            f"{self.names[0]!r}, tip_link={self.tip_link!r}, lengths=({lengths}), coupling={float(self.coupling):.4g}"
        )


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


def load_urdf(path: str | Path, tip_link: str | None = None) -> PlanarFinger:
    """Load the paper's coupled finger from a URDF: ``load_hand`` rooted at the finger's base, seen in 2-D.

    Args:
        path: a URDF file or a bundled model, e.g. ``"index"`` or ``models/index.urdf``.
        tip_link: the fingertip link. ``None`` takes the file's only leaf link; a hand URDF
            (``"hand"``) has one per finger, so name one, e.g. ``"index_tip"``.

    The chain from the finger's base link (the parent of its first moving joint) to ``tip_link`` must
    hold exactly three revolute joints, MCP, PIP and DIP, turning about z, with the DIP joint mimicking
    the PIP joint. The finger's name is the robot's name for a single-leaf file, else ``tip_link``.
    Any other tree loads with ``load_hand``.

    Raises:
        ValueError: naming the file and the problem: as ``load_hand``, and an unknown or ambiguous tip
            link, a wrong number or kind of joints on the chain, no ``<mimic>``, or a chain that leaves
            the x-y plane.
    """
    robot = read_urdf(model_file(path))
    leaves = robot.leaves()
    if tip_link is None:
        if len(leaves) != 1:
            robot.fail(f"has {len(leaves)} tip links {leaves}; choose one with tip_link=")
        tip_link = leaves[0]
    elif tip_link not in robot.links or tip_link == robot.root:
        robot.fail(f"tip_link {tip_link!r} is not a child link of any joint; the tip links are {leaves}")
    mcp, pip, dip = _finger_joints(robot, tip_link)
    tree = KinematicTree(robot, tips=[tip_link], root=mcp.parent)
    if tree.full_joint_names != (mcp.name, pip.name, dip.name):
        robot.fail(f"the finger's base link {mcp.parent!r} carries other moving joints: {tree.full_joint_names}")
    name = robot.name if leaves == [tip_link] else tip_link
    return PlanarFinger(tree, name, [mcp.child, pip.child, dip.child, tip_link])
