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
        self.coupling = Coupling(robot, [joint.name for joint in layout.order], self.joint_names, learnable, dtype)
        self.register_buffer("limits", _limits(robot, moving, self.joint_names, dtype))
        constants = _constants(layout, self.tip_names, self.link_names)
        self._has_prismatic = any(joint.kind == "prismatic" for joint in layout.order)
        self._levels = []
        for level, (start, end, parent, columns) in enumerate(constants.pop("levels")):
            self.register_buffer(f"level_{level}_parent", parent)
            self.register_buffer(f"level_{level}_columns", columns.to(dtype))
            self._levels.append((start, end, f"level_{level}_parent", f"level_{level}_columns"))
        for name, value in constants.items():
            self.register_buffer(name, value.to(dtype) if value.is_floating_point() else value)
        index = layout.frame_index  # 1-based: 0 is the root
        self.register_buffer("file_order", torch.tensor([index[name] - 1 for name in self.full_joint_names]))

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

    def _angles(self, q: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor | None, Tensor]:
        """For q ``(..., D)``: q flattened ``(N, D)``; sin, 1 - cos and the prismatic displacement (or None)
        of the n + 1 joints ``(n + 1, N)`` (the last the padding joint); A ``(n, D)`` in q's dtype."""
        flat = q.reshape(math.prod(q.shape[:-1]), self.dof)
        matrix, bias = (value.to(q.dtype) for value in self.coupling())
        padded_matrix = torch.cat((matrix, matrix.new_zeros(1, self.dof)))
        padded_bias = torch.cat((bias, bias.new_zeros(1)))
        q_full = torch.addmm(padded_bias[:, None], padded_matrix, flat.T)  # (n + 1, N): A q + b
        slide = q_full * self.prismatic.to(q.dtype)[:, None] if self._has_prismatic else None
        return flat, torch.sin(q_full), 1.0 - torch.cos(q_full), slide, matrix

    def _frames(self, q: Tensor) -> tuple[Tensor, ...]:
        """World rotations ``(n + 1, N, 3, 3)`` and positions ``(n + 1, N, 3)`` of the joint frames and the
        root (last), the joint origins and axes ``(n, N, 3)``, and A."""
        flat, sin, versine, slide, matrix = self._angles(q)
        levels = [
            (start, end, getattr(self, parent), getattr(self, columns).to(q.dtype))
            for start, end, parent, columns in self._levels
        ]
        rotations, positions, origins, axes = kernel.frames_by_depth(sin, versine, slide, levels)
        root_rotation = torch.eye(3, dtype=q.dtype, device=q.device).expand(1, flat.shape[0], 3, 3)
        rotations = torch.cat((rotations, root_rotation))
        positions = torch.cat((positions, positions.new_zeros(1, flat.shape[0], 3)))
        return rotations, positions, origins, axes, matrix

    def forward(self, q: Tensor) -> Tensor:
        """Tip positions ``(..., T, 3)`` in metres in the root link's frame."""
        q = self.check_q(q)
        _, sin, versine, slide, _ = self._angles(q)
        dtype = q.dtype
        tips = kernel.tips_inward(
            sin,
            versine,
            slide,
            self.steps,
            self.step_matrices.to(dtype),
            self.step_translations.to(dtype),
            self.step_slides.to(dtype),
            self.tip_offsets.to(dtype),
        )  # (T, 3, N)
        return tips.permute(2, 0, 1).reshape(*q.shape[:-1], len(self.tip_names), 3)

    def jacobian(self, q: Tensor) -> Tensor:
        """Analytic Jacobian ``(..., T, 3, D)`` = J_full(A q + b) A, from the joint axes."""
        q = self.check_q(q)
        rotations, positions, origins, axes, matrix = self._frames(q)
        tips = self._points(rotations, positions, self.tip_frame, self.tip_offsets.to(q.dtype))  # (T, N, 3)
        columns = kernel.jacobian_columns(tips, origins, axes, self.pairs, self.pair_prismatic)  # (P, N, 3)
        tip_of_pair = self.pair_tips.to(q.dtype)  # (P, T, 1) one-hot
        coupled = (tip_of_pair * matrix[self.pairs[1]][:, None, :]).flatten(1)  # (P, T D): A's rows per tip
        jacobian = torch.tensordot(columns, coupled, dims=([0], [0]))  # (N, 3, T D)
        shape = (*q.shape[:-1], 3, len(self.tip_names), self.dof)
        return jacobian.reshape(shape).transpose(-3, -2)

    def joints(self, q: Tensor) -> Tensor:
        """The moving joints ``(..., n)`` = A q + b, in the order of ``full_joint_names``."""
        q = self.check_q(q)
        matrix, bias = (value.to(q.dtype) for value in self.coupling())
        return (q @ matrix.T + bias)[..., self.file_order]

    def frames(self, q: Tensor) -> Tensor:
        """Poses ``(..., L, 4, 4)`` of all links in the root link's frame, in the order of ``link_names``."""
        q = self.check_q(q)
        rotations, positions, *_ = self._frames(q)
        rotation = rotations[self.link_frame] @ self.link_rotations.to(q.dtype)[:, None]  # (L, N, 3, 3)
        position = self._points(rotations, positions, self.link_frame, self.link_offsets.to(q.dtype))
        bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=q.dtype, device=q.device).expand(*position.shape[:-1], 1, 4)
        poses = torch.cat((torch.cat((rotation, position[..., None]), dim=-1), bottom), dim=-2)  # (L, N, 4, 4)
        return poses.transpose(0, 1).reshape(*q.shape[:-1], len(self.link_names), 4, 4)

    @staticmethod
    def _points(rotations: Tensor, positions: Tensor, frame: Tensor, offsets: Tensor) -> Tensor:
        """``(P, N, 3)`` positions of points fixed at ``offsets`` ``(P, 3, 1)`` in the frames ``frame`` ``(P,)``."""
        return (rotations[frame] @ offsets[:, None])[..., 0] + positions[frame]

    def extra_repr(self) -> str:
        return (
            f"{self.name!r}, dof={self.dof}, joints={len(self.full_joint_names)}, tips={self.tip_names}, "
            f"learnable={self.learnable}"
        )


