"""``KinematicTree``: batched forward kinematics and Jacobians of any tree of links with coupled joints.

The constants (each joint's origin with the fixed joints above it folded in, the Rodrigues terms of its
axis, the tips' offsets) are computed once in float64 from the file's numbers and kept as buffers; each
call casts them to the input's dtype, computes every joint's motion in one op (``kernel.joint_motion``)
and composes the frames depth by depth (``kernel.compose``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from .._checks import check_points
from . import kernel
from .coupling import Coupling
from .description import Joint, Robot

__all__ = ["KinematicTree", "origin_matrix"]


def origin_matrix(xyz: Sequence[float], rpy: Sequence[float]) -> Tensor:
    """``(4, 4)`` float64 transform of an ``<origin>``: R = Rz(yaw) Ry(pitch) Rx(roll) (URDF convention)."""
    roll, pitch, yaw = rpy
    cr, sr, cp, sp, cy, sy = (f(a) for a in (roll, pitch, yaw) for f in (math.cos, math.sin))
    rotation = [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]
    matrix = torch.eye(4, dtype=torch.float64)
    matrix[:3, :3] = torch.tensor(rotation, dtype=torch.float64)
    matrix[:3, 3] = torch.tensor(xyz, dtype=torch.float64)
    return matrix


_ROUNDING = 1e-12
"""Relative change below which a mimic joint's limits are taken as its leader's (the file's rounding)."""


def _cross_matrix(axis: Sequence[float]) -> Tensor:
    x, y, z = axis
    return torch.tensor([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]], dtype=torch.float64)


def _stack(matrices: list[Tensor], shape: tuple[int, ...]) -> Tensor:
    return torch.stack(matrices) if matrices else torch.zeros(0, *shape, dtype=torch.float64)


@dataclass
class _Layout:
    """The tree below ``root`` with the fixed joints folded in.

    ``order``: the moving joints by depth (file order within a depth), frame i + 1 being joint i's child;
    ``origin``: joint name -> (its parent frame, the (4, 4) transform from that frame to the joint frame);
    ``placement``: link -> (its frame, the (4, 4) transform from that frame to the link); a frame is
    named by its joint, ``None`` for the root.
    """

    order: list[Joint]
    origin: dict[str, tuple[str | None, Tensor]]
    placement: dict[str, tuple[str | None, Tensor]]
    depth: dict[str | None, int]

    @classmethod
    def of(cls, robot: Robot, root: str) -> _Layout:
        placement: dict[str, tuple[str | None, Tensor]] = {root: (None, torch.eye(4, dtype=torch.float64))}
        origin: dict[str, tuple[str | None, Tensor]] = {}
        depth: dict[str | None, int] = {None: 0}
        by_child = {joint.child: joint for joint in robot.joints}
        moving = []
        for link in robot.descendants(root)[1:]:  # parents first
            joint = by_child[link]
            frame, offset = placement[joint.parent]
            transform = offset @ origin_matrix(joint.xyz, joint.rpy)
            if joint.moving:
                moving.append(joint)
                origin[joint.name] = (frame, transform)
                depth[joint.name] = depth[frame] + 1
                placement[link] = (joint.name, torch.eye(4, dtype=torch.float64))
            else:
                placement[link] = (frame, transform)
        file_order = {joint.name: i for i, joint in enumerate(robot.joints)}
        order = sorted(moving, key=lambda joint: (depth[joint.name], file_order[joint.name]))
        return cls(order, origin, placement, depth)

    @property
    def frame_index(self) -> dict[str | None, int]:
        return {None: 0, **{joint.name: i + 1 for i, joint in enumerate(self.order)}}

    def levels(self) -> list[tuple[int, int, list[int]]]:
        """Per depth: frames ``start:end`` and each one's parent index within the previous depth."""
        index, levels, previous = self.frame_index, [], 0
        for level in range(1, max(self.depth.values()) + 1):
            frames = [index[joint.name] for joint in self.order if self.depth[joint.name] == level]
            parents = [index[self.origin[joint.name][0]] - previous for joint in self.order[frames[0] - 1 : frames[-1]]]
            levels.append((frames[0], frames[-1] + 1, parents))
            previous = frames[0]
        return levels

    def ancestors(self, frame: int) -> list[int]:
        """The moving frames from ``frame`` up to (not including) the root."""
        index, frames = self.frame_index, []
        while frame:
            frames.append(frame)
            frame = index[self.origin[self.order[frame - 1].name][0]]
        return frames


