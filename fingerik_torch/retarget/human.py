"""A human-proportioned hand: 20 joint angles to the 21 MediaPipe keypoints, and motions to retarget.

``HumanHand`` is a ``KinematicTree`` (the project's one FK kernel) of a hand built from segment lengths
given as fractions of the hand length (wrist crease to the middle fingertip), from Buchholz, Armstrong
and Goldstein, "Anthropometric data for describing the kinematics of the human hand", Ergonomics 35(3),
261-273, 1992 (their Table of joint-centre-to-joint-centre segment lengths / hand length):

=========  ==========  =========  ========  ==========
finger     metacarpal  proximal   middle    distal
=========  ==========  =========  ========  ==========
thumb      0.251       0.196      -         0.158
index      0.374       0.265      0.143     0.097
middle     0.373       0.277      0.170     0.108
ring       0.336       0.259      0.165     0.107
little     0.295       0.206      0.117     0.093
=========  ==========  =========  ========  ==========

The carpal part of the middle ray (wrist crease to the middle finger's CMC joint) is what those leave of
the hand length: 1 - 0.373 - 0.277 - 0.170 - 0.108 = 0.072. Where the MCP and CMC joints sit across the
palm (and the thumb's base) is this model's own choice, of the order of an adult hand (MCP spread of
about a third of the hand length). Default hand length 0.18 m (adult, between the female and the male
means).

The keypoints come out in the right operator frame (``frame.to_operator_frame``): the wrist at the
origin, x palmar, y radial, z distal, with the wrist, the index MCP and the middle MCP in the plane
x = 0 and the middle MCP on the z axis, so that ``to_operator_frame`` gives them back unchanged. A left
hand is the mirror image (y negated): the left operator frame.

Joints (radians, 20, the order of ``HumanHand.joint_names``): per finger the MCP spread, MCP, PIP and DIP
flexion (positive flexes towards the palm, +x); the thumb's CMC abduction, CMC flexion (towards the
little finger), MCP and IP flexion. Motions (``human_motion``) drive the DIP at 2/3 of the PIP, the
human coupling of Rijpkema and Girard (1991), "Computer animation of knowledge-based human grasping".
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from ..tree.description import Joint, Robot
from ..tree.tree import KinematicTree
from .frame import NUM_KEYPOINTS, to_operator_frame

__all__ = [
    "FINGERS",
    "KEYPOINT_NAMES",
    "MOTIONS",
    "SEGMENT_RATIOS",
    "HumanHand",
    "HumanMotion",
    "human_motion",
]

FINGERS = ("thumb", "index", "middle", "ring", "little")
SEGMENT_RATIOS = {
    "thumb": (0.251, 0.196, 0.158),
    "index": (0.374, 0.265, 0.143, 0.097),
    "middle": (0.373, 0.277, 0.170, 0.108),
    "ring": (0.336, 0.259, 0.165, 0.107),
    "little": (0.295, 0.206, 0.117, 0.093),
}
"""Segment lengths / hand length (Buchholz et al. 1992): thumb metacarpal, proximal, distal; a finger's
metacarpal, proximal, middle, distal."""
CARPAL_RATIO = 1.0 - sum(SEGMENT_RATIOS["middle"])
"""Wrist crease to the middle finger's CMC joint / hand length."""

KEYPOINT_NAMES = (
    "wrist",
    *(f"thumb_{part}" for part in ("cmc", "mcp", "ip", "tip")),
    *(f"{finger}_{part}" for finger in FINGERS[1:] for part in ("mcp", "pip", "dip", "tip")),
)
"""The 21 MediaPipe hand landmarks in order (MediaPipe calls the little finger "pinky")."""

