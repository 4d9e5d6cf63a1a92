"""A kinematic tree as plain data: links, joints and ``<mimic>`` couplings, checked, before any tensor.

The URDF reader produces a ``Robot``; ``CoupledFinger.to_tree()`` builds one by hand. Every structural
problem raises ``ValueError("<source>: <problem>")``, where ``source`` names the file.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import NoReturn

__all__ = ["MOVING", "Joint", "Mimic", "Robot"]

MOVING = ("revolute", "continuous", "prismatic")
"""Joint types with one coordinate; ``fixed`` joints have none."""

Vector = tuple[float, float, float]

_FLOAT32_MAX = 3.4028234663852886e38
"""The largest float32: a coupling beyond it overflows the float32 inputs that every model serves."""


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

    Construction checks that the links form one tree and that every ``<mimic>`` names a moving joint,
    forms no loop and composes to a multiplier and an offset that do not overflow float32.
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
        self._leaders  # noqa: B018 (resolving the couplings checks every <mimic>)

    # queries (each computed once: a frozen description) -----------------------------------------
    @cached_property
    def root(self) -> str:
        children = {joint.child for joint in self.joints}
        return next(link for link in self.links if link not in children)

    @cached_property
    def by_name(self) -> dict[str, Joint]:
        return {joint.name: joint for joint in self.joints}

    @cached_property
    def _children(self) -> dict[str, list[Joint]]:
        children: dict[str, list[Joint]] = {link: [] for link in self.links}
        for joint in self.joints:
            children[joint.parent].append(joint)
        return children

    def child_joints(self, link: str) -> list[Joint]:
        """The joints whose parent is ``link``, in file order."""
        return list(self._children[link])

    def descendants(self, link: str) -> list[str]:
        """``link`` and every link below it, parents before children (breadth first, file order)."""
        order = [link]
        for current in order:
            order.extend(joint.child for joint in self._children[current])
            if len(order) > len(self.links):
                break  # a loop below link; __post_init__ reports it
        return order

    def leaves(self) -> list[str]:
        """Links that are no joint's parent, in file order."""
        parents = {joint.parent for joint in self.joints}
        return [link for link in self.links if link not in parents]

    def fail(self, problem: str) -> NoReturn:
        raise ValueError(f"{self.source}: {problem}")

    # couplings --------------------------------------------------------------------------------
    @cached_property
    def _leaders(self) -> dict[str, tuple[str, float, float, int]]:
        """Mimic joint -> (its independent leader, composed multiplier, composed offset, chain length), checked:
        every ``<mimic>`` names a moving joint, forms no loop, and composes along its chain to a multiplier and
        an offset inside float32's range (what every model serves). Each chain is followed once."""
        joints: dict[str, Joint] = self.by_name
        leaders: dict[str, tuple[str, float, float, int]] = {}
        for joint in self.joints:
            if joint.mimic is None or joint.name in leaders:
                continue
            chain, seen = [joint], {joint.name}  # followed down to an independent or a resolved joint, then back up
            while chain[-1].mimic is not None and chain[-1].name not in leaders:
                where = f"the <mimic> of joint {chain[-1].name!r}"
                if not chain[-1].moving:
                    self.fail(f"{where}: a {chain[-1].kind} joint cannot mimic another joint")
                leader = joints.get(chain[-1].mimic.leader)
                if leader is None:
                    self.fail(f"{where} refers to the joint {chain[-1].mimic.leader!r}, which is missing")
                if not leader.moving:
                    self.fail(f"{where} refers to the {leader.kind} joint {leader.name!r}; expected a moving joint")
                if leader.name in seen:
                    names = [item.name for item in chain[chain.index(leader) :]]
                    self.fail(f"the <mimic> of joint {names[0]!r} forms a loop: {' -> '.join([*names, leader.name])}")
                chain.append(leader)
                seen.add(leader.name)
            for follower in reversed(chain[:-1]):
                leaders[follower.name] = self._composed(follower, leaders)
        return leaders

    def _composed(
        self, joint: Joint, leaders: dict[str, tuple[str, float, float, int]]
    ) -> tuple[str, float, float, int]:
        """``joint``'s entry of ``_leaders`` from its direct leader's (resolved before it, or independent)."""
        mimic = joint.mimic
        if mimic is None:  # an independent joint leads itself
            return joint.name, 1.0, 0.0, 0
        name, multiplier, offset, length = leaders.get(mimic.leader, (mimic.leader, 1.0, 0.0, 0))
        multiplier, offset = mimic.multiplier * multiplier, mimic.multiplier * offset + mimic.offset
        if not (abs(multiplier) <= _FLOAT32_MAX and abs(offset) <= _FLOAT32_MAX):
            self.fail(
                f"the <mimic> of joint {joint.name!r} follows {name!r} with multiplier {multiplier:.3g} and offset "
                f"{offset:.3g} (composed along its chain of mimics): it overflows; expected magnitudes within "
                f"float32's range ({_FLOAT32_MAX:.3g}), which every model serves"
            )
        return name, multiplier, offset, length + 1

    def leader_of(self, joint: Joint) -> tuple[str, float, float]:
        """The independent joint that drives ``joint`` and the composed (multiplier, offset) of its chain."""
        return self._leaders.get(joint.name, (joint.name, 1.0, 0.0, 0))[:3]

    def chain_length(self, name: str) -> int:
        """How many ``<mimic>`` links join the joint ``name`` to its independent leader (0 for an independent one)."""
        return self._leaders.get(name, (name, 1.0, 0.0, 0))[3]