class KinematicTree(nn.Module):
    """A tree of links with revolute, continuous, prismatic and fixed joints, some coupled by ``<mimic>``.

    ``tree(q)`` maps the D independent joints q ``(..., D)`` (radians, metres for prismatic joints, in
    the order of ``joint_names``) to the T tip positions ``(..., T, 3)`` in metres in the root link's frame;
    ``tree.jacobian(q)`` gives ``(..., T, 3, D)``, ``tree.joints(q)`` the n moving joints ``(..., n)`` =
    A q + b (order ``full_joint_names``), ``tree.frames(q)`` all link poses ``(..., L, 4, 4)`` (order
    ``link_names``). Any batch shape, float32 and float64 inputs whatever the storage dtype, CPU or CUDA
    (``.to()`` moves everything), differentiable (autograd, ``torch.func.jacrev``, ``torch.vmap``).
    Build one with ``fingerik_torch.load_hand``.

    Args:
        robot: the tree as read from a URDF (``fingerik_torch.urdf.read_urdf``) or built by hand.
        tips: links whose positions ``forward`` returns (default: the leaf links).
        root: the link whose frame the positions are in (default: the robot's root); only the links
            below it are loaded.
        learnable: hold the mimic multipliers and offsets as ``nn.Parameter``s (``tree.coupling``).
        dtype: storage dtype of the constants (computed in float64 either way).

    Attributes:
        limits: ``(D, 2)`` (lower, upper) of the independent joints, +-inf where none; a mimic joint's own
            limits narrow its leader's range (through the file's multiplier and offset).
    """

    def __init__(
        self,
        robot: Robot,
        tips: Sequence[str] | str | None = None,
        root: str | None = None,
        learnable: bool = False,
        dtype: torch.dtype = torch.float64,
    ) -> None:
        super().__init__()
        if dtype not in (torch.float32, torch.float64):
            raise TypeError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
        root = robot.root if root is None else root
        if root not in robot.links:
            robot.fail(f"root {root!r} is not a link of the file")
        below = set(robot.descendants(root))
        layout = _Layout.of(robot, root)
        moving = [joint for joint in robot.joints if joint.name in layout.origin]  # file order
        self.name, self.root_name = robot.name, root
        self.link_names = tuple(link for link in robot.links if link in below)
        self.full_joint_names = tuple(joint.name for joint in moving)
        self.joint_names = tuple(joint.name for joint in moving if joint.mimic is None)
        self.dof = len(self.joint_names)
        self.tip_names = _tips(robot, tips, self.link_names)

        self._levels = []
        for level, (start, end, parents) in enumerate(layout.levels()):
            self.register_buffer(f"parent_{level}", torch.tensor(parents, dtype=torch.long))
            self._levels.append((start, end, f"parent_{level}"))
        self._register_joints(layout, dtype)
        index = layout.frame_index
        self.register_buffer("file_order", torch.tensor([index[name] - 1 for name in self.full_joint_names]))
        for prefix, links in (("tip", self.tip_names), ("link", self.link_names)):
            placements = [layout.placement[link] for link in links]
            offsets = _stack([offset for _, offset in placements], (4, 4))
            self.register_buffer(f"{prefix}_frame", torch.tensor([index[frame] for frame, _ in placements]))
            self.register_buffer(f"{prefix}_rotation", offsets[:, :3, :3].to(dtype))
            self.register_buffer(f"{prefix}_offset", offsets[:, :3, 3].to(dtype))
        ancestor = torch.zeros(len(self.tip_names), len(layout.order), dtype=dtype)
        for t, frame in enumerate(self.tip_frame.tolist()):
            ancestor[t, [f - 1 for f in layout.ancestors(frame)]] = 1.0
        self.register_buffer("ancestor", ancestor)
        self.coupling = Coupling(robot, [joint.name for joint in layout.order], self.joint_names, learnable, dtype)
        self.register_buffer("limits", _limits(robot, moving, self.joint_names, dtype))

    def _register_joints(self, layout: _Layout, dtype: torch.dtype) -> None:
        order = layout.order
        transforms = _stack([layout.origin[joint.name][1] for joint in order], (4, 4))
        rotation = transforms[:, :3, :3]
        cross = _stack([_cross_matrix(joint.axis) for joint in order], (3, 3))
        axis = torch.tensor([joint.axis for joint in order], dtype=torch.float64).reshape(-1, 3)
        constants = {
            "rotation": rotation,
            "rotation_sin": rotation @ cross,
            "rotation_versine": rotation @ cross @ cross,
            "translation": transforms[:, :3, 3],
            "slide": (rotation @ axis[..., None])[..., 0],
            "axis": axis,
            "revolute": torch.tensor([float(joint.kind != "prismatic") for joint in order], dtype=torch.float64),
            "prismatic": torch.tensor([float(joint.kind == "prismatic") for joint in order], dtype=torch.float64),
        }
        for name, value in constants.items():
            self.register_buffer(name, value.to(dtype))

    # kinematics ---------------------------------------------------------------------------------
    @property
    def device(self) -> torch.device:
        return self.limits.device

    @property
    def learnable(self) -> bool:
        return self.coupling.learnable

    def check_q(self, q: object) -> Tensor:
        q = check_points(q, "q", (self.dof,), f"the independent joints {self.joint_names}", self.device)
        if q.dtype not in (torch.float32, torch.float64):
            raise TypeError(f"q must be float32 or float64, got {q.dtype}")
        return q

    def _full(self, q: Tensor) -> tuple[Tensor, Tensor]:
        """q_full ``(N, n)`` in frame order and A ``(n, D)`` in q's dtype, for q ``(N, D)``."""
        matrix, bias = (value.to(q.dtype) for value in self.coupling())
        return q @ matrix.T + bias, matrix

    def _world(self, q_full: Tensor) -> tuple[Tensor, Tensor]:
        dtype = q_full.dtype
        rotations, translations = kernel.joint_motion(
            q_full,
            *(
                getattr(self, name).to(dtype)
                for name in ("rotation", "rotation_sin", "rotation_versine", "translation", "slide")
            ),
            self.revolute.to(dtype),
            self.prismatic.to(dtype),
        )
        levels = [(start, end, getattr(self, parent)) for start, end, parent in self._levels]
        return kernel.compose(rotations, translations, levels)

    def _flat(self, q: Tensor) -> Tensor:
        return q.reshape(math.prod(q.shape[:-1]), self.dof)

    def forward(self, q: Tensor) -> Tensor:
        """Tip positions ``(..., T, 3)`` in metres in the root link's frame."""
        q = self.check_q(q)
        q_full, _ = self._full(self._flat(q))
        world_r, world_p = self._world(q_full)
        tips = kernel.points(world_r, world_p, self.tip_frame, self.tip_offset.to(q.dtype))
        return tips.reshape(*q.shape[:-1], len(self.tip_names), 3)

    def jacobian(self, q: Tensor) -> Tensor:
        """Analytic Jacobian ``(..., T, 3, D)`` = J_full(A q + b) A, from the joint axes."""
        q = self.check_q(q)
        q_full, matrix = self._full(self._flat(q))
        world_r, world_p = self._world(q_full)
        tips = kernel.points(world_r, world_p, self.tip_frame, self.tip_offset.to(q.dtype))
        full = kernel.jacobian(
            world_r,
            world_p,
            tips,
            self.axis.to(q.dtype),
            self.revolute.to(q.dtype),
            self.prismatic.to(q.dtype),
            self.ancestor.to(q.dtype),
        )  # (N, T, 3, n)
        return (full @ matrix).reshape(*q.shape[:-1], len(self.tip_names), 3, self.dof)

    def joints(self, q: Tensor) -> Tensor:
        """The moving joints ``(..., n)`` = A q + b, in the order of ``full_joint_names``."""
        q = self.check_q(q)
        q_full, _ = self._full(self._flat(q))
        return q_full[:, self.file_order].reshape(*q.shape[:-1], len(self.full_joint_names))

    def frames(self, q: Tensor) -> Tensor:
        """Poses ``(..., L, 4, 4)`` of all links in the root link's frame, in the order of ``link_names``."""
        q = self.check_q(q)
        q_full, _ = self._full(self._flat(q))
        world_r, world_p = self._world(q_full)
        rotation = world_r[:, self.link_frame] @ self.link_rotation.to(q.dtype)  # (N, L, 3, 3)
        position = kernel.points(world_r, world_p, self.link_frame, self.link_offset.to(q.dtype))
        bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=q.dtype, device=q.device).expand(*position.shape[:-1], 1, 4)
        poses = torch.cat((torch.cat((rotation, position[..., None]), dim=-1), bottom), dim=-2)
        return poses.reshape(*q.shape[:-1], len(self.link_names), 4, 4)

    def extra_repr(self) -> str:
        return (
            f"{self.name!r}, dof={self.dof}, joints={len(self.full_joint_names)}, tips={self.tip_names}, "
            f"learnable={self.learnable}"
        )


