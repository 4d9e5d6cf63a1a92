"""Robot hands of this project's own design with the kinematic structures of real ones, for
``scripts/make_urdf.py``: ``leap_like``, ``allegro_like``, ``shadow_like``, ``inspire_like``,
``ability_like`` and ``svh_like``.

Each has the joints, the couplings and limits of the order of the product it is named after; the
geometry is of the order of a human hand, written here, not taken from any product's files. The root
frame of every hand is the operator frame of hand retargeting: x palmar (the palm faces +x), y towards
the thumb, z along the fingers. The designs below are written in a design frame turned from it by -90
degrees about z (the palm faces -y, the fingers are spread along x with the index and the thumb at +x,
a finger flexes about +x and spreads about y); ``_Builder`` turns the joints on the root into the root
frame. Every fingertip is a fixed link ``<finger>_tip`` (thumb, index, middle, ring, little).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from fingerik_torch.model.description import Joint, Mimic, Robot

__all__ = ["ROBOT_HANDS"]

Vector = tuple[float, float, float]
FLEX: Vector = (1.0, 0.0, 0.0)
"""Flexion towards the palm (-y) of a finger pointing along +z."""
SPREAD: Vector = (0.0, 1.0, 0.0)
"""Spread (abduction) of a finger pointing along +z: positive towards +x."""
THUMB_FRAME: Vector = (0.4, 0.8, 0.0)
"""rpy of a thumb's base frame: its z points out (+x), towards the palm (-y) and up (+z)."""


def _unit(x: float, y: float, z: float) -> Vector:
    norm = math.sqrt(x * x + y * y + z * z)
    return (x / norm, y / norm, z / norm)


@dataclass(frozen=True)
class Segment:
    """One moving joint of a chain and the link it moves; ``xyz`` places it in the previous link."""

    joint: str
    link: str
    xyz: Vector
    axis: Vector
    limits: tuple[float, float]
    mimic: Mimic | None = None
    rpy: Vector = (0.0, 0.0, 0.0)


class _Builder:
    """Links and joints written in the design frame; a joint on the root is turned into the root frame."""

    def __init__(self, root: str) -> None:
        self.links, self.joints = [root], []

    def _placed(self, parent: str, xyz: Vector, rpy: Vector) -> tuple[Vector, Vector]:
        """The origin of a joint on ``parent``, turned by +90 degrees about z where ``parent`` is the root
        (URDF's R = Rz(yaw) Ry(pitch) Rx(roll): the turn adds to the yaw)."""
        if parent != self.links[0]:
            return xyz, rpy
        x, y, z = xyz
        return (0.0 - y, x, z), (rpy[0], rpy[1], rpy[2] + math.pi / 2)  # 0.0 - y: no -0 in the file

    def fixed(self, name: str, parent: str, child: str, xyz: Vector, rpy: Vector = (0.0, 0.0, 0.0)) -> str:
        self.links.append(child)
        self.joints.append(Joint(name, "fixed", parent, child, *self._placed(parent, xyz, rpy)))
        return child

    def chain(
        self, parent: str, segments: Sequence[Segment], tip: str | None, tip_xyz: Vector = (0.0, 0.0, 0.0)
    ) -> None:
        """``segments`` from ``parent``, then the fixed link ``tip`` (if any) at ``tip_xyz`` after the last."""
        for segment in segments:
            self.links.append(segment.link)
            self.joints.append(
                Joint(
                    segment.joint,
                    "revolute",
                    parent,
                    segment.link,
                    *self._placed(parent, segment.xyz, segment.rpy),
                    segment.axis,
                    segment.limits,
                    segment.mimic,
                )
            )
            parent = segment.link
        if tip is not None:
            self.fixed(f"{tip}_joint", parent, tip, tip_xyz)

    def robot(self, name: str) -> Robot:
        return Robot(name, tuple(self.links), tuple(self.joints), name)


