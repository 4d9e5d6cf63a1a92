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

import torch
from torch import Tensor

from ..tree.protocol import KinematicModel
from ..tree.tree import KinematicTree

__all__ = ["TreeCurvature", "tree_curvature"]

_cache: weakref.WeakKeyDictionary[KinematicTree, dict[tuple[torch.dtype, torch.device], TreeCurvature]] = (
    weakref.WeakKeyDictionary()
)


@dataclass(frozen=True)
class TreeCurvature:
    """A ``KinematicTree``'s structure for its tips' Jacobian and curvature from its link poses, on the P
    (tip, joint) pairs where the joint moves the tip and the Q (joint, joint) pairs on one path, and the
    nonzero entries of A (the other entries are structural zeros: a finger's joints move only its tips).

    Attributes:
        tips: ``(T,)`` each tip's index in ``link_names``.
        children: ``(n,)`` each moving joint's child link in ``link_names`` (order ``full_joint_names``).
        axis: ``(n, 3)`` each joint's axis in its child frame.
        revolute: ``(n, 1)`` 1 for a revolute joint, 0 for a prismatic one.
        pair_tip, pair_joint: ``(P,)`` the tip t and the moving joint j of each pair where j moves t.
        spread_pair, spread_weight: ``(R,)`` a pair (t, j) and A_jd for each nonzero A_jd.
        spread_entry: ``(R, 3)`` the places t 3 D + c D + d of its coordinates c in the flat ``(T, 3, D)``
            Jacobian.
        upper_row, upper_column: ``(Q,)`` revolute joint i and joint j, i equal to or above j.
        fold_pair, fold_weight: ``(M,)`` a pair (i, j), in either order, and A_id A_je for each nonzero one.
        fold_entry: ``(M,)`` its place d D + e in the flat ``(D, D)`` curvature.
        dof: D.
    """

    tips: Tensor
    children: Tensor
    axis: Tensor
    revolute: Tensor
    pair_tip: Tensor
    pair_joint: Tensor
    spread_pair: Tensor
    spread_weight: Tensor
    spread_entry: Tensor
    upper_row: Tensor
    upper_column: Tensor
    fold_pair: Tensor
    fold_weight: Tensor
    fold_entry: Tensor
    dof: int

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
            return sorted(moving)

        revolute = [joint.kind != "prismatic" for joint in joints]
        with torch.no_grad():  # A through the public map q -> A q + b
            basis = torch.cat((torch.zeros(1, tree.dof), torch.eye(tree.dof))).to(tree.limits)
            full = tree.joints(basis).double()  # (1 + D, n)
        matrix = (full[1:] - full[0]).T.tolist()  # (n, D)
        dof = tree.dof
        nonzero = [[(d, value) for d, value in enumerate(row) if value != 0.0] for row in matrix]
        pairs = [(tip, joint) for tip, name in enumerate(tree.tip_names) for joint in path(name)]
        spread = [(p, value, tip, d) for p, (tip, joint) in enumerate(pairs) for d, value in nonzero[joint]]
        uppers = [(i, j) for j, joint in enumerate(joints) for i in path(joint.child) if revolute[i]]
        orders = [(q, i, j) for q, (i, j) in enumerate(uppers)] + [
            (q, j, i) for q, (i, j) in enumerate(uppers) if i != j
        ]
        fold = [(q, a * b, d * dof + e) for q, i, j in orders for d, a in nonzero[i] for e, b in nonzero[j]]
        names = list(tree.link_names)

        def long(values: list[int]) -> Tensor:
            return torch.tensor(values, dtype=torch.long, device=device)

        def real(values: list[float]) -> Tensor:
            return torch.tensor(values, dtype=dtype, device=device)

        return cls(
            long([names.index(name) for name in tree.tip_names]),
            long([names.index(joint.child) for joint in joints]),
            torch.tensor([joint.axis for joint in joints], dtype=dtype, device=device).reshape(len(joints), 3),
            real([float(kind) for kind in revolute])[:, None],
            long([tip for tip, _ in pairs]),
            long([joint for _, joint in pairs]),
            long([p for p, _, _, _ in spread]),
            real([value for _, value, _, _ in spread]),
            long([tip * 3 * dof + c * dof + d for _, _, tip, d in spread for c in range(3)]).reshape(-1, 3),
            long([i for i, _ in uppers]),
            long([j for _, j in uppers]),
            long([q for q, _, _ in fold]),
            real([value for _, value, _ in fold]),
            long([entry for _, _, entry in fold]),
            dof,
        )

    def kinematics(self, model: KinematicTree, theta: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """At joints ``(N, D)``: the tips ``(N, T, 3)``, their Jacobian ``(N, T, 3, D)``, the derivatives
        dp_t / dq_j of the pairs ``(N, P, 3)`` and the revolute axes in the root frame ``(N, n, 3)``."""
        poses = model.frames(theta)  # (N, L, 4, 4)
        position = poses[..., :3, 3]
        rotation = poses[..., :3, :3].index_select(1, self.children)  # (N, n, 3, 3)
        axis = self.axis
        world = rotation[..., 0] * axis[:, :1] + rotation[..., 1] * axis[:, 1:2] + rotation[..., 2] * axis[:, 2:]
        axes = world * self.revolute  # (N, n, 3); a prismatic joint's world axis is its column
        tips = position.index_select(1, self.tips)  # (N, T, 3)
        lever = tips.index_select(1, self.pair_tip) - position.index_select(1, self.children[self.pair_joint])
        columns = torch.linalg.cross(axes.index_select(1, self.pair_joint), lever)
        columns = columns + (world - axes).index_select(1, self.pair_joint)  # (N, P, 3)
        count, dof = theta.shape
        spread = columns.index_select(1, self.spread_pair) * self.spread_weight[:, None]  # (N, R, 3)
        jacobian = columns.new_zeros(count, tips.shape[1] * 3 * dof)
        jacobian.index_add_(1, self.spread_entry.view(-1), spread.view(count, -1))
        return tips, jacobian.view(count, -1, 3, dof), columns, axes

    def curvature(self, columns: Tensor, axes: Tensor, force: Tensor) -> Tensor:
        """``(N, D, D)`` sum_t force_t . d^2 p_t / dtheta^2 from ``kinematics``' ``columns`` and ``axes`` and the
        tip forces ``(N, T, 3)`` (module docstring)."""
        count = axes.shape[0]
        pair_moment = torch.linalg.cross(columns, force.index_select(1, self.pair_tip))  # c_tj x f_t (N, P, 3)
        moment = axes.new_zeros(axes.shape).index_add_(1, self.pair_joint, pair_moment)  # (N, n, 3)
        upper = (axes.index_select(1, self.upper_row) * moment.index_select(1, self.upper_column)).sum(-1)  # (N, Q)
        dof = self.dof
        folded = upper.index_select(1, self.fold_pair) * self.fold_weight  # (N, M)
        return upper.new_zeros(count, dof * dof).index_add_(1, self.fold_entry, folded).view(count, dof, dof)


def tree_curvature(model: KinematicModel, theta: Tensor) -> TreeCurvature | None:
    """The ``TreeCurvature`` of ``model`` in ``theta``'s dtype and device (kept per model), or None where it
    does not apply: not a ``KinematicTree``, or a learnable coupling (A composed at every call)."""
    if not isinstance(model, KinematicTree) or model.learnable:
        return None
    kept = _cache.setdefault(model, {})
    key = (theta.dtype, theta.device)
    if key not in kept:
        kept[key] = TreeCurvature.of(model, theta.dtype, theta.device)
    return kept[key]
