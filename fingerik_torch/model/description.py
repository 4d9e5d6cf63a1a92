"""A kinematic tree as plain data: links, joints and ``<mimic>`` couplings, checked, before any tensor.

The URDF reader produces a ``Robot``; ``CoupledFinger.to_tree()`` builds one by hand. Every structural
problem raises ``ValueError("<source>: <problem>")``, where ``source`` names the file.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NoReturn

__all__ = ["MOVING", "Joint", "Mimic", "Robot"]

MOVING = ("revolute", "continuous", "prismatic")
"""Joint types with one coordinate; ``fixed`` joints have none."""

Vector = tuple[float, float, float]


@dataclass(frozen=True)
class Mimic:
    """q_joint = multiplier * q_leader + offset (URDF ``<mimic>``; the paper's eq. 1 with offset 0)."""

    leader: str
    multiplier: float
    offset: float


@dataclass(frozen=True)
class Joint:
    """One joint: ``origin`` (xyz, rpy) places its frame in the parent link; it moves about or along ``axis``.

    ``limits`` are (lower, upper), +-inf where none; ``axis`` is a unit vector.
    """

    name: str
    kind: str
    parent: str
    child: str
    xyz: Vector = (0.0, 0.0, 0.0)
    rpy: Vector = (0.0, 0.0, 0.0)
    axis: Vector = (1.0, 0.0, 0.0)
    limits: tuple[float, float] = (-math.inf, math.inf)
    mimic: Mimic | None = None

    @property
    def moving(self) -> bool:
        return self.kind in MOVING


@dataclass(frozen=True)
class Robot:
    """A tree of ``links`` joined by ``joints``, as read from ``source`` (a file name, or what built it).

    Construction checks that the links form one tree and that every ``<mimic>`` names a moving joint
    and forms no loop.
    """

    name: str
    links: tuple[str, ...]
    joints: tuple[Joint, ...]
    source: str = "<robot>"

    def __post_init__(self) -> None:
        if len(set(self.links)) != len(self.links):
            self.fail("two <link> elements share a name")
        if not self.links:
            self.fail("the robot has no <link>")
        known = set(self.links)
        names, children = set(), set()
        for joint in self.joints:
            where = f"joint {joint.name!r}"
            if joint.kind not in (*MOVING, "fixed"):
                self.fail(f"{where} has type {joint.kind!r}; supported: {(*MOVING, 'fixed')}")
            for link in (joint.parent, joint.child):
                if link not in known:
                    self.fail(f"{where} refers to the link {link!r}, which is not defined")
            if joint.name in names:
                self.fail(f"two <joint> elements share the name {joint.name!r}")
            if joint.child in children:
                self.fail(f"the link {joint.child!r} is the child of two joints (the links must form a tree)")
            names.add(joint.name)
            children.add(joint.child)
        roots = [link for link in self.links if link not in children]
        if len(roots) != 1:
            self.fail(f"expected one root link (a link that is no joint's child), got {roots or 'none: a loop'}")
        if len(self.descendants(roots[0])) != len(self.links):
            self.fail("the joints form a loop")
        self._check_mimics()

    # queries ----------------------------------------------------------------------------------
    @property
    def root(self) -> str:
        children = {joint.child for joint in self.joints}
        return next(link for link in self.links if link not in children)

    @property
    def by_name(self) -> dict[str, Joint]:
        return {joint.name: joint for joint in self.joints}

    def child_joints(self, link: str) -> list[Joint]:
        """The joints whose parent is ``link``, in file order."""
        return [joint for joint in self.joints if joint.parent == link]

    def descendants(self, link: str) -> list[str]:
        """``link`` and every link below it, parents before children (breadth first, file order)."""
        order = [link]
        for current in order:
            order.extend(joint.child for joint in self.child_joints(current))
            if len(order) > len(self.links):
                break  # a loop below link; __post_init__ reports it
        return order

    def leaves(self) -> list[str]:
        """Links that are no joint's parent, in file order (the default tips)."""
        parents = {joint.parent for joint in self.joints}
        return [link for link in self.links if link not in parents]

    def fail(self, problem: str) -> NoReturn:
        raise ValueError(f"{self.source}: {problem}")

    # couplings --------------------------------------------------------------------------------
    def _check_mimics(self) -> None:
        joints = self.by_name
        for joint in self.joints:
            if joint.mimic is None:
                continue
            where = f"the <mimic> of joint {joint.name!r}"
            if not joint.moving:
                self.fail(f"{where}: a {joint.kind} joint cannot mimic another joint")
            chain = [joint.name]
            leader = joint.mimic.leader
            while True:
                if leader not in joints:
                    self.fail(f"{where} refers to the joint {leader!r}, which is missing")
                if not joints[leader].moving:
                    self.fail(f"{where} refers to the {joints[leader].kind} joint {leader!r}; expected a moving joint")
                if leader in chain:
                    self.fail(f"{where} forms a loop: {' -> '.join([*chain, leader])}")
                chain.append(leader)
                if joints[leader].mimic is None:
                    break
                leader = joints[leader].mimic.leader

    def leader_of(self, joint: Joint) -> tuple[str, float, float]:
        """The independent joint that drives ``joint`` and the composed (multiplier, offset) of its chain."""
        multiplier, offset = 1.0, 0.0
        joints = self.by_name
        while joint.mimic is not None:
            offset = multiplier * joint.mimic.offset + offset
            multiplier = multiplier * joint.mimic.multiplier
            joint = joints[joint.mimic.leader]
        return joint.name, multiplier, offset