def _constants(layout: _Layout, tips: Sequence[str], links: Sequence[str]) -> dict:
    """The float64 constants of the kernels (see ``kernel``), in joint order (by depth); the padding joint
    and the root are index n."""
    order = layout.order
    n = len(order)
    frame = {None: n, **{joint.name: i for i, joint in enumerate(order)}}
    transforms = _stack([layout.origin[joint.name][1] for joint in order], (4, 4))
    rotation, translation = transforms[:, :3, :3], transforms[:, :3, 3]
    cross = _stack([_cross_matrix(joint.axis if joint.kind != "prismatic" else (0, 0, 0)) for joint in order], (3, 3))
    axis = torch.tensor([joint.axis for joint in order], dtype=torch.float64).reshape(-1, 3)
    slide = (rotation @ axis[..., None])[..., 0]  # R0 a
    # rows [M0; M1; M2] for the nested products, columns [M0 | M1 | M2 | p0 | R0 a] for the depth products
    stacked = torch.cat((rotation, rotation @ cross, rotation @ cross @ cross), dim=1)  # (n, 9, 3)
    columns = torch.cat((stacked.reshape(n, 3, 3, 3).transpose(1, 2).reshape(n, 3, 9), translation[..., None],
                         slide[..., None]), dim=-1)  # (n, 3, 11)  # fmt: skip
    padded = torch.cat((stacked, torch.cat((torch.eye(3), torch.zeros(6, 3))).to(torch.float64)[None]))
    padded_translation = torch.cat((translation, torch.zeros(1, 3, dtype=torch.float64)))
    padded_slide = torch.cat((slide, torch.zeros(1, 3, dtype=torch.float64)))

    tip_frames = [frame[layout.placement[tip][0]] for tip in tips]
    paths = [layout.ancestors(f + 1) if f < n else [] for f in tip_frames]  # frames 1.., tip side first
    depth = max((len(path) for path in paths), default=0)
    steps = torch.full((depth, len(tips)), n, dtype=torch.long)
    for t, path in enumerate(paths):
        steps[: len(path), t] = torch.tensor([f - 1 for f in path], dtype=torch.long)
    pairs = torch.tensor([(t, f - 1) for t, path in enumerate(paths) for f in path], dtype=torch.long).reshape(-1, 2)
    levels = []
    for start, end, parents in layout.levels():
        levels.append((start - 1, end - 1, torch.tensor(parents, dtype=torch.long), columns[start - 1 : end - 1]))
    placements = {
        prefix: [layout.placement[link] for link in names] for prefix, names in (("tip", tips), ("link", links))
    }
    offsets = {prefix: _stack([offset for _, offset in value], (4, 4)) for prefix, value in placements.items()}
    return {
        "levels": levels,
        "prismatic": torch.tensor([float(joint.kind == "prismatic") for joint in order] + [0.0], dtype=torch.float64),
        "steps": steps,
        "step_matrices": padded[steps],  # (S, T, 9, 3)
        "step_translations": padded_translation[steps][..., None],  # (S, T, 3, 1)
        "step_slides": padded_slide[steps][..., None],
        "tip_frame": torch.tensor(tip_frames, dtype=torch.long),
        "tip_offsets": offsets["tip"][:, :3, 3:],  # (T, 3, 1)
        "link_frame": torch.tensor([frame[f] for f, _ in placements["link"]], dtype=torch.long),
        "link_rotations": offsets["link"][:, :3, :3],
        "link_offsets": offsets["link"][:, :3, 3:],
        "pairs": pairs.T.contiguous(),  # (2, P): tip, joint
        "pair_prismatic": torch.tensor([order[j].kind == "prismatic" for _, j in pairs.tolist()]).reshape(-1, 1, 1),
        "pair_tips": torch.nn.functional.one_hot(pairs[:, 0], len(tips)).to(torch.float64)[..., None],  # (P, T, 1)
    }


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
