"""The tree below a root link, ready for the kernels: fixed joints folded in, moving joints ordered by
depth, and the float64 constants of ``kernel`` computed once from the file's numbers.

Joints are numbered 0..n-1 by depth (a joint's parent comes first; file order within a depth); index n
stands for the root frame and for the padding joint that never moves.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from .description import Joint, Robot

__all__ = ["KernelConstants", "Layout", "origin_matrices", "origin_matrix"]

F64 = torch.float64


@dataclass(frozen=True)
class KernelConstants:
    """The float64 constants of the kernels (``kernel``) for a layout's n moving joints, T tips and L links.

    Attributes:
        levels: per depth, its joints ``start:end``, each one's parent index within the depth above and
            their Rodrigues columns (``kernel.frames_by_depth``).
        prismatic: ``(n + 1,)`` 1 for a prismatic joint, else 0 (the padding joint last).
        steps: ``(S, T)`` long, the joints on each tip's path, tip side first, padded with n.
        step_matrices, step_translations, step_slides: ``(S, T, 9, 3)``, ``(S, T, 3, 1)`` and ``(S, T, 3, 1)``,
            each step's [M0; M1; M2], origin translation and R0 a (prismatic joints only).
        tip_offsets: ``(T, 3, 1)`` each tip's position in its frame.
        link_frame: ``(L,)`` long, the joint frame each link hangs from (n: the root).
        link_rotations, link_offsets: ``(L, 3, 3)`` and ``(L, 3, 1)``, each link's pose in that frame.
    """

    levels: list[tuple[int, int, Tensor, Tensor]]
    prismatic: Tensor
    steps: Tensor
    step_matrices: Tensor
    step_translations: Tensor
    step_slides: Tensor
    tip_offsets: Tensor
    link_frame: Tensor
    link_rotations: Tensor
    link_offsets: Tensor


def origin_matrices(xyz: Tensor, rpy: Tensor) -> Tensor:
    """``(J, 4, 4)`` float64 transforms of J ``<origin>``s ``(J, 3)`` each: R = Rz(yaw) Ry(pitch) Rx(roll) (URDF)."""
    cr, cp, cy = torch.cos(rpy).unbind(-1)
    sr, sp, sy = torch.sin(rpy).unbind(-1)
    rotation = torch.stack(
        [
            torch.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1),
            torch.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1),
            torch.stack([-sp, cp * sr, cp * cr], -1),
        ],
        -2,
    )
    matrix = torch.eye(4, dtype=F64).repeat(xyz.shape[0], 1, 1)
    matrix[:, :3, :3] = rotation
    matrix[:, :3, 3] = xyz
    return matrix


def origin_matrix(xyz: Sequence[float], rpy: Sequence[float]) -> Tensor:
    """``(4, 4)`` float64 transform of one ``<origin>`` (see ``origin_matrices``)."""
    return origin_matrices(torch.tensor([xyz], dtype=F64), torch.tensor([rpy], dtype=F64))[0]


def _cross_matrices(axis: Tensor) -> Tensor:
    """``(n, 3, 3)`` [a]x of the axes ``(n, 3)``."""
    x, y, z = axis.unbind(-1)
    zero = torch.zeros_like(x)
    return torch.stack(
        [torch.stack([zero, -z, y], -1), torch.stack([z, zero, -x], -1), torch.stack([-y, x, zero], -1)], -2
    )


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
    index: dict[str | None, int]
    """Frame name -> index: joints 0..n-1, the root n."""

    @classmethod
    def of(cls, robot: Robot, root: str) -> Layout:
        eye = torch.eye(4, dtype=F64)  # shared: the placements are read, never changed in place
        placement: dict[str, tuple[str | None, Tensor]] = {root: (None, eye)}
        origin: dict[str, tuple[str | None, Tensor]] = {}
        depth: dict[str | None, int] = {None: 0}
        by_child = {joint.child: joint for joint in robot.joints}
        links = robot.descendants(root)[1:]  # parents first
        joints = [by_child[link] for link in links]
        transforms = origin_matrices(
            torch.tensor([joint.xyz for joint in joints], dtype=F64).reshape(-1, 3),
            torch.tensor([joint.rpy for joint in joints], dtype=F64).reshape(-1, 3),
        ).unbind(0)
        for link, joint, transform in zip(links, joints, transforms, strict=True):
            frame, offset = placement[joint.parent]
            if offset is not eye:  # below a fixed joint: fold its transform in
                transform = offset @ transform
            if joint.moving:
                origin[joint.name] = (frame, transform)
                depth[joint.name] = depth[frame] + 1
                placement[link] = (joint.name, eye)
            else:
                placement[link] = (frame, transform)
        file_order = {joint.name: i for i, joint in enumerate(robot.joints)}
        by_name = robot.by_name
        order = sorted((by_name[name] for name in origin), key=lambda j: (depth[j.name], file_order[j.name]))
        index: dict[str | None, int] = {None: len(order), **{joint.name: i for i, joint in enumerate(order)}}
        return cls(order, origin, placement, depth, index)

    def path(self, frame: int) -> list[int]:
        """The joints moving ``frame``: itself and its ancestors, up to (not including) the root."""
        index, joints = self.index, []
        while frame < len(self.order):
            joints.append(frame)
            frame = index[self.origin[self.order[frame].name][0]]
        return joints

    def constants(self, tips: Sequence[str], links: Sequence[str]) -> KernelConstants:
        """The float64 constants of the kernels (see ``kernel``) for the given tips and links."""
        order, n, index = self.order, len(self.order), self.index
        transforms = _stack([self.origin[joint.name][1] for joint in order], (4, 4))
        rotation, translation = transforms[:, :3, :3], transforms[:, :3, 3]
        axis = torch.tensor([joint.axis for joint in order], dtype=F64).reshape(-1, 3)
        turning = torch.tensor([joint.kind != "prismatic" for joint in order], dtype=F64)
        cross = _cross_matrices(axis * turning[:, None])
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
        return KernelConstants(
            levels=self._levels(columns),
            prismatic=prismatic,
            steps=steps,
            step_matrices=padded_rows[steps],  # (S, T, 9, 3)
            step_translations=padded_translation[steps][..., None],  # (S, T, 3, 1)
            step_slides=padded_slide[steps][..., None],
            tip_offsets=offsets["tip"][:, :3, 3:],  # (T, 3, 1)
            link_frame=torch.tensor([index[frame] for frame, _ in placements["link"]], dtype=torch.long),
            link_rotations=offsets["link"][:, :3, :3],  # (L, 3, 3)
            link_offsets=offsets["link"][:, :3, 3:],  # (L, 3, 1)
        )

    def _levels(self, columns: Tensor) -> list[tuple[int, int, Tensor, Tensor]]:
        """Per depth: joints ``start:end``, each one's parent index within the previous depth, their columns."""
        index, levels, previous = self.index, [], 0
        by_depth: dict[int, list[int]] = {}
        for i, joint in enumerate(self.order):  # by depth already: each depth's joints are consecutive
            by_depth.setdefault(self.depth[joint.name], []).append(i)
        for level, joints in sorted(by_depth.items()):
            start, end = joints[0], joints[-1] + 1
            parents = [index[self.origin[self.order[i].name][0]] - previous for i in joints] if level > 1 else []
            constants = columns[start:end]  # (k, 3, 11) at depth 1; deeper C^T once per row of R_p: (3 k, 11, 3)
            if level > 1:
                constants = constants.transpose(1, 2).repeat_interleave(3, dim=0)
            levels.append((start, end, torch.tensor(parents, dtype=torch.long), constants))
            previous = start
        return levels
