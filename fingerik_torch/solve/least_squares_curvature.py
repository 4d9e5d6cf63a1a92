"""The kinematics' curvature in the batched least-squares step: sum_l f_l . d^2 p_l / dtheta^2.

A cost through link positions p_l has the Hessian J^T W J + sum_l f_l . d^2 p_l / dtheta^2, f_l the weighted
residuals gathered on link l (``LinkResidual.forces``). Where the robot cannot match its targets the
residuals stay large at the minimum and the second part is what Gauss-Newton misses (its convergence is
then linear, at the rate of the residual over the lever arm). For a revolute joint i equal to or above
joint j on the path to link l, d^2 p_l / dq_i dq_j = a_i x dp_l/dq_j (a_i the axis in the root frame;
zero for a prismatic i), so

    f_l . d^2 p_l / dq_i dq_j = a_i . (c_lj x f_l),    c_lj = dp_l / dq_j,

summed over the links, and q = A theta + b folds the couplings in: A^T S A. ``TreeCurvature`` reads
the axes, joint origins and link positions from one ``KinematicTree.frames`` pass; the NumPy path
(``least_squares_floats.FloatTree.curvature``) applies the same formula to one sample.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from ..tree.tree import KinematicTree

__all__ = ["TreeCurvature", "tree_curvature"]

_cache: weakref.WeakKeyDictionary[KinematicTree, dict[tuple[torch.dtype, torch.device], TreeCurvature]] = (
    weakref.WeakKeyDictionary()
)


@dataclass(frozen=True)
class TreeCurvature:
    """A ``KinematicTree``'s structure for its tips' Jacobian and curvature from its link poses.

    Attributes:
        tips: ``(T,)`` each tip's index in ``link_names``.
        children: ``(n,)`` each moving joint's child link in ``link_names`` (order ``full_joint_names``).
        revolute_axis, prismatic_axis: ``(n, 3)`` the joint's axis in its child frame for a revolute /
            prismatic joint, 0 for the other kind.
        moves: ``(T, n, 1)`` 1 where joint j moves tip t.
        above: ``(n, n)`` 1 where revolute joint i is joint j or above it.
        matrix: ``(n, D)`` A of q = A theta + b.
    """

    tips: Tensor
    children: Tensor
    revolute_axis: Tensor
    prismatic_axis: Tensor
    moves: Tensor
    above: Tensor
    matrix: Tensor

    @classmethod
    def of(cls, tree: KinematicTree, dtype: torch.dtype, device: torch.device) -> TreeCurvature:
        robot = tree.robot
        by_child = {joint.child: joint for joint in robot.joints}
        position = {name: index for index, name in enumerate(tree.full_joint_names)}
        joints = [robot.by_name[name] for name in tree.full_joint_names]

        def path(link: str) -> list[int]:  # the moving joints above ``link``
            moving = []
            while link != tree.root_name:
                joint = by_child[link]
                if joint.name in position:
                    moving.append(position[joint.name])
                link = joint.parent
            return moving

        count = len(joints)
        revolute = torch.tensor([joint.kind != "prismatic" for joint in joints], dtype=torch.bool)
        axis = torch.tensor([joint.axis for joint in joints], dtype=torch.float64).reshape(count, 3)
        moves = torch.zeros(len(tree.tip_names), count, 1, dtype=torch.float64)
        for tip, name in enumerate(tree.tip_names):
            moves[tip, path(name)] = 1.0
        above = torch.zeros(count, count, dtype=torch.float64)
        for index, joint in enumerate(joints):
            above[path(joint.child), index] = 1.0
        above = above * revolute[:, None]
        with torch.no_grad():  # A through the public map q -> A q + b
            basis = torch.cat((torch.zeros(1, tree.dof), torch.eye(tree.dof))).to(tree.limits)
            full = tree.joints(basis).double()  # (1 + D, n)
        names = list(tree.link_names)
        values = (
            torch.tensor([names.index(name) for name in tree.tip_names], dtype=torch.long),
            torch.tensor([names.index(joint.child) for joint in joints], dtype=torch.long),
            axis * revolute[:, None],
            axis * ~revolute[:, None],
            moves,
            above,
            (full[1:] - full[0]).T,
        )
        return cls(*(value.to(device) if i < 2 else value.to(device, dtype) for i, value in enumerate(values)))

    def kinematics(self, model: KinematicTree, theta: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """At joints ``(N, D)``: the tips ``(N, T, 3)``, their Jacobian ``(N, T, 3, D)``, their derivatives by the
        moving joints ``(N, T, n, 3)`` and the revolute axes in the root frame ``(N, n, 3)``."""
        poses = model.frames(theta)  # (N, L, 4, 4)
        frames = poses.index_select(1, self.children)
        rotation, origin = frames[..., :3, :3], frames[..., :3, 3]
        axes = (rotation @ self.revolute_axis[..., None])[..., 0]  # (N, n, 3)
        slides = (rotation @ self.prismatic_axis[..., None])[..., 0]
        tips = poses.index_select(1, self.tips)[..., :3, 3]  # (N, T, 3)
        lever = tips[:, :, None] - origin[:, None]  # (N, T, n, 3)
        columns = (torch.linalg.cross(axes[:, None].expand_as(lever), lever) + slides[:, None]) * self.moves
        return tips, columns.mT @ self.matrix, columns, axes

    def curvature(self, columns: Tensor, axes: Tensor, force: Tensor) -> Tensor:
        """``(N, D, D)`` sum_t force_t . d^2 p_t / dtheta^2 from ``kinematics``' ``columns`` and ``axes`` and the
        tip forces ``(N, T, 3)`` (module docstring)."""
        moment = torch.linalg.cross(columns, force[:, :, None].expand_as(columns)).sum(1)  # (N, n, 3)
        upper = (axes @ moment.mT) * self.above  # (N, n, n)
        full = upper + upper.mT - torch.diag_embed(upper.diagonal(dim1=-2, dim2=-1))
        return self.matrix.T @ full @ self.matrix


def tree_curvature(model: Any, theta: Tensor) -> TreeCurvature | None:
    """The ``TreeCurvature`` of ``model`` in ``theta``'s dtype and device (kept per model), or None where it
    does not apply: not a ``KinematicTree``, or a learnable coupling (A composed at every call)."""
    if not isinstance(model, KinematicTree) or model.learnable:
        return None
    kept = _cache.setdefault(model, {})
    key = (theta.dtype, theta.device)
    if key not in kept:
        kept[key] = TreeCurvature.of(model, theta.dtype, theta.device)
    return kept[key]