# Across the palm (y, radial positive) in hand lengths: the fingers' CMC and MCP joints, and how far
# (x, palmar positive) the ring and little MCPs sit in front of the palm plane (the metacarpal arch).
_CMC_Y = {"index": 0.05, "middle": 0.0, "ring": -0.04, "little": -0.075}
_MCP_Y = {"index": 0.115, "middle": 0.0, "ring": -0.10, "little": -0.19}
_MCP_X = {"index": 0.0, "middle": 0.0, "ring": 0.01, "little": 0.025}
_FAN = 0.5  # a relaxed finger points along half its metacarpal's angle from the middle ray
_THUMB_CMC = (0.04, 0.12, 0.11)  # (palmar, radial, distal) / hand length
_THUMB_DISTAL = (0.35, 0.6, 0.72)  # the thumb metacarpal's direction at zero angles
_THUMB_FLEXION = (0.5, -0.85, 0.0)  # where CMC flexion moves it: towards the palm and the little finger

_FINGER_LIMITS = ((-0.35, 0.35), (-0.3, 1.6), (0.0, 1.9), (0.0, 1.4))  # spread, MCP, PIP, DIP
_THUMB_LIMITS = ((-0.6, 0.8), (-0.4, 1.2), (-0.2, 1.0), (-0.3, 1.3))  # CMC abduction, CMC flexion, MCP, IP
_FLEX_AXIS = (0.0, 1.0, 0.0)  # a finger along +z flexes towards +x about +y
_SPREAD_AXIS = (1.0, 0.0, 0.0)

MOTIONS = ("open_close", "pinch", "fast", "mixed")


def _unit(vector: Sequence[float]) -> tuple[float, float, float]:
    norm = math.sqrt(sum(v * v for v in vector))
    return tuple(v / norm for v in vector)  # type: ignore[return-value]


def _cross(a: Sequence[float], b: Sequence[float]) -> tuple[float, float, float]:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _rpy(columns: Sequence[Sequence[float]]) -> tuple[float, float, float]:
    """URDF (roll, pitch, yaw) of the rotation whose columns are ``columns`` (R = Rz Ry Rx)."""
    (r00, r10, r20), (_, _, r21), (_, _, r22) = columns
    return (math.atan2(r21, r22), math.asin(-r20), math.atan2(r10, r00))