def leap_like() -> Robot:
    """LEAP-hand structure: 16 independent joints; index, middle and ring of MCP side, MCP forward, PIP and
    DIP; a thumb of four (CMC side, CMC forward, MCP, IP); the wide ranges of the real hand."""
    hand = _Builder("palm")
    hand.chain(
        "palm",
        [
            Segment("thumb_cmc_side", "thumb_base", (0.028, -0.014, 0.02), (0.0, -1.0, 0.0), (-0.349, 2.094),
                    rpy=THUMB_FRAME),
            Segment("thumb_cmc_forward", "thumb_metacarpal", (0.0, 0.0, 0.014), FLEX, (-0.47, 2.443)),
            Segment("thumb_mcp", "thumb_proximal", (0.0, 0.0, 0.046), FLEX, (-1.2, 1.9)),
            Segment("thumb_ip", "thumb_distal", (0.0, 0.0, 0.035), FLEX, (-1.34, 1.88)),
        ],
        "thumb_tip",
        (0.0, -0.004, 0.04),
    )  # fmt: skip
    fingers = {  # name: (knuckle on the palm, spread angle of the base, proximal, middle, distal lengths)
        "index": ((0.038, 0.0, 0.098), -0.03, 0.05, 0.036, 0.043),
        "middle": ((0.0, 0.0, 0.1), 0.0, 0.05, 0.036, 0.043),
        "ring": ((-0.038, 0.0, 0.096), 0.03, 0.05, 0.036, 0.043),
    }
    for name, (xyz, spread, proximal, middle, distal) in fingers.items():
        hand.chain(
            "palm",
            [
                Segment(f"{name}_mcp_side", f"{name}_knuckle", xyz, SPREAD, (-1.047, 1.047), rpy=(0.0, spread, 0.0)),
                Segment(f"{name}_mcp_forward", f"{name}_proximal", (0.0, 0.0, 0.012), FLEX, (-0.314, 2.23)),
                Segment(f"{name}_pip", f"{name}_middle", (0.0, 0.0, proximal), FLEX, (-0.506, 1.885)),
                Segment(f"{name}_dip", f"{name}_distal", (0.0, 0.0, middle), FLEX, (-0.366, 2.042)),
            ],
            f"{name}_tip",
            (0.0, -0.004, distal),
        )
    return hand.robot("leap_like")


def allegro_like() -> Robot:
    """Allegro structure: 16 independent joints; index, middle and ring of a spread joint and three flexion
    joints, a thumb of four; and a fixed frame ``wrist`` on the palm, a leaf that is no fingertip."""
    hand = _Builder("palm")
    hand.fixed("wrist_joint", "palm", "wrist", (0.0, 0.0, -0.04))
    hand.chain(
        "palm",
        [
            Segment("thumb_rotation", "thumb_base", (0.03, -0.016, 0.018), (0.0, 0.0, 1.0), (0.263, 1.396),
                    rpy=THUMB_FRAME),
            Segment("thumb_abduction", "thumb_proximal", (0.0, 0.0, 0.018), (0.0, -1.0, 0.0), (-0.105, 1.163)),
            Segment("thumb_mcp", "thumb_middle", (0.0, 0.0, 0.051), FLEX, (-0.189, 1.644)),
            Segment("thumb_ip", "thumb_distal", (0.0, 0.0, 0.042), FLEX, (-0.162, 1.719)),
        ],
        "thumb_tip",
        (0.0, 0.0, 0.046),
    )  # fmt: skip
    fingers = {"index": 0.0435, "middle": 0.0, "ring": -0.0435}  # name: x of the base on the palm
    for name, x in fingers.items():
        hand.chain(
            "palm",
            [
                Segment(f"{name}_spread", f"{name}_base", (x, 0.0, 0.095), SPREAD, (-0.47, 0.47)),
                Segment(f"{name}_mcp", f"{name}_proximal", (0.0, 0.0, 0.0164), FLEX, (-0.196, 1.61)),
                Segment(f"{name}_pip", f"{name}_middle", (0.0, 0.0, 0.054), FLEX, (-0.174, 1.709)),
                Segment(f"{name}_dip", f"{name}_distal", (0.0, 0.0, 0.0384), FLEX, (-0.227, 1.618)),
            ],
            f"{name}_tip",
            (0.0, 0.0, 0.0424),
        )
    return hand.robot("allegro_like")


