"""The tree below a root link, ready for the kernels: fixed joints folded in, moving joints ordered by
depth, and the float64 constants of ``kernel`` computed once from the file's numbers.

Joints are numbered 0..n-1 by depth (a joint's parent comes first; file order within a depth); index n
stands for the root frame and for the padding joint that never moves.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from .description import Joint, Robot

__all__ = ["Layout", "origin_matrix"]

F64 = torch.float64


def origin_matrix(xyz: Sequence[float], rpy: Sequence[float]) -> Tensor:
    """``(4, 4)`` float64 transform of an ``<origin>``: R = Rz(yaw) Ry(pitch) Rx(roll) (URDF convention)."""
    roll, pitch, yaw = rpy
    cr, sr, cp, sp, cy, sy = (f(a) for a in (roll, pitch, yaw) for f in (math.cos, math.sin))
    rotation = [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]
    matrix = torch.eye(4, dtype=F64)
    matrix[:3, :3] = torch.tensor(rotation, dtype=F64)
    matrix[:3, 3] = torch.tensor(xyz, dtype=F64)
    return matrix


def _cross_matrix(axis: Sequence[float]) -> Tensor:
    x, y, z = axis
    return torch.tensor([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]], dtype=F64)


def _stack(matrices: list[Tensor], shape: tuple[int, ...]) -> Tensor:
    return torch.stack(matrices) if matrices else torch.zeros(0, *shape, dtype=F64)


@dataclass
class Layout:
    """The moving joints below ``root`` by depth, with the fixed joints folded into constant transforms.

    ``order``: the moving joints, joint i's frame being its child link's;
    ``origin``: joint name -> (its parent frame, the (4, 4) transform from that frame to the joint frame);
    ``placement``: link -> (its frame, the (4, 4) transform from that frame to the link);
    a frame is named by its joint, ``None`` for the root.
    """

    order: list[Joint]
    origin: dict[str, tuple[str | None, Tensor]]
    placement: dict[str, tuple[str | None, Tensor]]
    depth: dict[str | None, int]

    @classmethod
    def of(cls, robot: Robot, root: str) -> Layout:
        placement: dict[str, tuple[str | None, Tensor]] = {root: (None, torch.eye(4, dtype=F64))}
        origin: dict[str, tuple[str | None, Tensor]] = {}
        depth: dict[str | None, int] = {None: 0}
        by_child = {joint.child: joint for joint in robot.joints}
        for link in robot.descendants(root)[1:]:  # parents first
            joint = by_child[link]
            frame, offset = placement[joint.parent]
            transform = offset @ origin_matrix(joint.xyz, joint.rpy)
            if joint.moving:
                origin[joint.name] = (frame, transform)
                depth[joint.name] = depth[frame] + 1
                placement[link] = (joint.name, torch.eye(4, dtype=F64))
            else:
                placement[link] = (frame, transform)
        file_order = {joint.name: i for i, joint in enumerate(robot.joints)}
        order = sorted((robot.by_name[name] for name in origin), key=lambda j: (depth[j.name], file_order[j.name]))
        return cls(order, origin, placement, depth)

    @property
    def index(self) -> dict[str | None, int]:
        """Frame name -> index: joints 0..n-1, the root n."""
        return {None: len(self.order), **{joint.name: i for i, joint in enumerate(self.order)}}

    def path(self, frame: int) -> list[int]:
        """The joints moving ``frame``: itself and its ancestors, up to (not including) the root."""
        index, joints = self.index, []
        while frame < len(self.order):
            joints.append(frame)
            frame = index[self.origin[self.order[frame].name][0]]
        return joints

    def constants(self, tips: Sequence[str], links: Sequence[str]) -> dict[str, object]:
        """The float64 constants of the kernels (see ``kernel``) for the given tips and links."""
        order, n, index = self.order, len(self.order), self.index
        transforms = _stack([self.origin[joint.name][1] for joint in order], (4, 4))
        rotation, translation = transforms[:, :3, :3], transforms[:, :3, 3]
        turning = [joint.axis if joint.kind != "prismatic" else (0.0, 0.0, 0.0) for joint in order]
        cross = _stack([_cross_matrix(axis) for axis in turning], (3, 3))
        axis = torch.tensor([joint.axis for joint in order], dtype=F64).reshape(-1, 3)
        slide = (rotation @ axis[..., None])[..., 0]  # R0 a
        rows = torch.cat((rotation, rotation @ cross, rotation @ cross @ cross), dim=1)  # (n, 9, 3): [M0; M1; M2]
        blocks = rows.reshape(n, 3, 3, 3).transpose(1, 2).reshape(n, 3, 9)  # (n, 3, 9): [M0 | M1 | M2]
        columns = torch.cat((blocks, translation[..., None], slide[..., None]), dim=-1)  # (n, 3, 11)
        padding = torch.cat((torch.eye(3, dtype=F64), torch.zeros(6, 3, dtype=F64)))[None]  # M0 = I, M1 = M2 = 0
        padded_rows = torch.cat((rows, padding))
        padded_translation = torch.cat((translation, torch.zeros(1, 3, dtype=F64)))
        prismatic = torch.tensor([float(joint.kind == "prismatic") for joint in order] + [0.0], dtype=F64)
        padded_slide = torch.cat((slide, torch.zeros(1, 3, dtype=F64))) * prismatic[:, None]  # R0 a, prismatic only

        tip_frames = [index[self.placement[tip][0]] for tip in tips]
        paths = [self.path(frame) for frame in tip_frames]  # tip side first
        steps = torch.full((max(map(len, paths), default=0), len(tips)), n, dtype=torch.long)  # (S, T)
        for t, path in enumerate(paths):
            steps[: len(path), t] = torch.tensor(path, dtype=torch.long)
        placements = {
            name: [self.placement[link] for link in group] for name, group in (("tip", tips), ("link", links))
        }
        offsets = {name: _stack([offset for _, offset in group], (4, 4)) for name, group in placements.items()}
        return {
            "levels": self._levels(columns),
            "prismatic": prismatic,
            "steps": steps,
            "step_matrices": padded_rows[steps],  # (S, T, 9, 3)
            "step_translations": padded_translation[steps][..., None],  # (S, T, 3, 1)
            "step_slides": padded_slide[steps][..., None],
            "tip_offsets": offsets["tip"][:, :3, 3:],  # (T, 3, 1)
            "link_frame": torch.tensor([index[frame] for frame, _ in placements["link"]], dtype=torch.long),
            "link_rotations": offsets["link"][:, :3, :3],  # (L, 3, 3)
            "link_offsets": offsets["link"][:, :3, 3:],  # (L, 3, 1)
        }

    def _levels(self, columns: Tensor) -> list[tuple[int, int, Tensor, Tensor]]:
        """Per depth: joints ``start:end``, each one's parent index within the previous depth, their columns."""
        index, levels, previous = self.index, [], 0
        for level in range(1, max(self.depth.values()) + 1):
            joints = [i for i, joint in enumerate(self.order) if self.depth[joint.name] == level]
            start, end = joints[0], joints[-1] + 1
            parents = [index[self.origin[self.order[i].name][0]] - previous for i in joints] if level > 1 else []
            constants = columns[start:end]  # (k, 3, 11) at depth 1; deeper C^T once per row of R_p: (3 k, 11, 3)
            if level > 1:
                constants = constants.transpose(1, 2).repeat_interleave(3, dim=0)
            levels.append((start, end, torch.tensor(parents, dtype=torch.long), constants))
            previous = start
        return levels