def human_hand_robot(hand_length: float = 0.18) -> Robot:
    """The right hand as a ``Robot`` description (module docstring), lengths in metres."""
    if not (isinstance(hand_length, (int, float)) and math.isfinite(hand_length) and 0.05 <= hand_length <= 0.4):
        raise ValueError(f"hand_length must be a number of metres in [0.05, 0.4], got {hand_length!r}")
    scale = float(hand_length)
    links, joints = ["wrist"], []

    def add(name: str, kind: str, parent: str, child: str, **values: object) -> None:
        links.append(child)
        joints.append(Joint(name, kind, parent, child, **values))  # type: ignore[arg-type]

    # thumb: a base frame whose z is the metacarpal's direction and whose x is where flexion moves it
    distal = _unit(_THUMB_DISTAL)
    along = sum(f * d for f, d in zip(_THUMB_FLEXION, distal, strict=True))
    towards = [f - along * d for f, d in zip(_THUMB_FLEXION, distal, strict=True)]
    x_axis = _unit(towards)
    frame = (x_axis, _cross(distal, x_axis), distal)
    metacarpal, proximal, tip = (ratio * scale for ratio in SEGMENT_RATIOS["thumb"])
    add("thumb_base", "fixed", "wrist", "thumb_cmc", xyz=tuple(v * scale for v in _THUMB_CMC), rpy=_rpy(frame))
    add("thumb_cmc_abduction", "revolute", "thumb_cmc", "thumb_abducted", axis=_SPREAD_AXIS, limits=_THUMB_LIMITS[0])
    add("thumb_cmc_flexion", "revolute", "thumb_abducted", "thumb_metacarpal", axis=_FLEX_AXIS, limits=_THUMB_LIMITS[1])
    add(
        "thumb_mcp_flexion",
        "revolute",
        "thumb_metacarpal",
        "thumb_mcp",
        xyz=(0.0, 0.0, metacarpal),
        axis=_FLEX_AXIS,
        limits=_THUMB_LIMITS[2],
    )
    add(
        "thumb_ip_flexion",
        "revolute",
        "thumb_mcp",
        "thumb_ip",
        xyz=(0.0, 0.0, proximal),
        axis=_FLEX_AXIS,
        limits=_THUMB_LIMITS[3],
    )
    add("thumb_tip_joint", "fixed", "thumb_ip", "thumb_tip", xyz=(0.0, 0.0, tip))

    for finger in FINGERS[1:]:
        metacarpal, proximal, middle, tip = (ratio * scale for ratio in SEGMENT_RATIOS[finger])
        across = _MCP_Y[finger] - _CMC_Y[finger]
        along = math.sqrt((metacarpal / scale) ** 2 - across**2)
        mcp = (_MCP_X[finger] * scale, _MCP_Y[finger] * scale, (CARPAL_RATIO + along) * scale)
        fan = -_FAN * math.atan2(across, along)  # about x: turns +z towards +y for a negative angle
        spread, mcp_limits, pip_limits, dip_limits = _FINGER_LIMITS
        add(f"{finger}_base", "fixed", "wrist", f"{finger}_mcp", xyz=mcp, rpy=(fan, 0.0, 0.0))
        add(f"{finger}_mcp_spread", "revolute", f"{finger}_mcp", f"{finger}_spread", axis=_SPREAD_AXIS, limits=spread)
        add(
            f"{finger}_mcp_flexion",
            "revolute",
            f"{finger}_spread",
            f"{finger}_proximal",
            axis=_FLEX_AXIS,
            limits=mcp_limits,
        )
        add(
            f"{finger}_pip_flexion",
            "revolute",
            f"{finger}_proximal",
            f"{finger}_pip",
            xyz=(0.0, 0.0, proximal),
            axis=_FLEX_AXIS,
            limits=pip_limits,
        )
        add(
            f"{finger}_dip_flexion",
            "revolute",
            f"{finger}_pip",
            f"{finger}_dip",
            xyz=(0.0, 0.0, middle),
            axis=_FLEX_AXIS,
            limits=dip_limits,
        )
        add(f"{finger}_tip_joint", "fixed", f"{finger}_dip", f"{finger}_tip", xyz=(0.0, 0.0, tip))
    return Robot("human_hand", tuple(links), tuple(joints), source=f"<human hand, {scale:g} m>")