def shadow_like() -> Robot:
    """Shadow-hand structure: 24 joints, 20 independent. Two wrist joints; first, middle and ring fingers of
    J4 (spread), J3, J2 and J1, the distal J1 following J2 (the tendon that couples them); the little finger
    with a metacarpal J5 before them; a thumb of five (THJ5..THJ1). Fixed leaves ``imu`` on the palm and
    ``ee_link`` on the forearm, no fingertips. Joint names as the Shadow hand's (FF, MF, RF, LF, TH = index,
    middle, ring, little, thumb); link names spell the finger."""
    hand = _Builder("forearm")
    hand.fixed("ee_joint", "forearm", "ee_link", (0.0, 0.0, 0.0), (0.0, 0.0, math.pi / 2))
    hand.chain(
        "forearm",
        [
            Segment("WRJ2", "wrist", (0.0, -0.01, 0.213), SPREAD, (-0.524, 0.175)),
            Segment("WRJ1", "palm", (0.0, 0.0, 0.034), FLEX, (-0.698, 0.489)),
        ],
        None,
    )
    hand.fixed("imu_joint", "palm", "imu", (0.01, -0.008, 0.05))
    hand.chain(
        "palm",
        [
            Segment("THJ5", "thumb_base", (0.034, -0.0085, 0.029), (0.0, 0.0, -1.0), (-1.047, 1.047),
                    rpy=(0.0, 0.785, 0.0)),
            Segment("THJ4", "thumb_proximal", (0.0, 0.0, 0.0), FLEX, (0.0, 1.222)),
            Segment("THJ3", "thumb_hub", (0.0, 0.0, 0.038), FLEX, (-0.209, 0.209)),
            Segment("THJ2", "thumb_middle", (0.0, 0.0, 0.0), (0.0, -1.0, 0.0), (-0.698, 0.698)),
            Segment("THJ1", "thumb_distal", (0.0, 0.0, 0.032), (0.0, -1.0, 0.0), (-0.262, 1.571)),
        ],
        "thumb_tip",
        (0.0, 0.0, 0.0275),
    )  # fmt: skip

    def finger(prefix: str, name: str, knuckle: Vector, before: Sequence[Segment] = ()) -> None:
        hand.chain(
            "palm",
            [
                *before,
                Segment(f"{prefix}J4", f"{name}_knuckle", knuckle, (0.0, -1.0, 0.0), (-0.349, 0.349)),
                Segment(f"{prefix}J3", f"{name}_proximal", (0.0, 0.0, 0.0), FLEX, (-0.262, 1.571)),
                Segment(f"{prefix}J2", f"{name}_middle", (0.0, 0.0, 0.045), FLEX, (0.0, 1.571)),
                Segment(f"{prefix}J1", f"{name}_distal", (0.0, 0.0, 0.025), FLEX, (0.0, 1.571),
                        Mimic(f"{prefix}J2", 1.0, 0.0)),
            ],
            f"{name}_tip",
            (0.0, 0.0, 0.026),
        )  # fmt: skip

    finger("FF", "index", (0.033, 0.0, 0.095))
    finger("MF", "middle", (0.011, 0.0, 0.099))
    finger("RF", "ring", (-0.011, 0.0, 0.095))
    metacarpal = Segment("LFJ5", "little_metacarpal", (-0.033, 0.0, 0.0207), _unit(0.5736, 0.0, 0.8192), (0.0, 0.785))
    finger("LF", "little", (0.0, 0.0, 0.066), [metacarpal])
    return hand.robot("shadow_like")