def _tips(robot: Robot, tips: Sequence[str] | str | None, links: Sequence[str]) -> tuple[str, ...]:
    if tips is None:
        leaves = set(robot.leaves())
        return tuple(link for link in links if link in leaves)
    tips = (tips,) if isinstance(tips, str) else tuple(tips)
    for link in tips:
        if link not in links:
            robot.fail(f"tip {link!r} is not a link of the loaded tree; the links are {list(links)}")
    if len(set(tips)) != len(tips):
        robot.fail(f"tips must be distinct, got {list(tips)}")
    return tips


def _limits(robot: Robot, moving: list[Joint], independent: Sequence[str], dtype: torch.dtype) -> Tensor:
    """``(D, 2)``: each independent joint's limits, narrowed by the limits of the joints that mimic it."""
    joints = robot.by_name
    limits = {name: list(joints[name].limits) for name in independent}
    for joint in moving:
        if joint.mimic is None or joint.limits == (-math.inf, math.inf):
            continue
        leader, multiplier, offset = robot.leader_of(joint)
        lower, upper = joint.limits
        if multiplier == 0.0:
            if not lower <= offset <= upper:
                robot.fail(f"joint {joint.name!r} is held at {offset} by its <mimic>, outside its limits")
            continue
        bounds = sorted(((lower - offset) / multiplier, (upper - offset) / multiplier))
        current = limits[leader]
        if bounds[0] > current[0] + _ROUNDING * max(1.0, abs(current[0])):  # narrower by more than rounding
            current[0] = bounds[0]
        if bounds[1] < current[1] - _ROUNDING * max(1.0, abs(current[1])):
            current[1] = bounds[1]
        if limits[leader][0] > limits[leader][1]:
            robot.fail(f"the limits of joint {joint.name!r} leave its leader {leader!r} no range")
    return torch.tensor([limits[name] for name in independent], dtype=dtype).reshape(-1, 2)
