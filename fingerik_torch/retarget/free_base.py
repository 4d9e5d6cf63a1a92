"""A free base: six dummy joints (prismatic x, y, z, then revolute x, y, z) above a robot's root, with
dex-retargeting's names, for position retargeting of a hand that floats (``add_dummy_free_joint``)."""

from __future__ import annotations

import math

from ..tree.description import Joint, Robot

__all__ = ["FREE_BASE_JOINTS", "free_base_robot"]

FREE_BASE_JOINTS = (
    *(f"dummy_{axis}_translation_joint" for axis in "xyz"),
    *(f"dummy_{axis}_rotation_joint" for axis in "xyz"),
)
"""The joints of a free base, in order (dex-retargeting's names): prismatic x y z, then revolute x y z."""
_FREE_BASE_LIMITS = ((-5.0, 5.0),) * 3 + ((-2 * math.pi, 2 * math.pi),) * 3


def free_base_robot(robot: Robot) -> Robot:
    """``robot`` below a 6-DoF free base: dummy links and the joints of ``FREE_BASE_JOINTS`` above its root."""
    links = [f"dummy_{axis}_translation_link" for axis in "xyz"] + [f"dummy_{axis}_rotation_link" for axis in "xyz"]
    clash = sorted(set(links) & set(robot.links) | set(FREE_BASE_JOINTS) & set(robot.by_name))
    if clash:
        robot.fail(f"already has the free base's links or joints {clash}")
    joints = []
    for index, (name, limits) in enumerate(zip(FREE_BASE_JOINTS, _FREE_BASE_LIMITS, strict=True)):
        axis = (float(index % 3 == 0), float(index % 3 == 1), float(index % 3 == 2))
        child = links[index + 1] if index < 5 else robot.root
        kind = "prismatic" if index < 3 else "revolute"
        joints.append(Joint(name, kind, links[index], child, axis=axis, limits=limits))
    return Robot(robot.name, (*links, *robot.links), (*joints, *robot.joints), robot.source)