def inspire_like() -> Robot:
    """Inspire structure: 12 joints driven by 6 actuators. Index, middle, ring and little of a proximal joint
    and an intermediate joint that follows it (multiplier and offset); a thumb of yaw and pitch, with its
    intermediate and distal joints both following the pitch."""
    hand = _Builder("palm")
    hand.chain(
        "palm",
        [
            Segment("thumb_yaw", "thumb_base", (0.027, -0.016, 0.065), (0.0, 0.0, -1.0), (0.0, 1.308)),
            Segment("thumb_pitch", "thumb_proximal", (0.012, 0.0, 0.0), FLEX, (0.0, 0.6), rpy=(0.0, 1.2, 0.0)),
            Segment("thumb_intermediate", "thumb_intermediate", (0.0, 0.0, 0.042), FLEX, (0.0, 0.8),
                    Mimic("thumb_pitch", 1.334, 0.0)),
            Segment("thumb_distal", "thumb_distal", (0.0, 0.0, 0.022), FLEX, (0.0, 0.4),
                    Mimic("thumb_pitch", 0.667, 0.0)),
        ],
        "thumb_tip",
        (0.0, -0.004, 0.024),
    )  # fmt: skip
    fingers = {  # name: (x of the knuckle, its height, proximal length, intermediate to tip, multiplier, offset)
        "index": (0.032, 0.145, 0.032, 0.046, 1.064, -0.045),
        "middle": (0.011, 0.148, 0.033, 0.05, 1.07, -0.05),
        "ring": (-0.011, 0.144, 0.032, 0.047, 1.06, -0.045),
        "little": (-0.031, 0.138, 0.03, 0.038, 1.055, -0.04),
    }
    for name, (x, z, proximal, distal, multiplier, offset) in fingers.items():
        hand.chain(
            "palm",
            [
                Segment(f"{name}_proximal", f"{name}_proximal", (x, 0.0, z), FLEX, (0.0, 1.47)),
                Segment(f"{name}_intermediate", f"{name}_intermediate", (0.0, 0.0, proximal), FLEX, (-0.045, 1.56),
                        Mimic(f"{name}_proximal", multiplier, offset)),
            ],
            f"{name}_tip",
            (0.0, -0.006, distal),
        )  # fmt: skip
    return hand.robot("inspire_like")


def ability_like() -> Robot:
    """PSYONIC Ability structure: 10 joints driven by 6 motors. Index, middle, ring and little of q1 and q2,
    q2 following q1 with a multiplier and an offset (a four-bar linkage's fit); a thumb of rotation (q1)
    and flexion (q2)."""
    hand = _Builder("palm")
    hand.chain(
        "palm",
        [
            Segment("thumb_q1", "thumb_base", (0.024, -0.012, 0.03), (0.0, 0.0, 1.0), (-2.0944, 0.0)),
            Segment("thumb_q2", "thumb_proximal", (0.028, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 2.0944)),
        ],
        "thumb_tip",
        (0.062, -0.01, 0.0),
    )
    fingers = {"index": (0.028, 0.098), "middle": (0.009, 0.1), "ring": (-0.01, 0.096), "little": (-0.028, 0.09)}
    for name, (x, z) in fingers.items():
        hand.chain(
            "palm",
            [
                Segment(f"{name}_q1", f"{name}_proximal", (x, 0.0, z), FLEX, (0.0, 2.0944)),
                Segment(f"{name}_q2", f"{name}_distal", (0.0, 0.0, 0.0385), FLEX, (0.0, 2.6586),
                        Mimic(f"{name}_q1", 1.0585, 0.7235)),
            ],
            f"{name}_tip",
            (0.0, -0.009, 0.038 if name == "little" else 0.046),
        )  # fmt: skip
    return hand.robot("ability_like")