class HumanHand(nn.Module):
    """A human hand: joint angles ``(..., 20)`` -> the 21 MediaPipe keypoints ``(..., 21, 3)`` in metres.

    ``hand(angles)`` gives the keypoints in the operator frame of ``side`` (module docstring); it is a
    ``KinematicTree`` underneath (``hand.tree``: FK, Jacobian, frames, limits), so it is differentiable
    and batched like every model of the project.

    Args:
        hand_length: wrist crease to the middle fingertip, metres (default 0.18).
        side: ``"right"`` or ``"left"`` (the mirror image).
        dtype: storage dtype.

    Attributes:
        joint_names: the 20 joints, thumb first, then index, middle, ring, little.
        limits: ``(20, 2)`` radians.
    """

    def __init__(self, hand_length: float = 0.18, side: str = "right", dtype: torch.dtype = torch.float64) -> None:
        super().__init__()
        if side not in ("right", "left"):
            raise ValueError(f"side must be 'right' or 'left', got {side!r}")
        self.hand_length, self.side = float(hand_length), side
        self.tree = KinematicTree(human_hand_robot(hand_length), tips=KEYPOINT_NAMES, dtype=dtype)
        self.joint_names = self.tree.joint_names
        mirror = torch.tensor([1.0, -1.0 if side == "left" else 1.0, 1.0], dtype=dtype)
        self.register_buffer("mirror", mirror)
        self._pinch_poses: dict[tuple[str, float], Tensor] = {}

    @property
    def limits(self) -> Tensor:
        return self.tree.limits

    @property
    def dof(self) -> int:
        return self.tree.dof

    def forward(self, angles: Tensor) -> Tensor:
        """Keypoints ``(..., 21, 3)`` in metres in the operator frame of ``side``."""
        return self.tree(angles) * self.mirror.to(angles.dtype)

    def pose(self, flexion: float, spread: float = 0.0, thumb: Sequence[float] = (0.0, 0.0, 0.0, 0.0)) -> Tensor:
        """``(20,)`` angles: every finger at ``flexion`` of its MCP and PIP range (DIP at 2/3 of the PIP),
        fanned by ``spread`` radians (index and little outwards), the thumb's four angles as given."""
        angles = []
        for finger in FINGERS[1:]:
            side = {"index": 1.0, "middle": 0.0, "ring": -0.5, "little": -1.0}[finger]
            mcp = flexion * _FINGER_LIMITS[1][1]
            pip = flexion * _FINGER_LIMITS[2][1]
            angles.append((-side * spread, mcp, pip, 2.0 / 3.0 * pip))
        values = [*thumb, *(value for finger in angles for value in finger)]
        return torch.tensor(values, dtype=self.limits.dtype, device=self.limits.device)

    def pinch_pose(self, finger: str, gap: float = 0.0) -> Tensor:
        """``(20,)`` angles with the thumb tip on the tip of ``finger`` (``gap`` metres short of it, along
        the line between them), the other fingers relaxed: the thumb found by ``solve_dls`` on this tree."""
        from ..solve.dls import solve_dls

        if finger not in FINGERS[1:]:
            raise ValueError(f"finger must be one of {FINGERS[1:]}, got {finger!r}")
        if (finger, gap) in self._pinch_poses:
            return self._pinch_poses[finger, gap].clone()
        position = FINGERS.index(finger) - 1
        angles = self.pose(0.15, 0.05, thumb=(0.3, 0.6, 0.3, 0.3))
        pinch = {
            "index": (0.0, 0.45, 0.55),
            "middle": (0.0, 0.5, 0.6),
            "ring": (0.0, 0.58, 0.62),
            "little": (0.0, 0.6, 0.6),
        }[finger]
        spread, mcp, pip = pinch
        start = 4 + 4 * position
        angles[start : start + 4] = torch.tensor(
            (spread, mcp * _FINGER_LIMITS[1][1], pip * _FINGER_LIMITS[2][1], 2.0 / 3.0 * pip * _FINGER_LIMITS[2][1]),
            dtype=angles.dtype,
        )
        keypoints = self.tree(angles)
        tip = keypoints[KEYPOINT_NAMES.index(f"{finger}_tip")]
        target = keypoints.clone()
        thumb_tip = KEYPOINT_NAMES.index("thumb_tip")
        offset = keypoints[thumb_tip] - tip
        target[thumb_tip] = tip + gap * offset / torch.linalg.vector_norm(offset)
        weights = torch.zeros(NUM_KEYPOINTS, dtype=angles.dtype)
        weights[thumb_tip] = 1.0
        # the relaxed pose lies far from the pinch: the damping of a cold start, not of a warm one
        result = solve_dls(self.tree, target, weights=weights, initial=angles, restarts=8, seed=0, damping=1.0)
        angles[:4] = result.theta[:4]
        self._pinch_poses[finger, gap] = angles.detach().clone()
        return angles

    def extra_repr(self) -> str:
        return f"hand_length={self.hand_length:g} m, side={self.side!r}"


@dataclass
class HumanMotion:
    """A generated sequence of F frames.

    Attributes:
        keypoints: ``(F, 21, 3)`` metres in the operator frame (noise and dropped frames included): the
            input of ``Retargeter.retarget``.
        world: ``(F, 21, 3)`` the same landmarks in a world frame (the wrist moving), as a tracker gives
            them: ``to_operator_frame(world, side)`` is ``keypoints``.
        angles: ``(F, 20)`` the joint angles that made them.
        pinch_finger: ``(F,)`` long: 1-4 (index..little) on frames where the thumb holds a pinch, else -1.
        dropped: ``(F,)`` bool: frames made all NaN (a lost detection).
    """

    keypoints: Tensor
    world: Tensor
    angles: Tensor
    pinch_finger: Tensor
    dropped: Tensor