def svh_like() -> Robot:
    """Schunk SVH structure: 20 joints driven by 9 actuators. Thumb opposition and flexion (the flexion
    drives its two distal joints); index and middle with a proximal and a distal actuator each (the distal
    one drives the last joint too); ring and little with one flexion actuator for all three joints; one
    spread actuator (``finger_spread``) turning the little finger and, at half the angle, the index and the
    ring; a palm arch that follows the thumb's opposition and carries the little finger."""
    hand = _Builder("base_link")
    hand.chain(
        "base_link",
        [
            Segment("thumb_opposition", "thumb_base", (0.018, -0.012, 0.03), (0.0, 0.0, -1.0), (0.0, 0.9879)),
            Segment("thumb_flexion", "thumb_proximal", (0.014, -0.01, 0.011), _unit(0.0, -1.0, 0.2), (0.0, 0.9704)),
            Segment("thumb_mcp", "thumb_middle", (0.044, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.98506),
                    Mimic("thumb_flexion", 1.01511, 0.0)),
            Segment("thumb_ip", "thumb_distal", (0.03, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 1.406),
                    Mimic("thumb_flexion", 1.44889, 0.0)),
        ],
        "thumb_tip",
        (0.024, -0.002, 0.0),
    )  # fmt: skip

    def flexion(name: str, upper: float, pip: Mimic | None, dip: Mimic, xyz: Vector) -> list[Segment]:
        """MCP (actuated, up to ``upper``), PIP (actuated or following) and DIP (following) of a finger."""
        return [
            Segment(f"{name}_mcp", f"{name}_proximal", xyz, FLEX, (0.0, upper)),
            Segment(f"{name}_pip", f"{name}_middle", (0.0, 0.0, 0.0475), FLEX, (0.0, 1.334), pip),
            Segment(f"{name}_dip", f"{name}_distal", (0.0, 0.0, 0.026), FLEX, (0.0, 1.394), dip),
        ]

    half = Mimic("finger_spread", 0.5, 0.0)
    chains = {
        "index": [Segment("index_spread", "index_base", (0.025, 0.0, 0.11), SPREAD, (0.0, 0.28), half),
                  *flexion("index", 0.7985, None, Mimic("index_pip", 1.4559, 0.0), (0.0, 0.0, 0.01))],
        "middle": flexion("middle", 0.7985, None, Mimic("middle_pip", 1.4559, 0.0), (0.0, 0.0, 0.12)),
        "ring": [Segment("ring_spread", "ring_base", (-0.025, 0.0, 0.108), (0.0, -1.0, 0.0), (0.0, 0.28), half),
                 *flexion("ring", 0.9818, Mimic("ring_mcp", 1.3588, 0.0), Mimic("ring_mcp", 1.42093, 0.0),
                          (0.0, 0.0, 0.01))],
        "little": [Segment("palm_arch", "little_metacarpal", (-0.03, 0.0, 0.04), _unit(0.3, 0.0, 1.0),
                           (0.0, 0.9879), Mimic("thumb_opposition", 1.0, 0.0)),
                   Segment("finger_spread", "little_base", (-0.018, 0.0, 0.055), (0.0, -1.0, 0.0), (0.0, 0.5)),
                   *flexion("little", 0.9818, Mimic("little_mcp", 1.3588, 0.0), Mimic("little_mcp", 1.42307, 0.0),
                            (0.0, 0.0, 0.01))],
    }  # fmt: skip
    for name, segments in chains.items():
        hand.chain("base_link", segments, f"{name}_tip", (0.0, -0.002, 0.022))
    return hand.robot("svh_like")


ROBOT_HANDS: tuple[Callable[[], Robot], ...] = (
    leap_like,
    allegro_like,
    shadow_like,
    inspire_like,
    ability_like,
    svh_like,
)
"""The designs written to ``models/<name>.urdf``."""