@functools.cache
def _default_hand() -> HumanHand:
    """``HumanHand()``, made once (its pinch poses are solved once)."""
    return HumanHand()


def _blend(start: Tensor, end: Tensor, frames: int) -> Tensor:
    """``(frames, D)`` from ``start`` to ``end`` along a half cosine (zero velocity at both ends)."""
    t = torch.linspace(0.0, 1.0, frames, dtype=start.dtype)[:, None]
    return start + (end - start) * (1.0 - torch.cos(math.pi * t)) / 2.0


def _open_close(hand: HumanHand, frames: int, cycles: float) -> Tensor:
    rest = hand.pose(0.08, 0.12, thumb=(0.1, 0.1, 0.1, 0.1))
    fist = hand.pose(0.85, 0.0, thumb=(0.2, 0.9, 0.6, 0.8))
    t = torch.linspace(0.0, 1.0, frames, dtype=rest.dtype)[:, None]
    return rest + (fist - rest) * (1.0 - torch.cos(2.0 * math.pi * cycles * t)) / 2.0


def _pinches(hand: HumanHand, frames: int) -> tuple[Tensor, Tensor]:
    """Thumb to each fingertip in turn: approach, hold, release; the pinch finger on the hold frames."""
    rest = hand.pose(0.15, 0.05, thumb=(0.3, 0.6, 0.3, 0.3))
    parts, labels = [], []
    per_finger = [frames // 4 + (1 if i < frames % 4 else 0) for i in range(4)]
    for number, (finger, count) in enumerate(zip(FINGERS[1:], per_finger, strict=True), start=1):
        pinch = hand.pinch_pose(finger)
        approach, hold = (count * 3) // 10, (count * 4) // 10
        release = count - approach - hold
        parts += [_blend(rest, pinch, approach), pinch.expand(hold, -1), _blend(pinch, rest, release)]
        labels += [torch.full((approach,), -1), torch.full((hold,), number), torch.full((release,), -1)]
    return torch.cat(parts), torch.cat(labels).long()


def _fast(hand: HumanHand, frames: int, generator: torch.Generator, every: int) -> Tensor:
    """Key poses drawn inside natural ranges every ``every`` frames, joined by half cosines: fast motion."""
    keys = frames // every + 2
    flexion = torch.rand(keys, 4, generator=generator, dtype=torch.float64)  # per finger
    spread = 0.3 * torch.rand(keys, generator=generator, dtype=torch.float64)
    thumb = torch.rand(keys, 4, generator=generator, dtype=torch.float64)
    lower, upper = (torch.tensor(v, dtype=torch.float64) for v in zip(*_THUMB_LIMITS, strict=True))
    poses = []
    for k in range(keys):
        pose = hand.pose(0.0, float(spread[k]), thumb=(lower + 0.8 * thumb[k] * (upper - lower)).tolist())
        for position in range(4):
            mcp, pip = (0.9 * flexion[k, position] * limits[1] for limits in _FINGER_LIMITS[1:3])
            pose[5 + 4 * position : 8 + 4 * position] = torch.stack((mcp, pip, 2.0 / 3.0 * pip))
        poses.append(pose)
    segments = [_blend(poses[k], poses[k + 1], every + 1)[:-1] for k in range(keys - 1)]
    return torch.cat(segments)[:frames]


def _wrist_motion(frames: int, generator: torch.Generator, moving: bool, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
    """``(F, 3, 3)`` rotations and ``(F, 3)`` translations of the hand in the world: a smooth random wave."""
    t = torch.linspace(0.0, 1.0, frames, dtype=dtype)[:, None]
    phase = 2.0 * math.pi * torch.rand(2, 3, generator=generator, dtype=dtype)
    amplitude = (0.6 if moving else 0.0) * torch.ones(3, dtype=dtype)
    rotation_vector = torch.randn(3, generator=generator, dtype=dtype) + amplitude * torch.sin(
        2 * math.pi * t + phase[0]
    )
    translation = torch.tensor([0.05, -0.1, 0.45], dtype=dtype) + (0.1 if moving else 0.0) * torch.sin(
        2 * math.pi * t + phase[1]
    )
    angle = torch.linalg.vector_norm(rotation_vector, dim=-1, keepdim=True)[..., None]
    axis = rotation_vector / angle[..., 0]
    cross = torch.zeros(frames, 3, 3, dtype=dtype)
    cross[:, 0, 1], cross[:, 0, 2], cross[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    cross = cross - cross.transpose(1, 2)
    rotation = torch.eye(3, dtype=dtype) + torch.sin(angle) * cross + (1.0 - torch.cos(angle)) * cross @ cross
    return rotation, translation


def human_motion(
    kind: str = "mixed",
    frames: int = 300,
    *,
    hand: HumanHand | None = None,
    noise: float = 0.0,
    dropped: float = 0.0,
    moving_wrist: bool = True,
    seed: int = 0,
    fast_every: int = 4,
) -> HumanMotion:
    """A human keypoint sequence to retarget, the same for the same arguments (a seeded generator).

    Args:
        kind: ``"open_close"`` (a smooth open-close of every finger, two cycles), ``"pinch"`` (the thumb
            tip to the index, middle, ring and little tips in turn: approach, hold, release), ``"fast"``
            (random poses every ``fast_every`` frames), or ``"mixed"`` (the three, a third each).
        frames: F >= 8.
        hand: the hand (default ``HumanHand()``, right, 0.18 m).
        noise: standard deviation in metres of Gaussian noise on every world landmark (the operator frame
            is fitted to the noisy landmarks, as for a tracker's output).
        dropped: the fraction of frames made all NaN (lost detections), chosen at random.
        moving_wrist: the hand turns and moves in the world frame (else a fixed random pose).
        seed: of the fast poses, the wrist motion, the noise and the dropped frames.
        fast_every: frames between two key poses of the fast motion.
    """
    if kind not in MOTIONS:
        raise ValueError(f"kind must be one of {MOTIONS}, got {kind!r}")
    if not (isinstance(frames, int) and frames >= 8):
        raise ValueError(f"frames must be an int >= 8, got {frames!r}")
    if not (math.isfinite(noise) and noise >= 0.0) or not (0.0 <= dropped < 1.0):
        raise ValueError(f"noise must be >= 0 metres and dropped in [0, 1), got {noise!r} and {dropped!r}")
    hand = _default_hand() if hand is None else hand
    generator = torch.Generator().manual_seed(seed)
    no_pinch = torch.full((frames,), -1, dtype=torch.long)
    if kind == "open_close":
        angles, pinch_finger = _open_close(hand, frames, cycles=2.0), no_pinch
    elif kind == "pinch":
        angles, pinch_finger = _pinches(hand, frames)
    elif kind == "fast":
        angles, pinch_finger = _fast(hand, frames, generator, fast_every), no_pinch
    else:
        third = frames // 3
        pinch_angles, pinch_labels = _pinches(hand, third)
        fast_angles = _fast(hand, frames - 2 * third, generator, fast_every)
        angles = torch.cat((_open_close(hand, third, cycles=1.0), pinch_angles, fast_angles))
        pinch_finger = torch.cat((no_pinch[:third], pinch_labels, no_pinch[: len(fast_angles)]))
    angles = angles.to(hand.limits.dtype)
    local = hand(angles)
    rotation, translation = _wrist_motion(frames, generator, moving_wrist, local.dtype)
    world = local @ rotation.transpose(1, 2) + translation[:, None, :]
    world = world + noise * torch.randn(world.shape, generator=generator, dtype=world.dtype)
    lost = torch.zeros(frames, dtype=torch.bool)
    lost[torch.randperm(frames, generator=generator)[: round(dropped * frames)]] = True
    world = world.masked_fill(lost[:, None, None], math.nan)
    keypoints = to_operator_frame(world, hand.side)
    return HumanMotion(keypoints, world, angles, pinch_finger, lost)
